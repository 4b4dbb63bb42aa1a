"""Synthetic coaching sessions (``nli corpus synth``): real highway-env driving video, a scripted coach
reacting to it in TTS speech, background noise and a sync tone, plus gold timings, frames and labels.

This stands in for the paper's data collection (participants watching agents at four training levels
and coaching aloud) so the pipeline can be run and measured without recording anyone:

* training levels (the paper's non-trained / mid-trained / trained / autopilot agents):
  ``non_trained`` = random actions; ``mid_trained`` = a noisy, badly tuned lane-keeping PID;
  ``trained`` = a well-tuned lane-keeping + speed PID; ``autopilot`` = highway-env's own controlled
  vehicle (its built-in lane-following steering and speed controller, meta-action ``IDLE``);
* the coach detects events (crash, off road, drifting left/right, oscillating, too slow, too fast,
  smooth driving) and speaks after a human-like reaction delay (log-normal, median ~0.7 s), never
  over itself, using ONLY test-split utterances (``load_instruction_corpus()["test"]``) whose primary
  label matches the event;
* several TTS voices at varied speaking rates, background noise at a chosen SNR, and a sync tone in
  the audio at the moment the video starts, after a known (random by default) lead-in.

Each session folder gets ``video.mp4`` (10 fps), ``audio.wav`` (16 kHz), ``gold.json``; the output
folder gets ``manifest.json`` (offsets left null, so ``nli transcribe`` must find the tone) and
``synth_config.json``.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from corpus.speech.audio import SAMPLE_RATE, write_wav
from corpus.session import TRAINING_LEVELS, write_manifest
from corpus.sync import sync_tone
from nli_taxonomy.atomic import atomic_path, atomic_write_json
from nli_taxonomy.config_base import ConfigBase

log = logging.getLogger("corpus")

# event -> subtypes the coach may answer with (first = most likely). Subtype ids come from the taxonomy;
# this table is the coach's *policy*, checked against the taxonomy at run time.
EVENT_RESPONSES: dict[str, tuple[str, ...]] = {
    "crash": ("accident", "terrible"),
    "off_road": ("mistake", "terrible", "bad"),
    "drift_right": ("turn_left",),
    "drift_left": ("turn_right",),
    "oscillating": ("go_straight",),
    "too_slow": ("speed_up",),
    "too_fast": ("slow_down", "stop"),
    "smooth": ("great", "good"),
    "idle": ("describe", "causal", "none"),
}


DEFAULT_VOICE_MIX: tuple[tuple[str, float], ...] = (
    ("hibari:heart", 0.5),
    ("espeaklib:en-us", 0.3),
    ("espeaklib:en-gb-x-rp", 0.2),
)
"""Default voices and their shares. Chosen by measured intelligibility to the default STT (tiny.en WER on 20
test-split utterances, no noise): hibari heart 2 %, espeak en-us 9 %, en-gb-x-rp 18 %; espeak's "+f3"/"+m3"/
"+klatt2" variants and pitch shifts scored 16-30 %, so they are available (``--voice``) but not the default.
``espeaklib:`` falls back to the ``espeak:`` command line when only that is installed."""


@dataclass(frozen=True)
class SynthConfig(ConfigBase):
    """Options of ``nli corpus synth``; written to ``synth_config.json``."""

    sessions: int = 4
    """Number of sessions; training levels cycle through the paper's four."""
    duration_s: float = 40.0
    """Video length per session, seconds."""
    fps: int = 10
    """Video frame rate (also the control rate)."""
    seed: int = 0
    levels: tuple[str, ...] = TRAINING_LEVELS
    """Training levels to cycle through."""
    voices: tuple[str, ...] = ()
    """TTS voices (engine:voice), drawn uniformly; empty = :data:`DEFAULT_VOICE_MIX` (those available)."""
    rate_wpm: tuple[int, int] = (140, 180)
    """Speaking rate range (words per minute)."""
    snr_db: float = 20.0
    """Speech-to-noise ratio of the background noise."""
    offset_s: float | None = None
    """Lead-in before the video starts (the sync tone), seconds; None = random in [0.5, 3]."""
    reaction_median_s: float = 0.7
    """Median coach reaction delay (log-normal, sigma 0.25, clipped to [0.35, 1.6] s)."""
    min_gap_s: float = 1.2
    """Minimum silence between two utterances."""
    idle_after_s: float = 4.0
    """With nothing happening for this long, the coach praises or chats."""
    env_id: str = "racetrack-v1"
    width: int = 320
    height: int = 192

    def validate(self) -> None:
        for name in ("duration_s", "snr_db", "offset_s"):  # NaN passes comparisons, and JSON cannot hold it
            v = getattr(self, name)
            if v is not None and not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number, got {v}")
        if self.sessions < 1:
            raise ValueError(f"sessions must be >= 1, got {self.sessions}")
        if not 5.0 <= self.duration_s <= 3600.0:
            raise ValueError(f"duration_s must be in [5, 3600], got {self.duration_s}")
        bad = [lv for lv in self.levels if lv not in TRAINING_LEVELS]
        if bad or not self.levels:
            raise ValueError(f"levels {bad or '()'}: choose from {', '.join(TRAINING_LEVELS)}")
        if not 1 <= self.fps <= 60:
            raise ValueError(f"fps must be in [1, 60], got {self.fps}")


