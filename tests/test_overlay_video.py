"""OverlayVideo (rl_eval/live/overlay.py), the mp4 of `nli live --video` and the live demo: real frames of a
highway-env task through the real H.264/AAC encoders, decoded back with PyAV and checked pixel by pixel.

Frames are timed by the wall clock (``start(t0)``), so the tests pace them on a schedule of 1/fps and read the
timing back from the file.
"""

from __future__ import annotations

import time
from types import SimpleNamespace

import av
import numpy as np
import pytest

from corpus.speech.audio import SAMPLE_RATE, load_audio
from rl_eval.live.overlay import OverlayVideo

FPS = 20
SIZE = 240
BAND = slice(0, 64)  # the caption band the overlay blacks out and writes into (fixed height, not scaled)
BODY = slice(70, SIZE - 26)  # the picture between the caption band and the status line


@pytest.fixture(scope="module")
def road_frame() -> np.ndarray:
    """One real rgb_array render of the lane-following task (the recorder's usual input)."""
    from rl_eval.envs import make_env

    env = make_env("lane_following", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    env.close()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 5
    return frame


def _record(path, frame, n, *, captions=None, env_for=None, audio=None, pace=True):
    """``n`` frames, one every >= 1/FPS s (when ``pace``: never faster, so none is thinned out); ``captions[i]`` =
    kwargs for caption() before frame ``i``. Returns the recorder, and the wall-clock window of each add() and
    the time of each caption, in s since start(t0)."""
    rec = OverlayVideo(path, fps=FPS, size=SIZE, audio=audio)
    t0 = time.monotonic()
    rec.start(t0)
    windows, said = [], {}
    for i in range(n):
        if captions and i in captions:
            said[i] = time.monotonic() - t0
            rec.caption(**captions[i])
        env = env_for(i) if env_for else SimpleNamespace(applied=[], total_steps=i)
        before = time.monotonic() - t0
        rec.add(frame, env, {"speed": 5.0, "overridden": False})
        windows.append((before, time.monotonic() - t0))
        if pace:
            time.sleep(1.0 / FPS)
    assert not path.exists(), "the mp4 must appear only once close() has finished it"
    rec.close()
    assert path.is_file()
    rec.windows, rec.said = windows, said
    return rec


def _decode(path):
    with av.open(str(path)) as c:
        v = c.streams.video[0]
        info = {
            "width": v.width,
            "height": v.height,
            "average_rate": float(v.average_rate),
            "streams": sorted(s.type for s in c.streams),
        }
        frames = [(float(f.time), f.to_ndarray(format="rgb24")) for f in c.decode(video=0)]
    return info, frames


def _band_changed(a, b) -> int:
    """Pixels of the caption band that differ by more than codec noise."""
    return int((np.abs(a[BAND].astype(int) - b[BAND].astype(int)).max(axis=2) > 60).sum())


def test_frames_size_fps_and_wall_clock_timing_survive_the_round_trip(tmp_path, road_frame):
    rec = _record(tmp_path / "v.mp4", road_frame, 30)
    info, frames = _decode(tmp_path / "v.mp4")
    assert rec.frames == 30 and len(frames) == 30
    assert (info["width"], info["height"]) == (SIZE, SIZE) and info["streams"] == ["video"]
    assert all(f.shape == (SIZE, SIZE, 3) for _, f in frames)
    # each frame sits at the wall-clock time it was added (ms timestamps), so the video plays in real time
    for (t, _), (lo, hi) in zip(frames, rec.windows):
        assert lo - 0.0015 <= t <= hi + 0.0015, (t, lo, hi)
    # the frame rate the file declares is the rate the frames came at: FPS, or a little less under load
    came = (len(frames) - 1) / (frames[-1][0] - frames[0][0])
    assert abs(info["average_rate"] - came) < 0.05 * came and 0.6 * FPS < came <= FPS * 1.01, (info, came)
    # the picture is the env frame, resized: its body matches the source, the band is the overlay's black
    from PIL import Image

    want = np.asarray(Image.fromarray(road_frame).convert("RGB").resize((SIZE, SIZE))).astype(int)
    assert np.abs(frames[3][1][BODY].astype(int) - want[BODY]).mean() < 6
    band = frames[3][1][BAND]
    assert (band.max(axis=2) < 40).mean() > 0.8  # black behind the (short, empty-caption) text


def test_a_caption_changes_the_band_while_it_shows_and_then_clears(tmp_path, road_frame):
    # a caption shows for 2.5 s after it is given; record until well after that
    n = 70
    rec = _record(
        tmp_path / "c.mp4",
        road_frame,
        n,
        captions={10: {"heard": "take a left, take left, left", "applied": "turn_left: steer=-0.2 for 1s"}},
    )
    _, frames = _decode(tmp_path / "c.mp4")
    assert len(frames) == n
    said = rec.said[10]
    added = [lo for lo, _ in rec.windows]
    before = frames[5][1]
    shown = [f for (_, f), t in zip(frames, added) if said + 0.05 < t < said + 2.4]
    after = [f for (_, f), t in zip(frames, added) if t > said + 2.6]
    assert len(shown) > 20 and after, (said, added)
    assert all(_band_changed(before, f) > 200 for f in shown), "the caption did not change the overlay band"
    assert all(_band_changed(shown[0], f) < 40 for f in shown)  # the same caption on every frame while it shows
    assert all(_band_changed(before, f) < 40 for f in after), "the caption was still on screen after its 2.5 s"
    # only the band carries the caption: the picture below it is untouched
    assert np.abs(before[BODY].astype(int) - shown[0][BODY].astype(int)).mean() < 2


def test_the_newest_applied_instruction_is_captioned_from_the_env(tmp_path, road_frame):
    from nli_taxonomy import load_taxonomy
    from nli_taxonomy.instruction import Instruction, command_for
    from rl_eval.commands import TimedInstruction

    tax = load_taxonomy()
    applied: list = []

    def env_for(i):
        if i == 8:  # what the live wrapper does when it applies an instruction on a step
            ins = Instruction(
                "slow down please",
                tax.type_of("slow_down"),
                "slow_down",
                0.97,
                command_for(tax, "slow_down"),
                ("slow_down",),
            )
            now = time.monotonic()
            applied.append(
                TimedInstruction(ins, stamps={"speech_end": now - 0.3, "applied": now}, source="test", applied_step=i)
            )
        return SimpleNamespace(applied=list(applied), total_steps=i)

    _record(tmp_path / "a.mp4", road_frame, 20, env_for=env_for)
    _, frames = _decode(tmp_path / "a.mp4")
    assert _band_changed(frames[4][1], frames[14][1]) > 200, "an applied instruction was not captioned"


def test_an_unpaced_loop_is_thinned_to_at_most_twice_the_frame_rate(tmp_path, road_frame):
    t = time.monotonic()
    rec = _record(tmp_path / "u.mp4", road_frame, 60, pace=False)
    elapsed = time.monotonic() - t
    _, frames = _decode(tmp_path / "u.mp4")
    assert len(frames) == rec.frames >= 1
    assert rec.frames <= 2 * FPS * elapsed + 1, (rec.frames, elapsed)
    times = [t for t, _ in frames]
    assert all(b - a >= 0.5 / FPS - 1e-3 for a, b in zip(times, times[1:])), times


def test_the_coach_audio_is_muxed_on_the_same_clock(tmp_path, road_frame):
    tone = (0.3 * np.sin(2 * np.pi * 440 * np.arange(3 * SAMPLE_RATE) / SAMPLE_RATE)).astype(np.float32)
    rec = _record(tmp_path / "s.mp4", road_frame, 30, audio=tone)
    info, frames = _decode(tmp_path / "s.mp4")
    assert info["streams"] == ["audio", "video"] and len(frames) == rec.frames == 30
    a = load_audio(tmp_path / "s.mp4")
    video_s = frames[-1][0]
    assert abs(a.size / SAMPLE_RATE - video_s) < 0.1, (a.size / SAMPLE_RATE, video_s)  # cut to the video
    spec = np.abs(np.fft.rfft(a[2000 : 2000 + 8000]))
    assert abs(np.argmax(spec) * SAMPLE_RATE / 8000 - 440) < 5  # the coach's audio, not silence


def test_close_without_frames_and_twice_is_harmless(tmp_path):
    rec = OverlayVideo(tmp_path / "e.mp4", fps=FPS, size=SIZE)
    rec.close()  # never started: nothing to write
    assert not (tmp_path / "e.mp4").exists()
    rec.add(np.zeros((10, 10, 3), np.uint8), SimpleNamespace(), {})  # before start: ignored
    assert rec.frames == 0
