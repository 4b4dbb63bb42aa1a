"""Small real fixtures for the corpus tests: TTS speech, a PyAV-written video, a sync tone, a manifest.

Built with the pip-installed espeak-ng library (``espeaklib:`` voices), so they work without the Debian
espeak-ng package. Cached per test process.
"""

from __future__ import annotations

import fractions
import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from corpus.speech.audio import SAMPLE_RATE, write_wav
from corpus.sync import sync_tone

TEXTS = ("Take a right.", "You need to slow down.", "Good job, keep going.")


@lru_cache(maxsize=None)
def speech(text: str, voice: str = "espeaklib:en-us", rate: int = 160) -> np.ndarray:
    from corpus.tts import synthesize, voiced_extent

    a = synthesize(text, voice=voice, rate_wpm=rate)
    s, e = voiced_extent(a)
    return a[int(s * SAMPLE_RATE) : int(e * SAMPLE_RATE)]


def write_video(path: Path, n_frames: int, fps: int = 10, size=(64, 48)) -> Path:
    import av

    with av.open(str(path), mode="w") as out:
        st = out.add_stream("mpeg4", rate=fps)
        st.width, st.height, st.pix_fmt = size[0], size[1], "yuv420p"
        st.time_base = fractions.Fraction(1, fps)
        for i in range(n_frames):
            img = np.full((size[1], size[0], 3), (i * 7) % 255, np.uint8)
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = i
            for p in st.encode(f):
                out.mux(p)
        for p in st.encode():
            out.mux(p)
    return path


def make_session(
    folder: Path,
    sid: str = "s1",
    offset_s: float = 0.8,
    fps: int = 10,
    duration_s: float = 9.0,
    starts=(1.0, 3.6, 6.4),
    texts=TEXTS,
    noise: float = 0.003,
    seed: int = 0,
) -> dict:
    """A session folder with audio.wav (tone at ``offset_s``, speech at video times ``starts``), video.mp4,
    gold.json (the same schema as ``nli corpus synth``). Returns the manifest entry."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    n = int((offset_s + duration_s + 0.5) * SAMPLE_RATE)
    audio = (noise * rng.normal(size=n)).astype(np.float32)
    tone = sync_tone()
    i = int(offset_s * SAMPLE_RATE)
    audio[i : i + tone.size] += tone
    gold = []
    for t, text in zip(starts, texts):
        a = speech(text)
        j = int((offset_s + t) * SAMPLE_RATE)
        audio[j : j + a.size] += a
        end = t + a.size / SAMPLE_RATE
        gold.append(
            {
                "text": text,
                "label": "",
                "labels": [],
                "start_s": t,
                "end_s": end,
                "start_frame": int(t * fps),
                "end_frame": int(end * fps),
                "event_frame": int(t * fps),
                "event": "",
                "event_s": t,
            }
        )
    write_wav(folder / "audio.wav", audio)
    write_video(folder / "video.mp4", int(duration_s * fps), fps)
    (folder / "gold.json").write_text(
        json.dumps(
            {"session_id": sid, "offset_s": offset_s, "fps": fps, "n_frames": int(duration_s * fps), "utterances": gold}
        )
    )
    return {
        "session_id": sid,
        "audio": f"{folder.name}/audio.wav",
        "video": f"{folder.name}/video.mp4",
        "training_level": "trained",
        "participant_id": "p1",
        "gold": f"{folder.name}/gold.json",
    }