# --------------------------------------------------------------------------- driving
def _make_env(cfg: SynthConfig, level: str):
    # highway-env turns rendering OFF (black frames) when SDL_VIDEODRIVER is "dummy"; SDL's "offscreen"
    # driver needs no display and keeps rendering on
    if os.environ.get("SDL_VIDEODRIVER", "dummy") == "dummy":
        os.environ["SDL_VIDEODRIVER"] = "offscreen"
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers the environments)

    action = {"type": "ContinuousAction", "longitudinal": True, "lateral": True}
    return gym.make(
        cfg.env_id,
        render_mode="rgb_array",
        config={
            "simulation_frequency": cfg.fps,
            "policy_frequency": cfg.fps,
            "screen_width": cfg.width,
            "screen_height": cfg.height,
            "duration": 10_000,
            "other_vehicles": 1,
            "action": action,
            "offscreen_rendering": True,
        },
    )


def _install_autopilot(env, target_speed: float = 8.0) -> None:
    """Hand the ego car to highway-env's own controller: an ``IDMVehicle`` (lane-following steering
    controller + IDM speed control) replaces it; the actions we pass are then ignored."""
    from highway_env.vehicle.behavior import IDMVehicle

    u = env.unwrapped
    old = u.vehicle
    auto = IDMVehicle(
        u.road,
        old.position,
        heading=old.heading,
        speed=old.speed,
        target_lane_index=old.lane_index,
        target_speed=target_speed,
    )
    auto.enable_lane_change = False
    auto.target_speed = target_speed
    u.road.vehicles[u.road.vehicles.index(old)] = auto
    u.controlled_vehicles[0] = auto


def _lane_state(env) -> tuple[float, float, float]:
    """(lateral offset m (+ = right of centre), heading error rad, speed m/s) of the ego vehicle."""
    v = env.unwrapped.vehicle
    lane = env.unwrapped.road.network.get_lane(v.lane_index)
    s, lat = lane.local_coordinates(v.position)
    he = (lane.heading_at(s) - v.heading + np.pi) % (2 * np.pi) - np.pi
    return float(lat), float(he), float(v.speed)


