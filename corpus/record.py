"""``nli record VIDEO``: the paper's collection step. Plays a driving video and records the coach's voice at
the same time (sounddevice/PortAudio), writing a session whose audio/video offset is known exactly.

The input stream starts first; the number of samples captured when the first video frame is put on
screen, corrected by the input latency PortAudio reports, is the offset (audio-clock time of video
t = 0). The session is written as ``OUT/<session_id>/{audio.wav, session.json}``; ``session.json``
is a single-session manifest that ``nli transcribe`` accepts directly.
"""

from __future__ import annotations

import os
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from corpus.speech.audio import SAMPLE_RATE, write_wav
from nli_taxonomy.atomic import atomic_write_json
from nli_taxonomy.outdir import ForeignOutputError, claim_output


class RecordError(RuntimeError):
    """Recording cannot start or failed (no input device, unreadable video, ...)."""


def find_input_device(device: str | int | None = None) -> tuple[int, dict]:
    """The input device to record from; :class:`RecordError` with the devices listed when there is none."""
    try:
        import sounddevice as sd
    except OSError as e:  # PortAudio library missing
        raise RecordError(f"PortAudio is not available ({e}); install libportaudio2") from e
    try:
        devices = sd.query_devices()
    except Exception as e:  # noqa: BLE001 - PortAudio errors are plain Exceptions
        raise RecordError(f"cannot list audio devices ({e})") from e
    inputs = [(i, d) for i, d in enumerate(devices) if d.get("max_input_channels", 0) > 0]
    if not inputs:
        raise RecordError(
            "no audio input device found (no microphone connected, or PortAudio sees none); "
            "connect one or record elsewhere and use `nli transcribe` with --offset"
        )
    if device is None:
        try:
            idx = sd.default.device[0]
        except Exception:  # noqa: BLE001
            idx = -1
        for i, d in inputs:
            if i == idx:
                return i, d
        return inputs[0]
    for i, d in inputs:
        if str(device) == str(i) or str(device).lower() in d["name"].lower():
            return i, d
    raise RecordError(
        f"input device {device!r} not found; inputs: " + ", ".join(f"{i}: {d['name']}" for i, d in inputs)
    )


def record_session(
    video: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    session_id: str | None = None,
    participant_id: str = "",
    training_level: str = "",
    device: str | int | None = None,
    show: bool = True,
) -> Path:
    """Play ``video`` (in a window when ``show``) while recording; returns the ``session.json`` path."""
    from corpus.session import TRAINING_LEVELS
    from corpus.video import VideoError, read_frame_times

    if training_level and training_level not in TRAINING_LEVELS:
        raise RecordError(f"--level {training_level!r}: choose from {', '.join(TRAINING_LEVELS)}")
    dev_index, dev = find_input_device(device)
    try:
        times = read_frame_times(video)
    except VideoError as e:
        raise RecordError(str(e)) from e
    import sounddevice as sd

    sid = session_id or f"{Path(video).stem}-{datetime.now(timezone.utc).strftime('%Y%m%dT%H%M%S')}"
    sdir = Path(out_dir) / sid
    if sdir.exists() and (not sdir.is_dir() or any(sdir.iterdir())):
        raise RecordError(f"{sdir}: this session exists already; give another --session-id (nothing was recorded)")
    try:
        claim_output(out_dir, "nli record")
    except ForeignOutputError as e:
        raise RecordError(str(e)) from None
    sdir.mkdir(parents=True, exist_ok=True)
    rate = int(dev.get("default_samplerate") or SAMPLE_RATE)
    chunks: list[np.ndarray] = []
    captured = [0]
    lock = threading.Lock()

    def on_audio(indata, frames, _time, status):  # PortAudio thread: copy and count only
        with lock:
            chunks.append(indata[:, 0].copy())
            captured[0] += frames

    window = _Window(show, video)
    try:
        with sd.InputStream(device=dev_index, channels=1, samplerate=rate, dtype="float32", callback=on_audio) as st:
            time.sleep(0.3)  # let the stream settle; this lead-in becomes the offset
            with lock:
                first_sample = captured[0]
            t0 = time.perf_counter()
            latency = float(st.latency or 0.0)
            window.play(times, t0)
            time.sleep(0.5)
    except sd.PortAudioError as e:
        raise RecordError(f"recording failed on device {dev['name']!r}: {e}") from e
    finally:
        window.close()
    audio = np.concatenate(chunks) if chunks else np.zeros(0, np.float32)
    if audio.size == 0:
        raise RecordError("no audio was captured")
    from corpus.speech.audio import as_mono_16k

    write_wav(sdir / "audio.wav", as_mono_16k(audio, rate))
    offset = first_sample / rate + latency
    doc = {
        "session_id": sid,
        "audio": "audio.wav",
        "video": str(Path(video).resolve()),
        "participant_id": participant_id,
        "training_level": training_level,
        "offset_s": round(offset, 4),
        "notes": f"recorded with nli record on {dev['name']!r} at {rate} Hz, input latency {latency:.3f} s",
    }
    return atomic_write_json(sdir / "session.json", doc)


class _Window:
    """Shows the video frames at their real timestamps in a pygame window (or just waits, headless)."""

    def __init__(self, show: bool, video) -> None:
        self.show, self.video = show, video
        self.screen = None

    def play(self, times: np.ndarray, t0: float) -> None:
        if not self.show:
            time.sleep(float(times[-1]) + 0.1)
            return
        import av
        import pygame

        pygame.init()
        with av.open(str(self.video)) as c:
            for i, frame in enumerate(c.decode(video=0)):
                img = frame.to_ndarray(format="rgb24")
                if self.screen is None:
                    self.screen = pygame.display.set_mode((img.shape[1], img.shape[0]))
                    pygame.display.set_caption("nli record: coach the driver aloud")
                while time.perf_counter() - t0 < times[min(i, len(times) - 1)]:
                    time.sleep(0.002)
                self.screen.blit(pygame.surfarray.make_surface(img.swapaxes(0, 1)), (0, 0))
                pygame.display.flip()
                for ev in pygame.event.get():
                    if ev.type == pygame.QUIT:
                        return

    def close(self) -> None:
        if self.screen is not None:
            import pygame

            pygame.quit()
