"""``nli live``: coach a driving/training agent by voice (or keyboard), with per-stage latency."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer


class SttEngine(str, Enum):
    whisper_short = "whisper-short"
    faster_whisper = "faster-whisper"
    vosk = "vosk"


class Mode(str, Enum):
    drive = "drive"
    train = "train"


class RewardMode(str, Enum):
    info = "info"
    immediate = "immediate"


def live(
    source: str = typer.Option("mic", "--source", help="'mic' or an audio file (WAV, ...) played as a live stream."),
    realtime: bool = typer.Option(True, "--realtime/--no-realtime", help="Play a file at speaking speed, or as fast as possible."),
    device: Optional[str] = typer.Option(None, "--device", help="Microphone: PortAudio device index or name."),
    env: str = typer.Option("full_lap", "--env", help="Task: lane_following | full_lap | avoidance."),
    mode: Mode = typer.Option(Mode.drive, "--mode", help="drive: a lane keeper drives; train: PPO trains while you speak."),
    model: Optional[Path] = typer.Option(None, "--model", help="Interpreter model folder (default: the shipped one)."),
    stt: SttEngine = typer.Option(SttEngine.whisper_short, "--stt", help="Speech-to-text engine."),
    stt_model: Optional[Path] = typer.Option(None, "--stt-model", help="STT model folder (required for vosk)."),
    stt_threads: Optional[int] = typer.Option(None, "--stt-threads", min=1, help="Speech-to-text CPU threads (default: 2 driving, 1 training)."),
    min_silence_ms: int = typer.Option(250, "--min-silence-ms", help="Trailing silence that ends an utterance."),
    vad_threshold: float = typer.Option(0.5, "--vad-threshold", help="Silero probability that opens speech."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Env steps to run (default: until the file ends; mic: Ctrl-C)."),
    keyboard: bool = typer.Option(False, "--keys/--no-keys", help="Also take keyboard shortcuts (type a key + Enter; '?' lists them)."),
    reward_mode: RewardMode = typer.Option(RewardMode.info, "--reward-mode", help="info: r_h with steps_back for relabeling; immediate: also added to the step reward."),
    video: Optional[Path] = typer.Option(None, "--video", help="Write an overlay video (mp4) of the run."),
    seed: int = typer.Option(0, "--seed", help="Env (and PPO) seed."),
    out: Optional[Path] = typer.Option(Path("runs/live"), "--out", help="Report folder (latency.md/json/png, live_log.jsonl, config.json)."),
) -> None:
    """Listen (microphone or a WAV in real time) and coach the agent: each instruction is logged with
    its stage timings; the report gives p50/p95 from end of speech to command applied."""
    from rl_eval.live.session import LiveConfig, run_live
    from rl_eval.live.sources import SourceError

    try:
        cfg = LiveConfig(source=source, realtime=realtime, device=device, env=env, mode=mode.value,
                         model=str(model) if model else None, stt=stt.value,
                         stt_model=str(stt_model) if stt_model else None, stt_threads=stt_threads,
                         min_silence_ms=min_silence_ms, vad_threshold=vad_threshold, steps=steps,
                         keyboard=keyboard, reward_mode=reward_mode.value, video=str(video) if video else None,
                         seed=seed, out=str(out) if out else None)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2)
    if cfg.source in ("mic", "microphone"):
        from rl_eval.live.sources import MicrophoneSource

        try:  # fail before loading models when there is no microphone at all
            probe = MicrophoneSource(cfg.device)
            probe.open()
            probe.close()
        except SourceError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(1)
    try:
        result = run_live(cfg)
    except SourceError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1)
    except Exception as e:  # model folders etc.: the engines' own messages name the file
        from corpus.stt import SttError

        if isinstance(e, (SttError, RuntimeError, OSError, ValueError)):
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(1)
        raise
    tot = result.summary.get("total")
    applied = sum(1 for r in result.rows if r.get("applied_step") is not None)
    typer.echo(f"{applied} instruction(s) applied of {len(result.rows)} heard; {result.steps} env steps "
               f"({result.steps_per_s:.0f}/s); listener {result.listener_state}")
    if tot:
        typer.echo(f"end of speech -> applied: p50 {tot.p50_ms:.0f} ms, p95 {tot.p95_ms:.0f} ms")
    for f in result.failures:
        typer.echo(f"reported: {f}", err=True)
    if result.paths:
        typer.echo(f"report: {result.paths.get('md')}")


def register(app: typer.Typer) -> None:
    app.command("live")(live)
