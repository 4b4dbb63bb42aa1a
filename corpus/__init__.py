"""nli-coach corpus: the shipped instruction corpus and the session -> utterance-dataset pipeline.

Pipeline modules (one idea each; heavy libraries are imported inside functions, so ``import corpus``
stays light):

* ``corpus.audio``    any container -> 16 kHz mono float32 (PyAV), atomic WAV writes
* ``corpus.video``    real frame timestamps (PyAV), thumbnails
* ``corpus.session``  sessions and manifests, validated (errors name session and field)
* ``corpus.sync``     sync tone: make it, find it (audio/video offset)
* ``corpus.vad``      Silero VAD (ONNX) regions; long regions split at word pauses
* ``corpus.stt``      ``Transcriber`` protocol; faster-whisper (bundled tiny.en) and Vosk engines
* ``corpus.align``    utterance -> start/end/reaction frame
* ``corpus.pipeline`` ``nli transcribe``: parallel, resumable (keyed on input content + settings), atomic per
  session, stops cleanly on Ctrl-C
* ``corpus.cluster``  ``nli transcribe --ray``: one Ray task per session, retried when a worker dies
* ``corpus.export``   HF dataset + Parquet + SRT/WebVTT
* ``corpus.tts``      ``synthesize(text, voice, rate_wpm)`` -> 16 kHz float32 (espeak-ng, hibari)
* ``corpus.synth``    ``nli corpus synth``: highway-env video + scripted TTS coach + gold
* ``corpus.quality``  ``nli corpus report``: WER, boundaries, segmentation, frames, sync, accuracy
* ``corpus.record``   ``nli record``: play a video, record the coach
* ``corpus.stats``    the paper's data analysis of a corpus (``nli corpus stats``; an utterance dataset's
  gold labels are read by ``annotation.stats``, a floor above)
"""
