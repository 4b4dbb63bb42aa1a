"""Voice activity detection (Silero, the ONNX model bundled in the ``silero-vad`` wheel) and
utterance segmentation.

Two steps, as the issue asks:

1. :class:`SileroVad` turns a recording into speech regions (hysteresis on Silero's per-32-ms
   speech probability, with ``min_silence_ms`` / ``min_speech_ms`` / ``speech_pad_ms``).
   faster-whisper's built-in VAD defaults (2 s minimum silence) merge a whole coaching session into
   one chunk, which is why we segment ourselves.
2. :func:`split_at_word_pauses` splits a region that is still long (a coach talking without a
   pause long enough for the VAD) into utterances at its longest word-level pauses, once the words
   and their times are known from speech-to-text.

The model runs through onnxruntime only (no torch import), via the wheel's batched "sequence"
export: one ONNX call per ~16 s block instead of one Python step per 32 ms frame.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from corpus.speech.audio import SAMPLE_RATE
from nli_taxonomy.config_base import ConfigBase

FRAME_SAMPLES = 512
"""Silero's frame at 16 kHz (32 ms)."""
_CONTEXT_SAMPLES = 64
_BLOCK_FRAMES = 512


@dataclass(frozen=True)
class SpeechDetectionOptions(ConfigBase):
    """When speech starts and ends on Silero's per-frame probability: the fields and rules that the
    recording segmenter (:class:`VadOptions`) and the live endpointer
    (:class:`corpus.speech.endpointing.EndpointerOptions`) share; each sets its own defaults."""

    threshold: float = 0.5
    """Speech starts when Silero's probability reaches this."""
    neg_threshold: float | None = None
    """Speech ends below this (default ``threshold - 0.15``): hysteresis against flicker."""
    min_silence_ms: int = 500
    """A pause at least this long ends the speech."""
    min_speech_ms: int = 200
    """Speech shorter than this is dropped (clicks, breaths)."""
    max_utterance_s: float = 8.0
    """Speech longer than this is split or closed."""

    @property
    def end_threshold(self) -> float:
        """The probability below which speech counts as ended (``neg_threshold`` or ``threshold - 0.15``)."""
        return self.neg_threshold if self.neg_threshold is not None else max(self.threshold - 0.15, 0.01)

    def validate(self) -> None:
        name_ = type(self).__name__
        for name in ("threshold", "neg_threshold", "max_utterance_s"):  # NaN passes every comparison below
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{name_}.{name} must be a finite number, got {v}")
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"{name_}.threshold must be in (0, 1), got {self.threshold}")
        if self.neg_threshold is not None and not 0.0 <= self.neg_threshold <= self.threshold:
            raise ValueError(
                f"{name_}.neg_threshold must be in [0, threshold={self.threshold}], got {self.neg_threshold}"
            )
        for name in ("min_silence_ms", "min_speech_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name_}.{name} must be >= 0, got {getattr(self, name)}")
        if self.max_utterance_s <= 0:
            raise ValueError(f"{name_}.max_utterance_s must be > 0, got {self.max_utterance_s}")