class _Driver:
    """The four training levels as policies."""

    def __init__(self, level: str, rng: np.random.Generator) -> None:
        self.level, self.rng = level, rng
        self.noise = 0.0

    def act(self, env):
        if self.level == "autopilot":
            return np.zeros(2)  # ignored: highway-env's IDMVehicle drives (see _install_autopilot)
        if self.level == "non_trained":
            return self.rng.uniform(-1, 1, size=2)
        lat, he, speed = _lane_state(env)
        if self.level == "trained":
            steer = -0.35 * lat + 1.2 * he
            acc = 0.4 * (8.0 - speed)
        else:  # mid_trained: weak, laggy gains and wandering noise
            self.noise = 0.92 * self.noise + self.rng.normal(0, 0.12)
            steer = -0.12 * lat + 0.5 * he + self.noise
            acc = 0.25 * (self.rng.choice([4.0, 9.0, 13.0], p=[0.3, 0.4, 0.3]) - speed)
        return np.clip(np.array([acc, steer]), -1, 1)


def drive(cfg: SynthConfig, level: str, rng: np.random.Generator, seed: int):
    """Run the level's policy for ``duration_s``; yields (frame RGB, state dict) per control step."""
    env = _make_env(cfg, level)
    driver = _Driver(level, rng)
    env.reset(seed=seed)
    if level == "autopilot":
        _install_autopilot(env)
    n = int(round(cfg.duration_s * cfg.fps))
    episode_seed = seed
    for i in range(n):
        a = driver.act(env)
        _, _, term, trunc, _ = env.step(a)
        v = env.unwrapped.vehicle
        lat, he, speed = _lane_state(env)
        steer = float(v.action.get("steering", 0.0)) if level == "autopilot" else float(a[1])
        state = {
            "t": i / cfg.fps,
            "lat": lat,
            "heading_err": he,
            "speed": speed,
            "steer": steer,
            "crashed": bool(v.crashed),
            "on_road": bool(v.on_road),
        }
        frame = env.render()
        yield frame, state
        if term or trunc or v.crashed or not v.on_road:
            episode_seed += 1
            env.reset(seed=episode_seed)
            if level == "autopilot":
                _install_autopilot(env)
    env.close()


