"""Speech in one room: everything between a microphone or a recording and the words heard (issue 22).

The corpus pipeline (``nli transcribe``), the RL voice channel and live coaching (``nli live``) all hear
through these modules; ``rl_eval.live`` keeps only what wires a listener to the instruction queue.
Heavy engines are imported inside functions, so ``import corpus.speech`` stays light.

* ``corpus.speech.audio``        any container -> 16 kHz mono float32 (PyAV), atomic WAV writes
* ``corpus.speech.vad``          Silero VAD (ONNX) regions; long regions split at word pauses; the shared
  speech-detection options
* ``corpus.speech.endpointing``  streaming endpointing for live audio (the same Silero model, frame by frame)
* ``corpus.speech.sources``      live audio sources: microphone (PortAudio), a WAV in real time, an array
* ``corpus.speech.stt``          ``Transcriber`` protocol; faster-whisper (bundled tiny.en) and Vosk engines
* ``corpus.speech.vosk_stream``  Vosk's streaming recogniser for the live path
* ``corpus.speech.short_window``  Whisper on the utterance only (no 30 s padding), n-best readings
* ``corpus.speech.commands``     the taxonomy's command phrases scored against the audio (forced decoding)
* ``corpus.speech.frontend``     the one command front end every path hears short utterances through
* ``corpus.speech.listener``     the live listener: source -> endpointer -> speech-to-text -> interpreter -> a queue
"""
