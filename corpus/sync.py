"""Audio/video clock sync from a sync tone played at video start.

``nli record`` and ``nli corpus synth`` put a short pure tone (:func:`sync_tone`) into the audio at
the moment the video's first frame is shown; :func:`detect_sync_tone` finds its onset to a few
milliseconds. That onset is ``offset_s`` (the audio-clock time of video t = 0, see ``corpus.align``).
A pure tone is used because speech and road noise are never that narrowband for 100+ ms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from corpus.speech.audio import SAMPLE_RATE

SYNC_TONE_HZ = 2000.0
SYNC_TONE_S = 0.25
_RAMP_S = 0.004


@dataclass(frozen=True)
class SyncResult:
    """How the audio/video offset was found: ``method`` is ``sync_tone``, ``manifest``, ``cli`` or ``assumed``."""

    offset_s: float
    method: str
    confidence: float = 1.0
    tone_end_s: float | None = None


def sync_tone(
    sample_rate: int = SAMPLE_RATE,
    freq_hz: float = SYNC_TONE_HZ,
    duration_s: float = SYNC_TONE_S,
    amplitude: float = 0.5,
) -> np.ndarray:
    """The sync marker: a pure tone with 4 ms raised-cosine ramps (no click)."""
    n = int(round(duration_s * sample_rate))
    t = np.arange(n) / sample_rate
    x = amplitude * np.sin(2 * np.pi * freq_hz * t)
    r = int(_RAMP_S * sample_rate)
    ramp = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, r))
    x[:r] *= ramp
    x[-r:] *= ramp[::-1]
    return x.astype(np.float32)


def _band_envelope(x: np.ndarray, sample_rate: int, lo_hz: float, hi_hz: float) -> np.ndarray:
    """Zero-phase band-pass + Hilbert envelope in one FFT: keep the positive frequencies in the band
    (doubled) and take |ifft| (numpy only: scipy.signal costs seconds to import in each worker)."""
    n = x.size
    spec = np.fft.fft(x)
    f = np.fft.fftfreq(n, 1.0 / sample_rate)
    spec[(f < lo_hz) | (f > hi_hz)] = 0.0
    return 2.0 * np.abs(np.fft.ifft(spec))


def detect_sync_tone(
    audio: np.ndarray,
    sample_rate: int = SAMPLE_RATE,
    *,
    freq_hz: float = SYNC_TONE_HZ,
    duration_s: float = SYNC_TONE_S,
    search_s: float = 15.0,
    min_band_ratio: float = 0.6,
) -> SyncResult | None:
    """Find the first sync tone in the first ``search_s`` seconds; ``None`` when there is none.

    Coarse: 32 ms frames (10 ms hop) whose power is mostly in a +-60 Hz band around ``freq_hz``, for at
    least 60 % of the tone's length. Fine: the onset where the zero-phase band-passed envelope first
    reaches half its plateau. ``confidence`` is the mean in-band power share over the tone.
    """
    x = np.asarray(audio, dtype=np.float32)[: int(search_s * sample_rate)]
    win, hop = 512, 160
    if x.size < win:
        return None
    n_frames = 1 + (x.size - win) // hop
    idx = np.arange(win)[None, :] + hop * np.arange(n_frames)[:, None]
    spec = np.abs(np.fft.rfft(x[idx] * np.hanning(win)[None, :], axis=1)) ** 2
    freqs = np.fft.rfftfreq(win, 1.0 / sample_rate)
    band = (freqs >= freq_hz - 60) & (freqs <= freq_hz + 60)
    total = spec.sum(axis=1) + 1e-12
    ratio = spec[:, band].sum(axis=1) / total
    loud = total > 1e-6 * win  # ignore digital silence
    hit = (ratio >= min_band_ratio) & loud
    need = max(int(0.6 * duration_s * sample_rate / hop), 1)
    run, first = 0, None
    for i, h in enumerate(hit):
        run = run + 1 if h else 0
        if run >= need:
            first = i - run + 1
            break
    if first is None:
        return None
    # fine onset, around the coarse one
    lo = max(first * hop - int(0.05 * sample_rate), 0)
    hi = min(first * hop + win + int(duration_s * sample_rate) + int(0.05 * sample_rate), x.size)
    env = _band_envelope(x[lo:hi].astype(np.float64), sample_rate, freq_hz - 80, freq_hz + 80)
    plateau = float(np.median(env[np.argmax(env > 0.5 * env.max()) :][: int(0.5 * duration_s * sample_rate)]))
    onset = lo + int(np.argmax(env >= 0.5 * plateau))
    offset_s = onset / sample_rate - _RAMP_S / 2  # the half-amplitude point is half a ramp in
    conf = float(ratio[first : first + need].mean())
    return SyncResult(
        offset_s=max(offset_s, 0.0), method="sync_tone", confidence=conf, tone_end_s=offset_s + duration_s
    )