# --------------------------------------------------------------------------- coach
class EventDetector:
    """Turns the per-step state into coaching events (each reported once at its onset)."""

    def __init__(self, fps: int, idle_after_s: float) -> None:
        self.fps, self.idle_after = fps, idle_after_s
        self.hist: list[dict] = []
        self.last_event_t = 0.0
        self.active: set[str] = set()

    def step(self, s: dict) -> list[str]:
        self.hist.append(s)
        w = self.hist[-self.fps * 2 :]
        now: set[str] = set()
        if s["crashed"]:
            now.add("crash")
        elif not s["on_road"]:
            now.add("off_road")
        else:
            recent = self.hist[-max(self.fps // 2, 1) :]
            if all(h["lat"] > 1.0 for h in recent):
                now.add("drift_right")
            elif all(h["lat"] < -1.0 for h in recent):
                now.add("drift_left")
            flips = sum(
                1 for a, b in zip(w, w[1:]) if np.sign(a["steer"]) != np.sign(b["steer"]) and abs(b["steer"]) > 0.3
            )
            if flips >= 4:
                now.add("oscillating")
            if len(w) >= self.fps * 2 and all(h["speed"] < 5.0 for h in w):
                now.add("too_slow")
            if s["speed"] > 11.5:
                now.add("too_fast")
        onsets = sorted(now - self.active)
        self.active = now
        if onsets:
            self.last_event_t = s["t"]
        elif s["t"] - self.last_event_t >= self.idle_after:
            smooth = all(abs(h["lat"]) < 0.7 and h["on_road"] for h in self.hist[-self.fps * 3 :])
            onsets = ["smooth" if smooth else "idle"]
            self.last_event_t = s["t"]
        return onsets


def _test_utterances(taxonomy) -> dict[str, list[dict]]:
    """Test-split utterances by primary label (the held-out split: the only one a coach may speak)."""
    from corpus.instructions import load_instruction_corpus

    test = load_instruction_corpus()["test"]
    names = test.features["label"].names
    by: dict[str, list[dict]] = {}
    for row in test:
        by.setdefault(names[row["label"]], []).append(
            {"id": row["id"], "text": row["text"], "labels": [names[i] for i in row["labels"]]}
        )
    unknown = set(s for v in EVENT_RESPONSES.values() for s in v) - set(taxonomy.label_names)
    if unknown:
        raise ValueError(f"corpus.synth.EVENT_RESPONSES names subtypes not in the taxonomy: {sorted(unknown)}")
    return by


@dataclass
class GoldUtterance:
    text: str
    label: str
    labels: list[str]
    corpus_id: str
    event: str
    event_s: float
    event_frame: int
    start_s: float
    end_s: float
    start_frame: int
    end_frame: int
    voice: str
    rate_wpm: int


def _noise(n: int, rng: np.random.Generator) -> np.ndarray:
    """Road/cabin noise: brown noise (engine rumble) plus a little white (wind)."""
    brown = np.cumsum(rng.normal(0, 1, n))
    brown -= np.convolve(brown, np.ones(801) / 801, mode="same")  # high-pass the drift away
    brown /= np.std(brown) + 1e-9
    white = rng.normal(0, 1, n)
    x = 0.85 * brown + 0.3 * white
    return (x / (np.std(x) + 1e-9)).astype(np.float32)


def _write_video(path: Path, frames: list[np.ndarray], fps: int) -> None:
    import fractions

    import av

    with atomic_path(path) as tmp, av.open(str(tmp), mode="w") as out:
        codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
        st = out.add_stream(codec, rate=fps)
        st.width, st.height, st.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        st.time_base = fractions.Fraction(1, fps)
        if codec == "libx264":
            st.options = {"preset": "veryfast", "crf": "28"}
        for i, f in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts = i
            for pkt in st.encode(vf):
                out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)


def synth_session(
    cfg: SynthConfig,
    index: int,
    out_dir: Path,
    by_label: dict[str, list[dict]],
    voices: list[str],
    weights: list[float] | None = None,
) -> dict:
    """Render one session into ``out_dir/<session_id>/``; returns its manifest entry."""
    from corpus.tts import synthesize, voiced_extent

    level = cfg.levels[index % len(cfg.levels)]
    sid = f"synth-{index:02d}-{level}"
    rng = np.random.default_rng([cfg.seed, index])
    sdir = out_dir / sid
    sdir.mkdir(parents=True, exist_ok=True)
    offset = cfg.offset_s if cfg.offset_s is not None else float(rng.uniform(0.5, 3.0))
    detector = EventDetector(cfg.fps, cfg.idle_after_s)
    frames: list[np.ndarray] = []
    events: list[dict] = []
    gold: list[GoldUtterance] = []
    busy_until = 0.0  # video clock: the coach is speaking (or just spoke) until then
    clips: list[tuple[float, np.ndarray]] = []
    used: dict[str, int] = {}
    for frame, state in drive(cfg, level, rng, seed=cfg.seed * 1000 + index):
        frames.append(frame)
        for ev in detector.step(state):
            if ev == "smooth" and rng.random() < 0.35:
                ev = "idle"  # coaches also chat, describe and explain when all is well
            events.append({"event": ev, "t_s": state["t"], "frame": len(frames) - 1})
            start = state["t"] + float(np.clip(rng.lognormal(np.log(cfg.reaction_median_s), 0.25), 0.35, 1.6))
            if start < busy_until:
                continue  # a real coach skips what happens while they are talking
            options = [s for s in EVENT_RESPONSES[ev] if by_label.get(s)]
            if not options:
                continue
            label = options[0] if rng.random() < 0.7 else str(rng.choice(options))
            pool = by_label[label]
            k = used.get(label, int(rng.integers(len(pool))))
            used[label] = k + 1
            utt = pool[k % len(pool)]
            p = np.asarray(weights or [1.0] * len(voices), float)
            voice = voices[int(rng.choice(len(voices), p=p / p.sum()))]
            rate = int(rng.integers(cfg.rate_wpm[0], cfg.rate_wpm[1] + 1))
            audio = synthesize(utt["text"], voice=voice, rate_wpm=rate, seed=int(rng.integers(1 << 30)))
            v0, v1 = voiced_extent(audio)
            if v1 <= v0:
                continue
            audio = audio[int(v0 * SAMPLE_RATE) : int(v1 * SAMPLE_RATE)]
            audio = audio / (np.sqrt(np.mean(audio**2)) + 1e-9) * 0.08  # about -22 dBFS RMS
            end = start + len(audio) / SAMPLE_RATE
            if end > cfg.duration_s - 0.2:
                continue
            clips.append((start, audio))
            busy_until = end + cfg.min_gap_s
            f = lambda t: int(min(max(np.floor(t * cfg.fps + 1e-9), 0), len(frames) - 1 + 10**9))  # noqa: E731
            gold.append(
                GoldUtterance(
                    utt["text"],
                    label,
                    utt["labels"],
                    utt["id"],
                    ev,
                    state["t"],
                    len(frames) - 1,
                    round(start, 4),
                    round(end, 4),
                    f(start),
                    f(end),
                    voice,
                    rate,
                )
            )
    n_frames = len(frames)
    for g in gold:  # frames are known now: clamp to the last one
        g.start_frame, g.end_frame = min(g.start_frame, n_frames - 1), min(g.end_frame, n_frames - 1)
    _write_video(sdir / "video.mp4", frames, cfg.fps)
    total = offset + cfg.duration_s + 1.0
    n = int(total * SAMPLE_RATE)
    speech = np.zeros(n, np.float32)
    for start, a in clips:
        i = int(round((offset + start) * SAMPLE_RATE))
        speech[i : i + len(a)] += a[: n - i]
    noise_rms = 0.08 / (10 ** (cfg.snr_db / 20))
    mix = speech + noise_rms * _noise(n, rng)
    tone = sync_tone(SAMPLE_RATE)
    i = int(round(offset * SAMPLE_RATE))
    mix[i : i + len(tone)] += tone
    write_wav(sdir / "audio.wav", np.clip(mix, -1, 1))
    gold_doc = {
        "session_id": sid,
        "training_level": level,
        "offset_s": offset,
        "fps": cfg.fps,
        "n_frames": n_frames,
        "duration_s": cfg.duration_s,
        "snr_db": cfg.snr_db,
        "utterances": [asdict(g) for g in gold],
        "events": events,
    }
    atomic_write_json(sdir / "gold.json", gold_doc)
    return {
        "session_id": sid,
        "audio": f"{sid}/audio.wav",
        "video": f"{sid}/video.mp4",
        "participant_id": f"tts-coach-{index % 3}",
        "training_level": level,
        "offset_s": None,
        "gold": f"{sid}/gold.json",
    }


def synth_sessions(cfg: SynthConfig, out_dir: str | os.PathLike, progress=None) -> Path:
    """Render ``cfg.sessions`` sessions into ``out_dir``; returns the manifest path."""
    from nli_taxonomy import load_taxonomy

    from corpus.tts import TtsError, list_voices

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    voices, weights = list(cfg.voices), [1.0] * len(cfg.voices)
    if not voices:
        avail = set(list_voices())
        for v, w in DEFAULT_VOICE_MIX:
            alt = v.replace("espeaklib:", "espeak:")
            if v in avail or alt in avail:
                voices.append(v if v in avail else alt)
                weights.append(w)
    if not voices:
        raise TtsError("no TTS voice available: install espeak-ng or espeakng-loader / hibari-tts")
    by_label = _test_utterances(load_taxonomy())
    entries = []
    for i in range(cfg.sessions):
        entries.append(synth_session(cfg, i, out, by_label, voices, weights))
        if progress:
            progress(entries[-1]["session_id"])
    (out / "synth_config.json").write_text(
        json.dumps({**cfg.to_dict(), "voices_used": voices, "voice_weights": weights}, indent=2)
    )
    return write_manifest(out / "manifest.json", entries)
