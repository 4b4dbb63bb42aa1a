"""corpus.speech.audio: any container -> 16 kHz mono float32, and named errors for bad files."""

from __future__ import annotations

import fractions

import numpy as np
import pytest

from corpus.speech.audio import SAMPLE_RATE, AudioError, as_mono_16k, load_audio, write_wav


def _encode(path, codec, rate, channels, seconds=1.0, fmt=None):
    import av

    t = np.arange(int(rate * seconds)) / rate
    tone = (0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)
    data = np.tile(tone, (channels, 1))
    with av.open(str(path), mode="w", format=fmt) as out:
        st = out.add_stream(codec, rate=rate, layout="stereo" if channels == 2 else "mono")
        frame_fmt = st.codec_context.format.name if st.codec_context.format else "fltp"
        dtype, scale = {
            "s16": (np.int16, 32767),
            "s32": (np.int32, 2**31 - 1),
            "flt": (np.float32, 1.0),
            "dbl": (np.float64, 1.0),
        }[frame_fmt.rstrip("p")]
        step = 1024
        for i in range(0, data.shape[1], step):
            chunk = data[:, i : i + step]
            arr = chunk if frame_fmt.endswith("p") else chunk.T.reshape(1, -1)
            f = av.AudioFrame.from_ndarray((arr * scale).astype(dtype), format=frame_fmt, layout=st.layout.name)
            f.sample_rate = rate
            f.pts = i
            f.time_base = fractions.Fraction(1, rate)
            for p in st.encode(f):
                out.mux(p)
        for p in st.encode():
            out.mux(p)
    return path


@pytest.mark.parametrize(
    "name,codec,rate,channels",
    [
        ("a.wav", "pcm_s16le", 44100, 2),
        ("a.flac", "flac", 48000, 1),
        ("a.mp3", "libmp3lame", 22050, 2),
        ("a.ogg", "libopus", 48000, 1),
        ("a.m4a", "aac", 44100, 2),
        ("a8k.wav", "pcm_s16le", 8000, 1),
    ],
)
def test_any_container_any_rate_becomes_16k_mono(tmp_path, name, codec, rate, channels):
    import av

    # PyAV's wheels (`av` is a core dependency) bundle an FFmpeg built with LAME, Opus and the native AAC/FLAC
    # encoders, so every codec here is always there: a missing one is a broken install, not an optional extra.
    assert av.Codec(codec, "w").type == "audio", f"{codec} encoder missing from PyAV's FFmpeg ({av.__version__})"
    p = _encode(tmp_path / name, codec, rate, channels)
    a = load_audio(p)
    assert a.dtype == np.float32 and a.ndim == 1
    assert abs(len(a) / SAMPLE_RATE - 1.0) < 0.08  # codec priming/padding only
    # the 440 Hz tone survives resampling and downmixing
    spec = np.abs(np.fft.rfft(a[2000:14000]))
    assert abs(np.argmax(spec) * SAMPLE_RATE / 12000 - 440) < 5


def test_audio_track_of_a_video(tmp_path):
    import av

    p = tmp_path / "v.mp4"
    with av.open(str(p), "w") as out:
        vs = out.add_stream("mpeg4", rate=10)
        vs.width, vs.height, vs.pix_fmt = 32, 32, "yuv420p"
        aus = out.add_stream("aac", rate=16000, layout="mono")
        for i in range(10):
            f = av.VideoFrame.from_ndarray(np.zeros((32, 32, 3), np.uint8), format="rgb24")
            f.pts = i
            for pk in vs.encode(f):
                out.mux(pk)
        fmt = aus.codec_context.format.name
        for i in range(0, 16000, 1024):
            f = av.AudioFrame.from_ndarray(np.full((1, 1024), 0.1, np.float32), format=fmt, layout="mono")
            f.sample_rate, f.pts = 16000, i
            for pk in aus.encode(f):
                out.mux(pk)
        for s in (vs, aus):
            for pk in s.encode():
                out.mux(pk)
    assert abs(len(load_audio(p)) / SAMPLE_RATE - 1.0) < 0.1


def test_write_wav_roundtrip_is_atomic_and_exact(tmp_path):
    x = (0.5 * np.sin(np.linspace(0, 100, 16000))).astype(np.float32)
    p = write_wav(tmp_path / "sub" / "x.wav", x)
    assert list(tmp_path.joinpath("sub").iterdir()) == [p]  # no temp file left behind
    y = load_audio(p)
    assert y.shape == x.shape and np.max(np.abs(x - y)) < 1e-3


def test_missing_empty_corrupt_truncated_and_videoonly_files_name_the_problem(tmp_path):
    with pytest.raises(AudioError, match="not found"):
        load_audio(tmp_path / "nope.wav")
    (tmp_path / "empty.wav").write_bytes(b"")
    with pytest.raises(AudioError, match=r"empty.wav: file is empty"):
        load_audio(tmp_path / "empty.wav")
    (tmp_path / "junk.mp3").write_bytes(bytes(range(256)) * 50)
    with pytest.raises(
        AudioError,
        match=r"junk.mp3: (not a readable|the file has no audio|audio stream is corrupt|the audio stream decodes to 0)",
    ):
        load_audio(tmp_path / "junk.mp3")
    good = write_wav(tmp_path / "good.wav", np.zeros(32000, np.float32) + 0.1)
    (tmp_path / "trunc.wav").write_bytes(good.read_bytes()[:30000])
    with pytest.raises(AudioError, match=r"trunc.wav: truncated WAV"):
        load_audio(tmp_path / "trunc.wav")
    assert len(load_audio(tmp_path / "trunc.wav", allow_truncated=True)) > 10000
    hdr_only = good.read_bytes()[:44]
    (tmp_path / "hdr.wav").write_bytes(hdr_only)
    with pytest.raises(AudioError, match="hdr.wav"):
        load_audio(tmp_path / "hdr.wav")
    from corpus_helpers import write_video

    v = write_video(tmp_path / "silent_video.mp4", 5)
    with pytest.raises(AudioError, match="no audio stream"):
        load_audio(v)


def test_too_low_sample_rate_is_refused(tmp_path):
    with pytest.raises(AudioError, match="too low for speech"):
        as_mono_16k(np.zeros(100, np.float32), 2000)


def test_in_memory_arrays_stereo_int16_resampled():
    x = (np.ones((4410, 2)) * 1000).astype(np.int16)
    y = as_mono_16k(x, 44100)
    assert y.ndim == 1 and abs(len(y) - 1600) <= 1 and y.dtype == np.float32
