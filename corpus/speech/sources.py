"""Where live audio comes from: a microphone, or a WAV file played as if it were one.

Every source delivers :class:`AudioChunk` objects of 16 kHz mono float32 samples, each stamped with
the ``time.monotonic()`` at which its last sample was captured: that stamp is where the latency
clock of an instruction starts. A source raises :class:`SourceEnded` when it has nothing more to
give and :class:`SourceError` when it failed (no input device, device lost); the live loop reports
either and keeps the training running.

Overruns: a consumer that falls behind (speech-to-text running while audio keeps arriving) is
buffered up to ``max_buffer_s``; past that the oldest audio is dropped and counted in
``overrun_s`` (reported), never silently.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from corpus.speech.audio import SAMPLE_RATE, as_mono_16k

log = logging.getLogger("rl_eval.live")

CHUNK_S = 0.032
"""Default chunk: one Silero frame (512 samples)."""


class SourceError(RuntimeError):
    """The audio source failed (no device, device lost, unreadable file); the message says which and why."""


class SourceEnded(Exception):
    """The source has no more audio (end of file, or closed)."""


@dataclass(frozen=True)
class AudioChunk:
    samples: np.ndarray
    """16 kHz mono float32."""
    t_end: float
    """``time.monotonic()`` when the last sample was captured."""
    start_s: float
    """Position of the first sample on the source's audio clock (s since it started)."""


class AudioSource:
    """Base class: ``open()``, then ``read()`` until :class:`SourceEnded`, then ``close()``."""

    name = "source"
    realtime = True

    def __init__(self) -> None:
        self.overrun_s = 0.0
        self.overrun_events = 0

    def open(self) -> None:  # pragma: no cover - trivial default
        pass

    def read(self, timeout_s: float = 0.5) -> AudioChunk | None:
        """The next chunk, ``None`` when nothing arrived within ``timeout_s``."""
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self) -> "AudioSource":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- arrays and files
class ArraySource(AudioSource):
    """Play a 16 kHz array as a live stream.

    Args:
        audio: 16 kHz mono float32 samples.
        realtime: deliver each chunk when its last sample would have been spoken (a playback clock);
            ``False`` delivers as fast as the consumer reads (tests, benchmarks of the compute only).
        chunk_s: chunk length.
        max_buffer_s: realtime only: audio a late consumer may catch up on before the oldest is
            dropped (an overrun, like a sound card's ring buffer).
        name: shown in logs and reports.
    """

    def __init__(
        self,
        audio: np.ndarray,
        *,
        realtime: bool = True,
        chunk_s: float = CHUNK_S,
        max_buffer_s: float = 10.0,
        name: str = "array",
    ) -> None:
        super().__init__()
        self.audio = np.ascontiguousarray(audio, dtype=np.float32).reshape(-1)
        if chunk_s <= 0:
            raise ValueError(f"chunk_s must be > 0, got {chunk_s}")
        self.realtime = realtime
        self.chunk = max(int(round(chunk_s * SAMPLE_RATE)), 1)
        self.max_buffer = int(max_buffer_s * SAMPLE_RATE)
        self.name = name
        self._pos = 0
        self._t0: float | None = None

    @property
    def duration_s(self) -> float:
        return self.audio.size / SAMPLE_RATE

    @property
    def started_at(self) -> float | None:
        """``time.monotonic()`` of sample 0 (set by ``open``): maps the audio clock to wall time."""
        return self._t0

    def open(self) -> None:
        self._t0 = time.monotonic()
        self._pos = 0

    def read(self, timeout_s: float = 0.5) -> AudioChunk | None:
        if self._t0 is None:
            self.open()
        if self._pos >= self.audio.size:
            raise SourceEnded(self.name)
        end = min(self._pos + self.chunk, self.audio.size)
        if not self.realtime:
            chunk = AudioChunk(self.audio[self._pos : end], time.monotonic(), self._pos / SAMPLE_RATE)
            self._pos = end
            return chunk
        now = time.monotonic()
        captured = int((now - self._t0) * SAMPLE_RATE)  # samples "spoken" so far
        if captured - self._pos > self.max_buffer:  # consumer too late: drop the oldest audio
            drop = captured - self.max_buffer - self._pos
            self._pos += drop
            self.overrun_s += drop / SAMPLE_RATE
            self.overrun_events += 1
            log.warning(
                "%s: consumer fell %.1f s behind; dropped %.2f s of audio (overrun)",
                self.name,
                (captured - self._pos) / SAMPLE_RATE,
                drop / SAMPLE_RATE,
            )
            end = min(self._pos + self.chunk, self.audio.size)
            if self._pos >= self.audio.size:
                raise SourceEnded(self.name)
        due = self._t0 + end / SAMPLE_RATE
        wait = due - now
        if wait > timeout_s:
            time.sleep(timeout_s)
            return None
        if wait > 0:
            time.sleep(wait)
        chunk = AudioChunk(self.audio[self._pos : end], due, self._pos / SAMPLE_RATE)
        self._pos = end
        return chunk


