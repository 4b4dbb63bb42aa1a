"""Text-to-speech to 16 kHz mono float32 numpy arrays, for synthetic coach audio and spoken commands.

Voices are named ``<engine>:<voice>``:

* ``espeak:<voice>[+variant]`` - the espeak-ng command line (``espeak-ng -v en-us+f3 -s 150 --stdout``),
  Debian package ``espeak-ng``;
* ``espeaklib:<voice>[+variant]`` - the same synthesiser through the library and voices shipped in the
  ``espeakng-loader`` wheel (works without the Debian package);
* ``hibari:<voice>`` - the small neural ``hibari-tts`` voices (``heart`` ships in the wheel; others only
  if already in its cache: nothing downloads here).

>>> audio = synthesize("Take a right.", voice="espeak:en-us+f3", rate_wpm=150)  # doctest: +SKIP
>>> audio.dtype, audio.ndim
(dtype('float32'), 1)
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
import threading
from functools import lru_cache

import numpy as np

from corpus.speech.audio import SAMPLE_RATE, as_mono_16k

DEFAULT_VOICE = "espeak:en-us"
_ESPEAK_VARIANTS = ("en-us", "en-us+f3", "en+m3", "en-us+f2", "en-gb-x-rp+m1", "en-us+klatt2")
"""espeak voice+variant combinations (US/British, male/female) known to exist in both espeak-ng data sets."""
_ESPEAK_RATE_RANGE = (80, 450)


class TtsError(RuntimeError):
    """A voice is unknown or its engine is not available; the message says what to install."""


def espeak_cli_available() -> bool:
    return shutil.which("espeak-ng") is not None


def _espeaklib_available() -> bool:
    try:
        import espeakng_loader  # noqa: F401
    except ImportError:
        return False
    return True


def _hibari_voices() -> list[str]:
    try:
        from hibari.voices import VOICES, voice_path
    except ImportError:
        return []
    out = []
    for name in VOICES:
        try:
            voice_path(name, download_missing=False)
            out.append(name)
        except (FileNotFoundError, ValueError):
            pass
    return out


def list_voices() -> list[str]:
    """Voices usable on this machine right now (no downloads), engine-prefixed."""
    voices = []
    if espeak_cli_available():
        voices += [f"espeak:{v}" for v in _ESPEAK_VARIANTS]
    if _espeaklib_available():
        voices += [f"espeaklib:{v}" for v in _ESPEAK_VARIANTS]
    voices += [f"hibari:{v}" for v in _hibari_voices()]
    return voices


def _parse_wav_bytes(data: bytes) -> tuple[np.ndarray, int]:
    """16-bit PCM from WAV bytes; tolerates espeak's streaming header (data size 0x7ffff000)."""
    import struct

    if data[:4] != b"RIFF" or data[8:12] != b"WAVE":
        raise TtsError("espeak-ng did not return WAV data")
    pos, rate, channels = 12, 22050, 1
    while pos + 8 <= len(data):
        cid, size = data[pos : pos + 4], struct.unpack("<I", data[pos + 4 : pos + 8])[0]
        if cid == b"fmt ":
            channels, rate = struct.unpack("<HI", data[pos + 10 : pos + 16])
        if cid == b"data":
            pcm = np.frombuffer(data[pos + 8 : pos + 8 + min(size, len(data) - pos - 8) // 2 * 2], dtype="<i2")
            return pcm.reshape(-1, channels).mean(axis=1) / 32768.0, rate
        pos += 8 + size + (size & 1)
    raise TtsError("espeak-ng WAV has no data chunk")


def _espeak_cli(text: str, voice: str, rate_wpm: int, pitch: int | None) -> np.ndarray:
    if not espeak_cli_available():
        raise TtsError("espeak-ng is not installed (apt-get install espeak-ng), or use an 'espeaklib:' voice")
    cmd = ["espeak-ng", "-v", voice, "-s", str(int(rate_wpm)), "--stdout"]
    if pitch is not None:
        cmd += ["-p", str(int(pitch))]
    proc = subprocess.run(cmd + ["--", text], capture_output=True, timeout=60)
    if proc.returncode != 0 or not proc.stdout:
        raise TtsError(f"espeak-ng -v {voice} failed: {proc.stderr.decode(errors='replace').strip()}")
    pcm, rate = _parse_wav_bytes(proc.stdout)
    return as_mono_16k(pcm.astype(np.float32), rate)


class _EspeakLib:
    """ctypes binding to the libespeak-ng in ``espeakng-loader`` (synchronous mode, one per process)."""

    _lock = threading.Lock()
    _inst: "_EspeakLib | None" = None

    def __init__(self) -> None:
        import os

        import espeakng_loader

        self.lib = ctypes.CDLL(espeakng_loader.get_library_path())
        data = espeakng_loader.get_data_path()
        os.environ.setdefault("ESPEAK_DATA_PATH", data)
        self.lib.espeak_Initialize.restype = ctypes.c_int
        rate = self.lib.espeak_Initialize(2, 0, data.encode(), 0)  # AUDIO_OUTPUT_SYNCHRONOUS
        if rate <= 0:
            raise TtsError(f"libespeak-ng from espeakng-loader failed to initialise (data {data})")
        self.rate = rate
        self._chunks: list[np.ndarray] = []
        cb_type = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.c_void_p)

        def _cb(wav, n, _events):
            if n > 0 and wav:
                self._chunks.append(np.ctypeslib.as_array(wav, shape=(n,)).copy())
            return 0

        self._cb = cb_type(_cb)  # keep a reference: the C side holds the pointer
        self.lib.espeak_SetSynthCallback(self._cb)

    @classmethod
    def get(cls) -> "_EspeakLib":
        with cls._lock:
            if cls._inst is None:
                cls._inst = cls()
            return cls._inst

    def synth(self, text: str, voice: str, rate_wpm: int, pitch: int | None) -> np.ndarray:
        """One clip. libespeak-ng keeps some state between clips in a process (measured: the same sentence
        comes out a few ms longer or shorter after another one), so clips are reproducible per process
        sequence, not one by one; the ``espeak:`` CLI voices start a fresh process per clip."""
        with self._lock:
            if self.lib.espeak_SetVoiceByName(voice.encode()) != 0:
                raise TtsError(f"espeaklib: unknown voice {voice!r}")
            # every parameter on every call: the library keeps them between calls, and a clip must not
            # depend on what was synthesised before it (a variant's pitch, an earlier rate)
            self.lib.espeak_SetParameter(1, int(rate_wpm), 0)  # espeakRATE
            self.lib.espeak_SetParameter(2, 100, 0)  # espeakVOLUME
            self.lib.espeak_SetParameter(3, 50 if pitch is None else int(pitch), 0)  # espeakPITCH (50: the default)
            self.lib.espeak_SetParameter(4, 50, 0)  # espeakRANGE
            self.lib.espeak_SetParameter(7, 0, 0)  # espeakWORDGAP
            self._chunks = []
            buf = text.encode("utf-8")
            self.lib.espeak_Synth(ctypes.c_char_p(buf), ctypes.c_size_t(len(buf) + 1), 0, 1, 0, 0, None, None)
            self.lib.espeak_Synchronize()
            pcm = np.concatenate(self._chunks) if self._chunks else np.zeros(0, np.int16)
        return as_mono_16k(pcm.astype(np.float32) / 32768.0, self.rate)


@lru_cache(maxsize=4)
def _hibari(voice: str):
    from hibari import Hibari
    from hibari.voices import voice_path

    try:
        voice_path(voice, download_missing=False)
    except (FileNotFoundError, ValueError) as e:
        raise TtsError(f"hibari voice {voice!r} is not available offline (only {', '.join(_hibari_voices())})") from e
    return Hibari(voice=voice, threads=1)


def synthesize(
    text: str, voice: str = DEFAULT_VOICE, rate_wpm: int = 160, *, pitch: int | None = None, seed: int | None = None
) -> np.ndarray:
    """Speak ``text``; returns 16 kHz mono float32 in [-1, 1].

    Args:
        text: what to say.
        voice: ``engine:voice`` (see :func:`list_voices`).
        rate_wpm: speaking rate in words per minute (espeak's ``-s``; hibari's speed = rate / 160).
        pitch: espeak pitch 0-99 (``None`` = the voice's own).
        seed: hibari sampling seed (espeak is deterministic).
    """
    if not text.strip():
        raise TtsError("nothing to say: text is empty")
    if not _ESPEAK_RATE_RANGE[0] <= rate_wpm <= _ESPEAK_RATE_RANGE[1]:
        raise TtsError(f"rate_wpm must be in {_ESPEAK_RATE_RANGE}, got {rate_wpm}")
    engine, _, name = voice.partition(":")
    if not name:
        raise TtsError(f"voice {voice!r}: expected 'engine:voice', e.g. {DEFAULT_VOICE!r}")
    if engine == "espeak":
        out = _espeak_cli(text, name, rate_wpm, pitch)
    elif engine == "espeaklib":
        out = _EspeakLib.get().synth(text, name, rate_wpm, pitch)
    elif engine == "hibari":
        tts = _hibari(name)
        out = as_mono_16k(np.asarray(tts(text, speed=rate_wpm / 160.0, seed=seed), np.float32), tts.sample_rate)
    else:
        raise TtsError(f"voice {voice!r}: unknown engine {engine!r} (espeak, espeaklib, hibari)")
    return np.clip(out, -1.0, 1.0).astype(np.float32)


def voiced_extent(audio: np.ndarray, threshold: float = 0.01, sample_rate: int = SAMPLE_RATE) -> tuple[float, float]:
    """(start_s, end_s) of the samples above ``threshold`` (envelope over 10 ms): the gold extent of
    a synthesized utterance, excluding the engine's leading/trailing silence."""
    hop = sample_rate // 100
    n = len(audio) // hop
    if n == 0:
        return 0.0, 0.0
    env = np.abs(audio[: n * hop]).reshape(n, hop).max(axis=1)
    idx = np.flatnonzero(env >= threshold)
    if idx.size == 0:
        return 0.0, 0.0
    return idx[0] * hop / sample_rate, (idx[-1] + 1) * hop / sample_rate
