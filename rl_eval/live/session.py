"""``nli live`` end to end: an environment (driven or trained), the listener, the keyboard, the
live log, and the report.

>>> result = run_live(LiveConfig(source="coach.wav", steps=600, out="runs/live"))  # doctest: +SKIP
>>> result.summary["total"].p95_ms                                                  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, TextIO

import numpy as np

from nli_taxonomy.atomic import atomic_write_json, atomic_write_jsonl
from nli_taxonomy.config_base import ConfigBase
from nli_taxonomy.outdir import check_output, claim_output
from rl_eval.algos.callbacks import Callback
from rl_eval.commands import InstructionQueue, load_interpreter
from corpus.speech.endpointing import EndpointerOptions, StreamingEndpointer
from rl_eval.live.latency import StageSummary, summarize, write_report
from rl_eval.live.loop import KeyboardShortcuts, LiveListener, LiveLog, instruction_row
from corpus.speech.sources import AudioSource, MicrophoneSource, open_source
from rl_eval.wrappers import InstructionWrapper

log = logging.getLogger("rl_eval.live")

STT_ENGINES = ("whisper-short", "faster-whisper", "vosk")
"""``vosk`` runs streaming in the live loop (partial results while the coach talks)."""
MODES = ("drive", "train")


@dataclass
class LiveConfig(ConfigBase):
    """One ``nli live`` run (written to ``config.json`` next to the report)."""

    source: str = "mic"
    """'mic' or an audio file played as a live stream"""
    realtime: bool = True
    """play a file at speaking speed (False: as fast as it is read, for tests)"""
    device: str | None = None
    """microphone: PortAudio device index or name (default: the system's input)"""
    env: str = "full_lap"
    """rl_eval task: lane_following | full_lap | avoidance"""
    mode: str = "drive"
    """drive: a lane-keeping controller drives episodes; train: PPO trains while you speak"""
    model: str | None = None
    """interpreter model folder (default: the one shipped in nli_taxonomy/models/default)"""
    stt: str = "whisper-short"
    """whisper-short (fast, default) | faster-whisper (standard 30 s window) | vosk (needs --stt-model)"""
    stt_model: str | None = None
    """STT model folder (default: the bundled tiny.en; required for vosk)"""
    stt_threads: int | None = None
    """CTranslate2 threads for speech-to-text (default: 2 when driving, 1 when training: training
    holds one core, so one STT thread keeps off it; speculation hides the slower decode)"""
    min_silence_ms: int = 250
    """trailing silence that ends an utterance"""
    vad_threshold: float = 0.5
    """Silero speech probability that opens an utterance"""
    max_utterance_s: float = 8.0
    """force-close an utterance this long"""
    steps: int | None = None
    """env steps to run (None: until the source ends, + tail_s; for mic: until Ctrl-C)"""
    tail_s: float = 1.5
    """keep stepping this long after the source ended, so the last command lands"""
    pace: bool | None = None
    """step at the env's control rate (default: yes when driving from a real-time source)"""
    keyboard: bool = False
    """also read keyboard shortcuts from stdin (keys from the taxonomy; '?' lists them)"""
    reward_mode: str = "info"
    """info: r_h reported with steps_back for relabeling; immediate: also added to the step reward"""
    video: str | None = None
    """write an overlay video (mp4) of the run here"""
    seed: int = 0
    """env reset seed (and PPO seed in train mode)"""
    out: str | None = None
    """report folder (latency.md/json/png, live_log.jsonl, config.json)"""

    def validate(self) -> None:
        if self.stt not in STT_ENGINES:
            raise ValueError(f"--stt: unknown engine {self.stt!r}; choose one of {', '.join(STT_ENGINES)}")
        if self.mode not in MODES:
            raise ValueError(f"--mode: unknown mode {self.mode!r}; choose one of {', '.join(MODES)}")
        if self.steps is not None and self.steps <= 0:
            raise ValueError(f"--steps must be > 0, got {self.steps}")
        if self.source in ("mic", "microphone") and self.steps is None and self.mode == "train":
            raise ValueError("--mode train with --source mic needs --steps (training has a fixed budget)")
        if self.reward_mode not in ("info", "immediate"):
            raise ValueError(f"--reward-mode must be info or immediate, got {self.reward_mode!r}")
        if self.stt_threads is None:
            self.stt_threads = 1 if self.mode == "train" else 2
        if self.stt_threads < 1:
            raise ValueError(f"--stt-threads must be >= 1, got {self.stt_threads}")
        EndpointerOptions(
            threshold=self.vad_threshold, min_silence_ms=self.min_silence_ms, max_utterance_s=self.max_utterance_s
        )  # validates


def make_transcriber(engine: str = "whisper-short", model: str | None = None, *, threads: int = 2):
    """The speech-to-text engine by name (all implement ``corpus.speech.stt.Transcriber``)."""
    if engine == "whisper-short":  # the shared command front end (same answers as nli transcribe)
        from corpus.speech.frontend import load_front_end

        return load_front_end(model, cpu_threads=threads)
    if engine == "vosk":
        from corpus.speech.vosk_stream import VoskStreamingTranscriber

        return VoskStreamingTranscriber(model)
    from corpus.speech.stt import load_transcriber

    return load_transcriber(engine, model, cpu_threads=threads)


def warm_up(transcriber, interpreter) -> None:
    """One call each, so the first real utterance does not pay for lazy initialisation."""
    rng = np.random.default_rng(0)
    transcriber.transcribe((rng.standard_normal(16000) * 0.01).astype(np.float32))
    interpreter.interpret("take a left")


def lane_keeping_policy(info: dict) -> np.ndarray:
    """A proportional lane keeper at cruise throttle: the 'agent' of ``--mode drive``."""
    steer = -(1.0 * info.get("lateral_m", 0.0) + 2.0 * info.get("heading_error_rad", 0.0))
    return np.array([np.clip(steer, -1.0, 1.0), 0.6, 0.0], dtype=np.float32)


@dataclass
class LiveResult:
    rows: list[dict]
    summary: dict[str, StageSummary]
    failures: list[str]
    steps: int
    steps_per_s: float
    duplicates: int
    listener_state: str
    stats: dict = field(default_factory=dict)
    paths: dict = field(default_factory=dict)


def run_live(
    cfg: LiveConfig,
    *,
    source: AudioSource | None = None,
    transcriber=None,
    interpreter=None,
    log_stream: TextIO | None | str = "stderr",
    on_frame: Callable | None = None,
) -> LiveResult:
    """Run one live session (see :class:`LiveConfig`); objects passed in replace the configured ones."""
    from rl_eval.envs import make_env

    t_setup = time.monotonic()
    if cfg.out:  # before the models load and the session runs: a foreign folder is refused, not found at the end
        check_output(cfg.out, "nli live")
    src = source or open_source(cfg.source, realtime=cfg.realtime, device=cfg.device)
    stt = transcriber or make_transcriber(cfg.stt, cfg.stt_model, threads=cfg.stt_threads)
    interp = interpreter or load_interpreter(cfg.model, profile="racetrack")  # the live envs are racetracks
    warm_up(stt, interp)
    render = cfg.video is not None or on_frame is not None
    base_env = make_env(cfg.env, render_mode="rgb_array" if render else None)
    queue = InstructionQueue()
    live_log = LiveLog(stream=log_stream)
    env = InstructionWrapper(base_env, queue, reward_mode=cfg.reward_mode, on_applied=live_log.applied, at_reset="keep")
    endpointer = StreamingEndpointer(
        EndpointerOptions(
            threshold=cfg.vad_threshold, min_silence_ms=cfg.min_silence_ms, max_utterance_s=cfg.max_utterance_s
        )
    )
    listener = LiveListener(
        src,
        stt,
        interp,
        queue,
        endpointer=endpointer,
        live_log=live_log,
        reconnect_s=2.0 if isinstance(src, MicrophoneSource) else None,
    )
    keys = None
    if cfg.keyboard:
        from nli_taxonomy import load_taxonomy

        keys = KeyboardShortcuts(load_taxonomy(), queue, live_log=live_log)
        live_log.note(keys.help())
    recorder = None
    if cfg.video:
        from rl_eval.live.overlay import OverlayVideo

        recorder = OverlayVideo(cfg.video, fps=env.fps, audio=getattr(src, "audio", None))
        live_log.on_not_applied = lambda row: recorder.caption(
            heard=row["text"], applied=f"none ({row['not_applied']})"
        )
    live_log.note(
        f"setup {time.monotonic() - t_setup:.1f} s; listening on {src.name} "
        f"(stt={stt.engine}, env={cfg.env}, mode={cfg.mode})"
    )
    pace = cfg.pace if cfg.pace is not None else (cfg.mode == "drive" and src.realtime)
    t0 = time.monotonic()
    live_log.t0 = t0
    listener.start()
    if keys:
        keys.start()
    if recorder:
        recorder.start(t0)
    steps = 0
    try:
        if cfg.mode == "train":
            steps = _train(env, cfg, listener, recorder, on_frame)
        else:
            steps = _drive(env, cfg, listener, recorder, on_frame, pace)
    except KeyboardInterrupt:
        live_log.note("interrupted")
        steps = env.total_steps
    finally:
        elapsed = time.monotonic() - t0
        listener.stop()
        if recorder:
            recorder.close()
        env.close()
    for item in queue.drain():  # classified but the run ended before a step took them
        row = instruction_row(item)
        row["not_applied"] = "run ended before the next step"
        live_log.rows.append(row)
    rows = sorted(live_log.rows, key=lambda r: r["stamps"].get("speech_end", 0.0))
    failures = list(listener.failures)
    if getattr(src, "overrun_events", 0) > 0:
        failures.append(f"audio overrun: {src.overrun_s:.2f} s of audio dropped in {src.overrun_events} event(s)")
    if env.duplicates:
        failures.append(f"{env.duplicates} duplicate deliveries refused")
    result = LiveResult(
        rows=rows,
        summary=summarize(r["stages_ms"] for r in rows if r.get("applied_step") is not None),
        failures=failures,
        steps=steps,
        steps_per_s=steps / max(elapsed, 1e-9),
        duplicates=env.duplicates,
        listener_state=listener.state,
        stats={
            **{k: v for k, v in asdict(listener.stats).items() if k != "failures"},
            "overridden_steps": env.overridden_steps,
            "elapsed_s": elapsed,
        },
    )
    if cfg.out:
        result.paths = write_outputs(cfg, result, stt_engine=stt.engine)
    return result


def _finished(listener: LiveListener, since: list[float], tail_s: float) -> bool:
    """The source has ended (a file played out) and ``tail_s`` has passed. A *failed* source does
    not end the run: the agent keeps driving/training, the failure is in the report."""
    if not listener.finished or listener.state != "ended":
        return False
    if not since:
        since.append(time.monotonic())
    return time.monotonic() - since[0] >= tail_s


def _drive(env: InstructionWrapper, cfg: LiveConfig, listener, recorder, on_frame, pace: bool) -> int:
    obs, info = env.reset(seed=cfg.seed)
    dt = 1.0 / env.fps
    t_next = time.monotonic()
    ended: list[float] = []
    episode = 0
    while cfg.steps is None or env.total_steps < cfg.steps:
        if cfg.steps is None and _finished(listener, ended, cfg.tail_s):
            break
        obs, reward, terminated, truncated, info = env.step(lane_keeping_policy(info))
        if recorder or on_frame:
            frame = env.render()
            if recorder:
                recorder.add(frame, env, info)
            if on_frame:
                on_frame(frame, env, info)
        if terminated or truncated:
            episode += 1
            obs, info = env.reset(seed=cfg.seed + episode)
        if pace:
            t_next += dt
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                t_next = time.monotonic()
    return env.total_steps


def _train(env: InstructionWrapper, cfg: LiveConfig, listener, recorder, on_frame) -> int:
    """Dyna-PPO+NLI (rl_eval.algos) trains on the wrapped env: voice overrides change the executed
    action (the PPO ratio change), voice rewards reach the reward model's relabeling with their
    measured steps_back (g = lat * fps)."""
    from rl_eval.algos.dyna_ppo import train_dyna_ppo

    if recorder or on_frame:
        _hook_frames(env, recorder, on_frame)
    try:
        train_dyna_ppo(
            env, train_config(cfg.steps or 10_000_000, cfg.seed), callback=_UntilTheSourceEnds(cfg, listener)
        )
    except _StopTraining:
        pass
    return env.total_steps


class _StopTraining(Exception):
    """Raised from the rollout hook when the audio file has played out (``--steps`` not given)."""


class _UntilTheSourceEnds(Callback):
    """Stops training before a rollout once the audio has played out (only when ``--steps`` is not given)."""

    def __init__(self, cfg: LiveConfig, listener) -> None:
        self.cfg, self.listener = cfg, listener
        self.ended: list[float] = []

    def on_rollout_start(self, epoch: int) -> None:
        if self.cfg.steps is None and _finished(self.listener, self.ended, self.cfg.tail_s):
            raise _StopTraining


def train_config(total_steps: int, seed: int):
    """The PPO settings ``nli live --mode train`` uses (512-step rollouts, one torch thread)."""
    from rl_eval.algos.ppo import PPOConfig

    num_steps = 512 if total_steps >= 512 else max(8, total_steps - total_steps % 8)
    return PPOConfig(
        total_timesteps=total_steps,
        num_steps=num_steps,
        num_minibatches=8 if num_steps >= 64 else 1,
        seed=seed,
        torch_threads=1,
    )


def _hook_frames(env: InstructionWrapper, recorder, on_frame) -> None:
    step = env.step

    def step_and_render(action):
        out = step(action)
        frame = env.render()
        if recorder:
            recorder.add(frame, env, out[4])
        if on_frame:
            on_frame(frame, env, out[4])
        return out

    env.step = step_and_render


def write_outputs(cfg: LiveConfig, result: LiveResult, *, stt_engine: str) -> dict[str, Path]:
    """Report (latency.md/json/png), the live log (live_log.jsonl) and config.json into ``cfg.out`` (a new, empty
    or nli-coach folder: :func:`~nli_taxonomy.outdir.claim_output`)."""
    out = claim_output(cfg.out, "nli live")
    meta = {
        "source": cfg.source,
        "stt": stt_engine,
        "env": cfg.env,
        "mode": cfg.mode,
        "env steps": result.steps,
        "env steps/s": round(result.steps_per_s, 1),
        "listener": result.listener_state,
        "min_silence_ms": cfg.min_silence_ms,
        **{k: v for k, v in result.stats.items()},
    }
    paths = write_report(out, result.rows, meta=meta, failures=result.failures)
    paths["log"] = out / "live_log.jsonl"
    atomic_write_jsonl(paths["log"], result.rows, default=str)
    paths["config"] = out / "config.json"
    atomic_write_json(paths["config"], cfg.to_dict())
    if cfg.video:
        paths["video"] = Path(cfg.video)
    return paths