class WavSource(ArraySource):
    """A WAV (or any file PyAV decodes) played as a live stream; see :class:`ArraySource`."""

    def __init__(self, path: str | os.PathLike, **kwargs) -> None:
        from corpus.speech.audio import AudioError, load_audio

        try:
            audio = load_audio(path)
        except AudioError as e:
            raise SourceError(str(e)) from e
        kwargs.setdefault("name", os.path.basename(str(path)))
        super().__init__(audio, **kwargs)
        self.path = str(path)


class GeneratedSource(AudioSource):
    """Audio made on the fly by ``make(n_samples, start_sample) -> samples``, as fast as it is read.

    For long synthetic streams (hours of silence or noise) without holding them in memory.
    """

    realtime = False

    def __init__(
        self,
        make: Callable[[int, int], np.ndarray],
        duration_s: float,
        *,
        chunk_s: float = 1.0,
        name: str = "generated",
    ) -> None:
        super().__init__()
        self.make, self.name = make, name
        self.total = int(duration_s * SAMPLE_RATE)
        self.chunk = max(int(chunk_s * SAMPLE_RATE), FRAME_MIN)
        self._pos = 0

    def read(self, timeout_s: float = 0.5) -> AudioChunk | None:
        if self._pos >= self.total:
            raise SourceEnded(self.name)
        n = min(self.chunk, self.total - self._pos)
        x = np.asarray(self.make(n, self._pos), dtype=np.float32).reshape(-1)
        chunk = AudioChunk(x, time.monotonic(), self._pos / SAMPLE_RATE)
        self._pos += n
        return chunk


FRAME_MIN = 512


def silence_source(
    duration_s: float, *, noise_rms: float = 0.0, seed: int = 0, name: str | None = None, chunk_s: float = 1.0
) -> GeneratedSource:
    """``duration_s`` of silence (``noise_rms = 0``) or white noise at ``noise_rms``."""
    rng = np.random.default_rng(seed)

    def make(n: int, _start: int) -> np.ndarray:
        if noise_rms <= 0:
            return np.zeros(n, np.float32)
        return (rng.standard_normal(n) * noise_rms).astype(np.float32)

    return GeneratedSource(
        make, duration_s, chunk_s=chunk_s, name=name or ("silence" if noise_rms <= 0 else f"noise(rms={noise_rms:g})")
    )


# --------------------------------------------------------------------------- microphone
def _sounddevice():
    try:
        import sounddevice as sd
    except OSError as e:  # the wheel is there but the PortAudio library is not
        raise SourceError(
            f"microphone input needs PortAudio ({e}); install it (Debian: apt-get install "
            "libportaudio2) or use --source FILE.wav"
        ) from e
    except ImportError as e:
        raise SourceError("microphone input needs sounddevice: pip install sounddevice") from e
    return sd


