"""Column schema of the utterance dataset the corpus pipeline writes and annotation reads.

One row per utterance; saved with ``datasets.Dataset.save_to_disk`` (Arrow) and also as
``utterances.parquet`` in the output folder. Label columns start empty and are filled by
``nli annotate`` (``labels``: subtype ids from the taxonomy, ``label``: the primary one).
Paths (``audio_path``, ``thumbnail_path``) are relative to the dataset folder.
"""

from __future__ import annotations

UTTERANCE_COLUMNS: dict[str, str] = {
    "session_id": "string: the session the utterance comes from",
    "utterance_id": "string: '<session_id>-<index:04d>', unique in the dataset",
    "participant_id": "string: anonymous coach id ('' when unknown)",
    "training_level": "string: non_trained | mid_trained | trained | autopilot | '' (unknown)",
    "start_s": "float64: utterance start on the video clock, seconds",
    "end_s": "float64: utterance end on the video clock, seconds",
    "start_frame": "int64: index of the video frame shown at start_s (-1 for audio-only sessions)",
    "end_frame": "int64: index of the video frame shown at end_s (-1 for audio-only)",
    "reaction_frame": "int64: frame the coach was most likely reacting to (start_s - reaction lag; -1 audio-only)",
    "text": "string: the transcript",
    "text_source": "string: which reading `text` is: 'timing pass' (the recogniser over the VAD region) or 'front end' (the command front end's best-scored reading)",
    "words": "list<struct<word: string, start_s: float64, end_s: float64, probability: float64>>",
    "avg_confidence": "float64: mean word probability",
    "hypotheses": "list<struct<text: string, logprob: float64>>: the command front end's readings with their log-likelihoods, best first: its free decoding and, for utterances up to 4 s, the taxonomy's spoken phrases scored against the audio (utterances up to 4 s; [] otherwise)",
    "phrases_scored": "bool: the front end scored the taxonomy's spoken phrases against this utterance (a phrase absent from hypotheses was pruned as far from the audio)",
    "stt_engine": "string: faster-whisper | vosk",
    "stt_model": "string: model name or path",
    "audio_path": "string: 16 kHz mono WAV slice of this utterance, relative to the dataset folder",
    "thumbnail_path": "string: JPEG/PNG of the reaction frame, relative to the dataset folder ('' audio-only)",
    "video_path": "string: the session video (absolute or relative to the manifest), '' audio-only",
    "labels": "list<string>: taxonomy subtype ids (empty until annotated)",
    "label": "string: primary subtype id ('' until annotated)",
}