@dataclass(frozen=True)
class VadOptions(SpeechDetectionOptions):
    """Segmentation of a recording; every field is a CLI option of ``nli transcribe``."""

    min_silence_ms: int = 500
    """A pause at least this long ends a region. faster-whisper's 2000 merges a coaching session into one
    chunk; 300 cut "See? That's how it's done!" in two on the synthetic sessions; 500 split none."""
    min_speech_ms: int = 200
    """Regions shorter than this are dropped (clicks, breaths)."""
    max_utterance_s: float = 8.0
    """Regions longer than this are split at word pauses after speech-to-text."""
    speech_pad_ms: int = 30
    """Added to both ends of each region (never past the neighbour's midpoint)."""
    min_word_pause_ms: int = 150
    """Only word gaps at least this long are split candidates."""

    def validate(self) -> None:
        super().validate()
        for name in ("speech_pad_ms", "min_word_pause_ms"):
            if getattr(self, name) < 0:
                raise ValueError(f"VadOptions.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class SpeechRegion:
    """A stretch of speech on the audio clock, seconds."""

    start_s: float
    end_s: float

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


def silero_model_path() -> Path:
    """The batched Silero ONNX file inside the installed ``silero-vad`` wheel (found without importing
    the package, whose ``__init__`` imports torch)."""
    spec = importlib.util.find_spec("silero_vad")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("silero-vad is not installed: pip install silero-vad")
    path = Path(list(spec.submodule_search_locations)[0]) / "data" / "silero_vad_16k_sequence.onnx"
    if not path.exists():
        raise RuntimeError(f"{path}: Silero sequence model missing from the silero-vad wheel (need silero-vad >= 6)")
    return path


class SileroVad:
    """Silero VAD on 16 kHz mono audio.

    >>> vad = SileroVad()                     # doctest: +SKIP
    >>> regions = vad.regions(audio)          # doctest: +SKIP
    """

    def __init__(self, model_path: str | Path | None = None, threads: int = 1) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        self.model_path = Path(model_path) if model_path else silero_model_path()
        self._session = ort.InferenceSession(str(self.model_path), sess_options=so, providers=["CPUExecutionProvider"])

    def speech_probs(self, audio: np.ndarray) -> np.ndarray:
        """Per-frame (32 ms) speech probability, shape ``(ceil(n / 512),)``."""
        audio = np.ascontiguousarray(audio, dtype=np.float32).reshape(-1)
        n_frames = (audio.size + FRAME_SAMPLES - 1) // FRAME_SAMPLES
        if n_frames == 0:
            return np.zeros(0, np.float32)
        h = np.zeros((1, 1, 128), np.float32)
        c = np.zeros((1, 1, 128), np.float32)
        prev_ctx = np.zeros(_CONTEXT_SAMPLES, np.float32)
        out = []
        for first in range(0, n_frames, _BLOCK_FRAMES):
            k = min(_BLOCK_FRAMES, n_frames - first)
            seg = audio[first * FRAME_SAMPLES : (first + k) * FRAME_SAMPLES]
            frames = np.zeros((k, FRAME_SAMPLES), np.float32)
            frames.reshape(-1)[: seg.size] = seg
            ctx = np.empty((k, _CONTEXT_SAMPLES), np.float32)
            ctx[0] = prev_ctx
            ctx[1:] = frames[:-1, -_CONTEXT_SAMPLES:]
            prev_ctx = frames[-1, -_CONTEXT_SAMPLES:].copy()
            probs, h, c = self._session.run(
                ["speech_probs", "hn", "cn"], {"input": np.concatenate([ctx, frames], axis=1), "h": h, "c": c}
            )
            out.append(np.asarray(probs).reshape(-1))
        return np.concatenate(out)

    def regions(self, audio: np.ndarray, options: VadOptions | None = None) -> list[SpeechRegion]:
        """Speech regions of ``audio`` (16 kHz mono), ordered, non-overlapping, inside the clip."""
        opts = options or VadOptions()
        return regions_from_probs(self.speech_probs(audio), opts, duration_s=len(audio) / SAMPLE_RATE)


def regions_from_probs(
    probs: np.ndarray, options: VadOptions, duration_s: float, frame_s: float = FRAME_SAMPLES / SAMPLE_RATE
) -> list[SpeechRegion]:
    """Hysteresis state machine over per-frame probabilities (pure function, unit-tested directly)."""
    neg = options.end_threshold
    raw: list[list[float]] = []
    start: int | None = None
    silence_from: int | None = None
    min_sil = options.min_silence_ms / 1000.0
    for i, p in enumerate(np.asarray(probs, dtype=np.float64)):
        if start is None:
            if p >= options.threshold:
                start, silence_from = i, None
            continue
        if p >= neg:  # still (or again) speech
            silence_from = None
            continue
        if silence_from is None:
            silence_from = i
        if (i - silence_from + 1) * frame_s >= min_sil:
            raw.append([start * frame_s, silence_from * frame_s])
            start, silence_from = None, None
    if start is not None:
        end = silence_from if silence_from is not None else len(probs)
        raw.append([start * frame_s, min(end * frame_s, duration_s)])
    min_speech = options.min_speech_ms / 1000.0
    raw = [r for r in raw if r[1] - r[0] >= min_speech]
    pad = options.speech_pad_ms / 1000.0
    out: list[SpeechRegion] = []
    for k, (s, e) in enumerate(raw):
        lo = 0.0 if k == 0 else (raw[k - 1][1] + s) / 2.0
        hi = duration_s if k == len(raw) - 1 else (e + raw[k + 1][0]) / 2.0
        out.append(SpeechRegion(max(s - pad, lo), min(e + pad, hi)))
    return out


def split_at_word_pauses(words: Sequence, max_utterance_s: float, min_word_pause_ms: int) -> list[list]:
    """Split a region's words into utterances no longer than ``max_utterance_s`` where possible.

    Recursively cuts at the longest gap between consecutive words (``.start_s``/``.end_s``) that is at
    least ``min_word_pause_ms``; a region with no such gap stays whole. Returns lists of words.
    """
    words = list(words)
    if len(words) < 2 or words[-1].end_s - words[0].start_s <= max_utterance_s:
        return [words] if words else []
    gaps = [(words[i + 1].start_s - words[i].end_s, i) for i in range(len(words) - 1)]
    gap, i = max(gaps)
    if gap * 1000.0 < min_word_pause_ms:
        return [words]
    return split_at_word_pauses(words[: i + 1], max_utterance_s, min_word_pause_ms) + split_at_word_pauses(
        words[i + 1 :], max_utterance_s, min_word_pause_ms
    )


def refine_to_energy(
    audio: np.ndarray,
    regions: list[SpeechRegion],
    options: VadOptions,
    max_shift_ms: int = 200,
    sample_rate: int = SAMPLE_RATE,
) -> list[SpeechRegion]:
    """Tighten each region to where its signal energy really starts and ends.

    Silero's recurrent state keeps the speech probability high for ~60-120 ms after a word ends, so raw
    VAD ends run late. Within ``max_shift_ms`` of each end, move inward to the first/last 10 ms frame
    whose level is within 35 dB of the region's loud frames and 6 dB above the recording's noise floor;
    then re-apply ``speech_pad_ms``. Regions only shrink (never past their own loud core).
    """
    hop = sample_rate // 100
    n = len(audio) // hop
    if n == 0 or not regions:
        return regions
    rms = np.sqrt(np.mean(audio[: n * hop].reshape(n, hop).astype(np.float64) ** 2, axis=1) + 1e-12)
    db = 20 * np.log10(rms)
    floor = float(np.percentile(db, 10))
    pad = options.speech_pad_ms / 1000.0
    max_shift = max_shift_ms / 1000.0
    out = []
    for r in regions:
        i0, i1 = int(r.start_s * 100), min(int(np.ceil(r.end_s * 100)), n)
        seg = db[i0:i1]
        if seg.size < 3:
            out.append(r)
            continue
        thr = max(floor + 6.0, float(np.percentile(seg, 90)) - 35.0)
        loud = np.flatnonzero(seg >= thr)
        if loud.size == 0:
            out.append(r)
            continue
        s = max((i0 + loud[0]) / 100.0 - pad, r.start_s)
        e = min((i0 + loud[-1] + 1) / 100.0 + pad, r.end_s)
        s = min(s, r.start_s + max_shift)
        e = max(e, r.end_s - max_shift)
        out.append(SpeechRegion(s, e) if e > s else r)
    return out