class MicrophoneSource(AudioSource):
    """A PortAudio input device through ``sounddevice``.

    Args:
        device: device index or name substring (``None``: the system default input).
        chunk_s: block size.
        max_buffer_s: audio queued for a late consumer before the oldest block is dropped.

    Raises :class:`SourceError` on ``open()`` when there is no input device, and from ``read()``
    when the device goes away mid-run (the stream stops, or no audio arrives for ``stall_s``).
    """

    name = "microphone"

    def __init__(
        self,
        device: int | str | None = None,
        *,
        chunk_s: float = CHUNK_S,
        max_buffer_s: float = 10.0,
        stall_s: float = 2.0,
    ) -> None:
        super().__init__()
        self.device = int(device) if isinstance(device, str) and device.strip().isdigit() else device
        self.chunk_s = chunk_s
        self.stall_s = stall_s
        self._q: "queue.Queue[tuple[np.ndarray, float]]" = queue.Queue(maxsize=max(int(max_buffer_s / chunk_s), 1))
        self._stream = None
        self._rate = SAMPLE_RATE
        self._captured = 0
        self._last_data = 0.0
        self._failed: str | None = None
        self._lock = threading.Lock()

    def open(self) -> None:
        sd = _sounddevice()
        self._failed = None
        while not self._q.empty():  # audio from before a reconnect belongs to no utterance
            self._q.get_nowait()
        try:
            info = sd.query_devices(self.device, kind="input")
        except (sd.PortAudioError, ValueError) as e:
            raise SourceError(
                f"no audio input device{'' if self.device is None else f' {self.device!r}'} "
                f"({e}); plug in a microphone, pick one with --device (see "
                "`python -m sounddevice`), or use --source FILE.wav"
            ) from e
        if int(info.get("max_input_channels", 0)) < 1:
            raise SourceError(f"audio device {info.get('name')!r} has no input channels; pick another with --device")
        self.name = f"microphone:{info.get('name')}"
        try:
            sd.check_input_settings(device=self.device, channels=1, samplerate=SAMPLE_RATE, dtype="float32")
            self._rate = SAMPLE_RATE
        except Exception:
            self._rate = int(info.get("default_samplerate") or 48000)
            log.info("%s does not take 16 kHz; capturing at %d Hz and resampling", self.name, self._rate)
        try:
            self._stream = sd.InputStream(
                device=self.device,
                channels=1,
                samplerate=self._rate,
                dtype="float32",
                blocksize=int(self.chunk_s * self._rate),
                callback=self._callback,
                finished_callback=self._finished,
            )
            self._stream.start()
        except Exception as e:
            raise SourceError(f"could not open {self.name} ({e.__class__.__name__}: {e})") from e
        self._last_data = time.monotonic()

    def _callback(self, indata, frames, time_info, status) -> None:  # PortAudio's thread
        t = time.monotonic()
        if status and status.input_overflow:
            with self._lock:
                self.overrun_events += 1
        block = indata[:, 0].copy()
        try:
            self._q.put_nowait((block, t))
        except queue.Full:  # consumer far behind: drop the oldest block, keep the newest
            try:
                old, _ = self._q.get_nowait()
                with self._lock:
                    self.overrun_s += old.size / self._rate
                    self.overrun_events += 1
            except queue.Empty:
                pass
            self._q.put_nowait((block, t))

    def _finished(self) -> None:
        if self._failed is None:
            self._failed = "the input stream stopped (device unplugged or taken by another program)"

    def read(self, timeout_s: float = 0.5) -> AudioChunk | None:
        try:
            block, t = self._q.get(timeout=timeout_s)
        except queue.Empty:
            if self._failed:
                raise SourceError(f"{self.name}: {self._failed}") from None
            if time.monotonic() - self._last_data > self.stall_s:
                raise SourceError(f"{self.name}: no audio for {self.stall_s:g} s (device lost?)") from None
            return None
        self._last_data = time.monotonic()
        x = block if self._rate == SAMPLE_RATE else as_mono_16k(block, self._rate)
        start_s = self._captured / SAMPLE_RATE
        self._captured += x.size
        return AudioChunk(x.astype(np.float32, copy=False), t, start_s)

    def close(self) -> None:
        if self._stream is not None:
            self._failed = self._failed or "closed"
            try:
                self._stream.stop()
                self._stream.close()
            except Exception:  # closing a lost device may itself fail; nothing to keep
                pass
            self._stream = None


def open_source(spec: str, *, realtime: bool = True, device: int | str | None = None) -> AudioSource:
    """``"mic"`` -> :class:`MicrophoneSource`; a path -> :class:`WavSource`."""
    if spec in ("mic", "microphone"):
        return MicrophoneSource(device)
    if not os.path.exists(spec):
        raise SourceError(f"--source {spec}: no such file (give 'mic' or an audio file)")
    return WavSource(spec, realtime=realtime)
