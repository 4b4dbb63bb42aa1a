"""Audio in, audio out: any container PyAV reads -> 16 kHz mono float32, and atomic WAV writes.

Everything downstream (VAD, STT, sync detection) works on one representation: a 1-D float32
numpy array at :data:`SAMPLE_RATE` in [-1, 1]. Errors name the file and the problem.
"""

from __future__ import annotations

import os
import wave
from pathlib import Path

import numpy as np

from nli_taxonomy.atomic import atomic_path

SAMPLE_RATE = 16000
"""The pipeline's sample rate (Hz): what Silero VAD and Whisper expect."""

MIN_INPUT_RATE_HZ = 4000
"""Below this an input cannot carry intelligible speech; we refuse instead of upsampling noise."""


class AudioError(ValueError):
    """Audio could not be read or is unusable; the message names the file and the problem."""


def load_audio(path: str | os.PathLike, sample_rate: int = SAMPLE_RATE, *, allow_truncated: bool = False) -> np.ndarray:
    """Decode the first audio stream of ``path`` (wav, flac, mp3, ogg, m4a, or a video's audio track).

    Resamples to ``sample_rate`` Hz and downmixes to mono.

    Args:
        path: an audio or video file.
        sample_rate: output rate in Hz (default 16000).
        allow_truncated: accept a file that ends before the duration its header declares.

    Returns:
        float32 array, shape ``(n_samples,)``.

    Raises:
        AudioError: missing, unreadable, no audio stream, no samples, truncated, or too low a rate.

    >>> audio = load_audio("coach.m4a")  # doctest: +SKIP
    >>> audio.dtype, audio.ndim
    (dtype('float32'), 1)
    """
    import av  # PyAV: imported here so that `import corpus` stays light

    p = Path(path)
    container = open_media(p, AudioError, "audio")
    with container:
        if not container.streams.audio:
            raise AudioError(
                f"{p}: the file has no audio stream (streams: {[s.type for s in container.streams] or 'none'})"
            )
        stream = container.streams.audio[0]
        in_rate = stream.rate or stream.codec_context.sample_rate or 0
        if in_rate and in_rate < MIN_INPUT_RATE_HZ:
            raise AudioError(f"{p}: sample rate {in_rate} Hz is too low for speech (need >= {MIN_INPUT_RATE_HZ} Hz)")
        declared_s = None
        if stream.duration is not None and stream.time_base is not None:
            declared_s = float(stream.duration * stream.time_base)
        resampler = av.AudioResampler(format="flt", layout="mono", rate=sample_rate)
        chunks: list[np.ndarray] = []
        try:
            for frame in container.decode(stream):
                for out in resampler.resample(frame):
                    chunks.append(out.to_ndarray().reshape(-1))
            for out in resampler.resample(None):  # flush the resampler's tail
                chunks.append(out.to_ndarray().reshape(-1))
        except av.error.FFmpegError as e:
            if not chunks or not allow_truncated:
                raise AudioError(f"{p}: audio stream is corrupt or truncated ({e.__class__.__name__}: {e})") from e
    wav_short = _wav_truncation(p)
    if wav_short and not allow_truncated:
        declared, present = wav_short
        raise AudioError(
            f"{p}: truncated WAV: the header declares {declared} bytes of samples but only {present} "
            f"are in the file. {_truncated_remedy(p)}"
        )
    audio = np.concatenate(chunks).astype(np.float32, copy=False) if chunks else np.zeros(0, np.float32)
    if audio.size == 0:
        raise AudioError(f"{p}: the audio stream decodes to 0 samples (empty recording)")
    got_s = audio.size / sample_rate
    if declared_s and declared_s > 1.0 and got_s < 0.9 * declared_s and not allow_truncated:
        raise AudioError(
            f"{p}: truncated: the header declares {declared_s:.2f} s but only {got_s:.2f} s decode. "
            f"{_truncated_remedy(p)}"
        )
    if not np.all(np.isfinite(audio)):
        raise AudioError(f"{p}: audio contains NaN/inf samples")
    return np.clip(audio, -1.0, 1.0)


