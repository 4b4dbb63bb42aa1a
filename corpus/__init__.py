"""nli-coach corpus: the shipped instruction corpus and the session -> utterance-dataset pipeline.

Pipeline modules (one idea each; heavy libraries are imported inside functions, so ``import corpus``
stays light):

* ``corpus.speech``   speech in one room: audio I/O, VAD and endpointing, live sources, STT engines, the
  command front end (see its ``__init__``)
* ``corpus.video``    real frame timestamps (PyAV), thumbnails
* ``corpus.session``  sessions and manifests, validated (errors name session and field)
* ``corpus.sync``     sync tone: make it, find it (audio/video offset)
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
