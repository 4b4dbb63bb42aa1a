"""Streaming endpointing: Silero VAD frame by frame, closing an utterance after a short silence.

The corpus pipeline (``corpus.speech.vad``) segments whole recordings; live speech needs the decision
"the coach has stopped talking" as soon as possible, because every millisecond of trailing silence
waited for is latency the agent feels. Silero gives a speech probability per 32 ms frame; an
utterance opens when it reaches ``threshold`` and closes after ``min_silence_ms`` below
``neg_threshold`` (hysteresis), so the close decision comes ``min_silence_ms`` (+ <= 1 frame) after
the last speech frame. The same batched ONNX export as ``corpus.speech.vad`` runs here, with its LSTM state
carried across calls; onnxruntime only, no torch.

>>> ep = StreamingEndpointer()                       # doctest: +SKIP
>>> for chunk in source: utterances = ep.feed(chunk.samples, chunk.t_end)  # doctest: +SKIP
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from corpus.speech.audio import SAMPLE_RATE
from corpus.speech.vad import FRAME_SAMPLES, SpeechDetectionOptions, silero_model_path

FRAME_S = FRAME_SAMPLES / SAMPLE_RATE
_CONTEXT = 64
_STALE_FRAMES = 8
"""Frames under the floor (256 ms) after which Silero's state is reset before the next loud frame."""


@dataclass(frozen=True)
class EndpointerOptions(SpeechDetectionOptions):
    """When a live utterance opens and closes (all times in ms/s of audio); the fields shared with the
    recording segmenter, and their checks, are :class:`corpus.speech.vad.SpeechDetectionOptions`."""

    min_silence_ms: int = 250
    """Trailing silence that closes an utterance: the endpointing part of the latency."""
    min_speech_ms: int = 150
    """Shorter bursts (clicks, a cough) are discarded, never transcribed."""
    max_utterance_s: float = 8.0
    """An utterance is force-closed at this length (a coach talking without pause, or steady noise)."""
    pre_roll_ms: int = 200
    """Audio kept from before the opening frame (Silero opens a frame or two late)."""
    speculate_ms: int | None = 64
    """After this much trailing silence a *tentative* utterance is emitted, so speech-to-text can
    run while the endpointer is still waiting for ``min_silence_ms``: if the speech does not resume,
    the final utterance is the same audio and its transcript is already there (the STT time hides
    inside the endpointing wait). ``None`` turns speculation off."""
    floor_dbfs: float = -70.0
    """Frames whose peak is below this are silence without asking Silero (speech never is): hours
    of a muted input cost next to nothing, which keeps the listener off the training's CPU."""
    min_snr_db: float | None = None
    """An utterance whose loud frames (90th percentile of its speech frames' level) are less than this
    many dB above the background (the median level of the last ``noise_window_s`` of non-speech
    frames) is dropped: in a moving car the coach speaks over the cabin noise, while a murmur at the
    noise level (the radio, a passenger, the engine) is not the coach (issue 20). ``None`` (the
    default): off. Without a background yet (the first second, or digital silence) nothing is dropped.
    Measured on the tune half of shared/realspeech in car noise at 10 dB SNR (``nli live``'s path): off,
    6/12 command words, 3/49 false triggers, 2/80 words lost by the endpointer; 3 dB: 6/12, 1/49, 4/80;
    6 dB: 5/12, 1/49, 17/80; 9 dB: 5/12, 0/49, 30/80. It trades the coach's quieter words for fewer
    false triggers, so it stays an option."""
    noise_window_s: float = 3.0
    """How much recent non-speech audio the background level is taken over."""

    def validate(self) -> None:
        super().validate()
        if self.min_snr_db is not None and not (math.isfinite(self.min_snr_db) and 0 <= self.min_snr_db <= 40):
            raise ValueError(f"EndpointerOptions.min_snr_db must be in [0, 40] dB or None, got {self.min_snr_db}")
        if not 0.5 <= self.noise_window_s <= 60:
            raise ValueError(f"EndpointerOptions.noise_window_s must be in [0.5, 60] s, got {self.noise_window_s}")
        if self.pre_roll_ms < 0:
            raise ValueError(f"EndpointerOptions.pre_roll_ms must be >= 0, got {self.pre_roll_ms}")
        if self.min_silence_ms < FRAME_S * 1000:
            raise ValueError(
                f"EndpointerOptions.min_silence_ms must be >= one VAD frame ({FRAME_S * 1000:.0f} ms), "
                f"got {self.min_silence_ms}"
            )
        if self.speculate_ms is not None and not 0 < self.speculate_ms < self.min_silence_ms:
            raise ValueError(
                f"EndpointerOptions.speculate_ms must be in (0, min_silence_ms={self.min_silence_ms}) "
                f"or None, got {self.speculate_ms}"
            )
        if self.max_utterance_s <= 0.5:
            raise ValueError(f"EndpointerOptions.max_utterance_s must be > 0.5, got {self.max_utterance_s}")