def _truncated_remedy(p: Path) -> str:
    """What a user can do about a truncated file: no ``nli`` flag takes a half file, so say how to make a whole one."""
    import shlex

    src, dst = shlex.quote(str(p)), shlex.quote(str(p.with_name(p.stem + "-fixed.wav")))
    return (
        f"To use what is there, save a copy whose header matches it, e.g. `sox --ignore-length {src} {dst}` "
        f"(or `ffmpeg -i {src} {dst}`), and give the copy instead; or record / export the file again. "
        "(In Python: load_audio(path, allow_truncated=True).)"
    )


def _wav_truncation(p: Path) -> tuple[int, int] | None:
    """(declared, present) data-chunk bytes when a RIFF/WAVE file is shorter than its header says."""
    import struct

    with open(p, "rb") as f:
        head = f.read(12)
        if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
            return None
        while True:
            ch = f.read(8)
            if len(ch) < 8:
                return None
            cid, size = ch[:4], struct.unpack("<I", ch[4:])[0]
            if cid == b"data":
                present = p.stat().st_size - f.tell()
                # 0 or ~2^31 (espeak-ng --stdout) = streaming writers that never patched the header: not truncation
                if size == 0 or size >= 0x7FFF0000 or present >= size:
                    return None
                return size, present
            f.seek(size + (size & 1), 1)


def as_mono_16k(audio: np.ndarray, sample_rate: int) -> np.ndarray:
    """Convert an in-memory array (``(n,)`` or ``(n, channels)``, any rate) to 16 kHz mono float32.

    Uses polyphase resampling (scipy) so live and TTS audio go through the same path as files.
    """
    a = np.asarray(audio)
    if a.ndim == 2:
        a = a.mean(axis=1)
    elif a.ndim != 1:
        raise AudioError(f"audio array has shape {a.shape}; expected (n,) or (n, channels)")
    if a.dtype.kind == "i":
        a = a.astype(np.float32) / float(np.iinfo(a.dtype).max)
    a = a.astype(np.float32, copy=False)
    if sample_rate == SAMPLE_RATE:
        return a
    if sample_rate < MIN_INPUT_RATE_HZ:
        raise AudioError(f"sample rate {sample_rate} Hz is too low for speech (need >= {MIN_INPUT_RATE_HZ} Hz)")
    from math import gcd

    from scipy.signal import resample_poly

    g = gcd(int(sample_rate), SAMPLE_RATE)
    return resample_poly(a, SAMPLE_RATE // g, int(sample_rate) // g).astype(np.float32)


def open_media(path: str | os.PathLike, error: type[Exception], kind: str = "audio"):
    """Open ``path`` with PyAV, or raise ``error`` saying why not (missing, a folder, empty, unreadable).

    Shared by the audio and the video readers so both name a bad input the same way; ``kind`` is
    ``"audio"`` (any file with an audio track, videos included) or ``"video"``.
    """
    import av

    p = Path(path)
    readable = "audio/video" if kind == "audio" else kind
    if not p.exists():
        raise error(f"{p}: {kind} file not found")
    if p.is_dir():
        raise error(f"{p}: is a directory, expected {'an audio or video' if kind == 'audio' else 'a ' + kind} file")
    if p.stat().st_size == 0:
        raise error(f"{p}: file is empty (0 bytes)")
    try:
        return av.open(str(p))
    except (av.error.FFmpegError, OSError, UnicodeDecodeError) as e:
        raise error(f"{p}: not a readable {readable} file ({e.__class__.__name__}: {e})") from e


def write_wav(path: str | os.PathLike, audio: np.ndarray, sample_rate: int = SAMPLE_RATE) -> Path:
    """Write mono float audio as 16-bit PCM WAV, atomically (a reader never sees half a recording)."""
    p = Path(path)
    pcm = (np.clip(np.asarray(audio, dtype=np.float32), -1.0, 1.0) * 32767.0).astype("<i2")
    with atomic_path(p) as tmp, wave.open(str(tmp), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(int(sample_rate))
        w.writeframes(pcm.tobytes())
    return p


def duration_s(audio: np.ndarray, sample_rate: int = SAMPLE_RATE) -> float:
    return float(len(audio)) / float(sample_rate)
