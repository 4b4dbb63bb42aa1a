"""Video in: real frame timestamps (PyAV), and thumbnails of chosen frames.

We never assume a frame rate: variable-frame-rate phone recordings are the norm, so each frame's
presentation time is read from the stream and alignment uses those times.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

import numpy as np

from corpus.speech.audio import open_media
from nli_taxonomy.atomic import atomic_path


class VideoError(ValueError):
    """A video could not be read or has no frames; the message names the file and the problem."""


def _open(path: str | os.PathLike):
    p = Path(path)
    container = open_media(p, VideoError, "video")
    if not container.streams.video:
        container.close()
        raise VideoError(f"{p}: the file has no video stream")
    return container


def read_frame_times(path: str | os.PathLike) -> np.ndarray:
    """Presentation time (seconds, from the stream start) of every decodable frame, sorted.

    Raises:
        VideoError: missing/unreadable file, no video stream, undecodable codec, or no frames.
    """
    import av

    p = Path(path)
    times: list[float] = []
    container = _open(p)
    with container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        start = float(stream.start_time * stream.time_base) if stream.start_time is not None else 0.0
        try:
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                times.append(float(frame.pts * stream.time_base) - start)
        except av.error.FFmpegError as e:
            if not times:
                raise VideoError(f"{p}: video stream cannot be decoded ({e.__class__.__name__}: {e})") from e
        except (NotImplementedError, ValueError) as e:  # unknown codec
            raise VideoError(f"{p}: video codec not supported ({e})") from e
    if not times:
        raise VideoError(f"{p}: the video stream has no frames")
    return np.sort(np.asarray(times, dtype=np.float64))


def save_frames(
    path: str | os.PathLike, indices: Iterable[int], out_paths: Iterable[str | os.PathLike], max_width: int = 320
) -> list[Path]:
    """Decode the video once and save frame ``indices[k]`` to ``out_paths[k]`` (JPEG/PNG by suffix).

    Frames are numbered in presentation order, as :func:`read_frame_times` numbers them.
    Each image is written atomically.
    """
    wanted: dict[int, list[Path]] = {}
    for i, op in zip(indices, out_paths):
        wanted.setdefault(int(i), []).append(Path(op))
    if not wanted:
        return []
    last = max(wanted)
    written: list[Path] = []
    container = _open(path)
    final_frame = None
    with container:
        stream = container.streams.video[0]
        # decoders emit frames in presentation order, the order read_frame_times numbers them; keep
        # only the wanted ones (a long video must not be held in memory)
        for i, frame in enumerate(container.decode(stream)):
            final_frame = frame
            if i in wanted:
                written += _save(frame, wanted.pop(i), max_width)
            if i >= last:
                break
        if wanted and final_frame is not None:  # indices past the end: the last frame
            for targets in wanted.values():
                written += _save(final_frame, targets, max_width)
    return written


def _save(frame, targets: list[Path], max_width: int) -> list[Path]:
    img = frame.to_image()
    if img.width > max_width:
        img = img.resize((max_width, round(img.height * max_width / img.width)))
    out = []
    for t in targets:
        with atomic_path(t) as tmp:
            img.save(tmp, format="JPEG" if t.suffix.lower() in (".jpg", ".jpeg") else "PNG", quality=85)
        out.append(t)
    return out