@dataclass
class Utterance:
    """One closed utterance.

    ``start_s``/``end_s`` are on the audio clock (seconds since the source started); the ``t_*``
    fields are ``time.monotonic()`` wall times: when its first/last speech sample was captured and
    when the endpointer decided it had ended.
    """

    audio: np.ndarray
    start_s: float
    end_s: float
    t_speech_start: float
    t_speech_end: float
    t_closed: float
    forced: bool = False
    """Closed by ``max_utterance_s`` rather than by silence."""
    index: int = 0
    final: bool = True
    """``False`` for a tentative utterance (``speculate_ms`` of silence so far; may still grow)."""
    key: tuple[int, int] = (0, 0)
    """(first frame, last speech frame): a tentative and a final utterance with the same key hold
    the same audio."""

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


@dataclass
class _Open:
    start_frame: int
    t_start: float
    last_speech_frame: int
    t_last_speech: float
    chunks: list = field(default_factory=list)


def _level_db(frame: np.ndarray) -> float:
    """A frame's RMS level, dBFS (digital silence: -120)."""
    return float(10.0 * np.log10(np.mean(np.square(frame, dtype=np.float64)) + 1e-12))


class StreamingEndpointer:
    """Feed audio in chunks of any size; get back the utterances that closed in them.

    Args:
        options: :class:`EndpointerOptions`.
        model_path: Silero ONNX (default: the batched export inside the ``silero-vad`` wheel).
        threads: onnxruntime intra-op threads (1: the VAD must not compete with training).
    """

    def __init__(
        self, options: EndpointerOptions | None = None, model_path: str | Path | None = None, threads: int = 1
    ) -> None:
        import onnxruntime as ort

        self.options = options or EndpointerOptions()
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        self._session = ort.InferenceSession(
            str(model_path or silero_model_path()), sess_options=so, providers=["CPUExecutionProvider"]
        )
        self.reset()

    def reset(self) -> None:
        """Forget all state (a new stream)."""
        self._reset_vad_state()
        self._quiet_run = 0  # frames under the floor since the last one Silero saw
        self._pending = np.zeros(0, np.float32)
        self._frame = 0  # frames consumed so far
        self._open: _Open | None = None
        self._history: list[np.ndarray] = []  # recent frames for the pre-roll
        self._n_closed = 0
        self._background: list[float] = []  # dB level of recent non-speech frames
        self.frames_seen = 0
        self.speech_frames = 0
        self.dropped_quiet = 0
        """utterances dropped as no louder than the background (``min_snr_db``)"""

    def _reset_vad_state(self) -> None:
        self._h = np.zeros((1, 1, 128), np.float32)
        self._c = np.zeros((1, 1, 128), np.float32)
        self._ctx = np.zeros(_CONTEXT, np.float32)

    @property
    def in_speech(self) -> bool:
        return self._open is not None

    @property
    def audio_s(self) -> float:
        """Audio consumed so far, seconds."""
        return self._frame * FRAME_S

    def _probs(self, frames: np.ndarray) -> np.ndarray:
        k = frames.shape[0]
        ctx = np.empty((k, _CONTEXT), np.float32)
        ctx[0] = self._ctx
        ctx[1:] = frames[:-1, -_CONTEXT:]
        self._ctx = frames[-1, -_CONTEXT:].copy()
        probs, self._h, self._c = self._session.run(
            ["speech_probs", "hn", "cn"], {"input": np.concatenate([ctx, frames], axis=1), "h": self._h, "c": self._c}
        )
        return np.asarray(probs, dtype=np.float64).reshape(-1)

    def feed(self, samples: np.ndarray, t_end: float) -> list[Utterance]:
        """Consume ``samples`` (16 kHz mono float32) whose last sample was captured at monotonic ``t_end``."""
        x = np.asarray(samples, dtype=np.float32).reshape(-1)
        buf = np.concatenate([self._pending, x]) if self._pending.size else x
        k = buf.size // FRAME_SAMPLES
        self._pending = buf[k * FRAME_SAMPLES :].copy()
        if k == 0:
            return []
        frames = buf[: k * FRAME_SAMPLES].reshape(k, FRAME_SAMPLES)
        o = self.options
        loud = np.abs(frames).max(axis=1) >= 10.0 ** (o.floor_dbfs / 20.0)
        probs = np.zeros(k, np.float64)
        if loud.all() and self._quiet_run < _STALE_FRAMES:
            probs = self._probs(frames)
            self._quiet_run = 0
        elif loud.any():
            # Silero never sees the frames under the floor, so its state would still be the state
            # at the end of the last speech: after a quiet stretch it starts afresh, as on a new
            # stream (with the stale state it missed half of the words that followed a pause)
            i = 0
            while i < k:
                if not loud[i]:
                    self._quiet_run += 1
                    i += 1
                    continue
                j = i
                while j < k and loud[j]:
                    j += 1
                if self._quiet_run >= _STALE_FRAMES:
                    self._reset_vad_state()
                probs[i:j] = self._probs(np.ascontiguousarray(frames[i:j]))
                self._quiet_run = 0
                i = j
        else:
            self._quiet_run += k
        neg = o.end_threshold
        sil_frames = int(np.ceil(o.min_silence_ms / 1000.0 / FRAME_S))
        max_frames = int(o.max_utterance_s / FRAME_S)
        pre_frames = int(round(o.pre_roll_ms / 1000.0 / FRAME_S))
        spec_frames = int(np.ceil(o.speculate_ms / 1000.0 / FRAME_S)) if o.speculate_ms else 0
        out: list[Utterance] = []
        for i in range(k):
            # wall time at which this frame's last sample was captured
            t_frame = t_end - (self._pending.size + (k - 1 - i) * FRAME_SAMPLES) / SAMPLE_RATE
            f, p, frame = self._frame, probs[i], frames[i]
            self._frame += 1
            self.frames_seen += 1
            op = self._open
            if op is None and p < o.threshold and o.min_snr_db is not None:
                self._background.append(_level_db(frame))
                if len(self._background) > int(o.noise_window_s / FRAME_S):
                    self._background.pop(0)
            if op is None:
                self._history.append(frame)
                if len(self._history) > pre_frames + 1:
                    self._history.pop(0)
                if p >= o.threshold:
                    self._open = _Open(f, t_frame - FRAME_S, f, t_frame, list(self._history))
                    self._history = []
                continue
            op.chunks.append(frame)
            if p >= neg:
                self.speech_frames += 1
                op.last_speech_frame, op.t_last_speech = f, t_frame
            silent_for = f - op.last_speech_frame
            if spec_frames and silent_for == spec_frames and f - op.start_frame + 1 < max_frames:
                tentative = self._utterance(op, t_frame, forced=False, final=False)
                if tentative is not None:
                    out.append(tentative)
            if silent_for >= sil_frames or f - op.start_frame + 1 >= max_frames:
                utt = self._close(op, t_frame, forced=silent_for < sil_frames)
                if utt is not None:
                    out.append(utt)
        return out

    def _utterance(self, op: _Open, t_now: float, forced: bool, final: bool) -> Utterance | None:
        o = self.options
        speech_frames = op.last_speech_frame - op.start_frame + 1
        if speech_frames * FRAME_S * 1000 < o.min_speech_ms:
            return None
        n_pre = len(op.chunks) - (self._frame - op.start_frame)  # pre-roll frames kept in front
        if o.min_snr_db is not None and len(self._background) >= int(1.0 / FRAME_S):
            speech = [_level_db(c) for c in op.chunks[n_pre : n_pre + speech_frames]]
            if speech and np.percentile(speech, 90) - np.median(self._background) < o.min_snr_db:
                if final:
                    self.dropped_quiet += 1
                return None  # no louder than the cabin: not the coach
        keep_until = n_pre + speech_frames + 2  # +2 frames (64 ms) after the last speech frame
        audio = np.concatenate(op.chunks[:keep_until])
        return Utterance(
            audio=audio,
            start_s=op.start_frame * FRAME_S,
            end_s=(op.last_speech_frame + 1) * FRAME_S,
            t_speech_start=op.t_start,
            t_speech_end=op.t_last_speech,
            t_closed=t_now,
            forced=forced,
            index=self._n_closed,
            final=final,
            key=(op.start_frame, op.last_speech_frame),
        )

    def _close(self, op: _Open, t_now: float, forced: bool) -> Utterance | None:
        self._open = None
        utt = self._utterance(op, t_now, forced, final=True)
        if utt is not None:
            self._n_closed += 1
        return utt

    def flush(self, t_now: float) -> list[Utterance]:
        """Close an open utterance at the end of the stream."""
        if self._open is None:
            return []
        utt = self._close(self._open, t_now, forced=True)
        return [utt] if utt is not None else []
