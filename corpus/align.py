"""Align utterances to video frames using the video's real frame timestamps.

Clock convention (used everywhere in ``corpus``): ``offset_s`` is the audio-clock time at which the
video starts, so ``video_t = audio_t - offset_s``. The frame shown at video time ``t`` is the last
frame whose presentation time is ``<= t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_REACTION_LAG_S = 0.6
"""Typical delay between seeing an event and starting to speak about it (simple RT + speech
planning, ~0.4-1.0 s); the reaction frame is the one shown this long before the utterance starts."""


@dataclass(frozen=True)
class FrameSpan:
    """Frame indices for one utterance (``-1`` when there is no video)."""

    start_frame: int
    end_frame: int
    reaction_frame: int


NO_VIDEO = FrameSpan(-1, -1, -1)


def frame_at(t_s: float | np.ndarray, frame_times_s: np.ndarray) -> np.ndarray | int:
    """Index of the frame on screen at video time ``t_s`` (clamped to the first/last frame)."""
    ft = np.asarray(frame_times_s, dtype=np.float64)
    if ft.size == 0:
        raise ValueError("frame_times_s is empty: the video has no frames")
    idx = np.searchsorted(ft, np.asarray(t_s, dtype=np.float64) + 1e-9, side="right") - 1
    idx = np.clip(idx, 0, ft.size - 1)
    return int(idx) if np.ndim(idx) == 0 else idx


def align_to_frames(
    start_s: float, end_s: float, frame_times_s: np.ndarray | None, reaction_lag_s: float = DEFAULT_REACTION_LAG_S
) -> FrameSpan:
    """Frames for an utterance given on the video clock.

    >>> align_to_frames(1.05, 2.0, np.arange(0, 5, 0.1), reaction_lag_s=0.5).reaction_frame
    5
    """
    if frame_times_s is None or len(frame_times_s) == 0:
        return NO_VIDEO
    if end_s < start_s:
        raise ValueError(f"utterance ends ({end_s}) before it starts ({start_s})")
    if reaction_lag_s < 0:
        raise ValueError(f"reaction_lag_s must be >= 0, got {reaction_lag_s}")
    return FrameSpan(
        frame_at(start_s, frame_times_s),
        frame_at(end_s, frame_times_s),
        frame_at(start_s - reaction_lag_s, frame_times_s),
    )
