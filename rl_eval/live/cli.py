"""``nli live``: coach a driving/training agent by voice (or keyboard), with per-stage latency.

Every option is a :class:`~rl_eval.live.session.LiveConfig` field: its default and help text are the
field's (read from session.py's source by :mod:`nli_taxonomy.cli_options`, without importing it). The one
deliberate difference is listed in :data:`CLI_DEFAULTS`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from nli_taxonomy.cli_options import field_option, module_constant, str_enum

LIVE = "rl_eval.live.session:LiveConfig"

SttEngine = str_enum("SttEngine", module_constant("rl_eval.live.session", "STT_ENGINES"))
Mode = str_enum("Mode", module_constant("rl_eval.live.session", "MODES"))
RewardMode = str_enum("RewardMode", ("info", "immediate"))

CLI_DEFAULTS = {"out": Path("runs/live")}
"""where ``nli live`` deliberately differs from LiveConfig: the command always writes its report
(LiveConfig.out = None, for library callers, writes none)"""


def live(
    source: str = field_option(LIVE, "source", "--source"),
    realtime: bool = field_option(LIVE, "realtime", "--realtime/--no-realtime"),
    device: Optional[str] = field_option(LIVE, "device", "--device"),
    env: str = field_option(LIVE, "env", "--env"),
    mode: Mode = field_option(LIVE, "mode", "--mode", enum=Mode),
    model: Optional[Path] = field_option(LIVE, "model", "--model"),
    stt: SttEngine = field_option(LIVE, "stt", "--stt", enum=SttEngine),
    stt_model: Optional[Path] = field_option(LIVE, "stt_model", "--stt-model"),
    stt_threads: Optional[int] = field_option(LIVE, "stt_threads", "--stt-threads", min=1),
    min_silence_ms: int = field_option(LIVE, "min_silence_ms", "--min-silence-ms"),
    vad_threshold: float = field_option(LIVE, "vad_threshold", "--vad-threshold"),
    steps: Optional[int] = field_option(LIVE, "steps", "--steps"),
    keyboard: bool = field_option(LIVE, "keyboard", "--keys/--no-keys"),
    reward_mode: RewardMode = field_option(LIVE, "reward_mode", "--reward-mode", enum=RewardMode),
    video: Optional[Path] = field_option(LIVE, "video", "--video"),
    seed: int = field_option(LIVE, "seed", "--seed"),
    out: Optional[Path] = field_option(LIVE, "out", "--out", default=CLI_DEFAULTS["out"]),
) -> None:
    """Listen (microphone or a WAV in real time) and coach the agent: each instruction is logged with
    its stage timings; the report gives p50/p95 from end of speech to command applied."""
    from rl_eval.live.session import LiveConfig, run_live
    from corpus.speech.sources import SourceError

    try:
        cfg = LiveConfig(
            source=source,
            realtime=realtime,
            device=device,
            env=env,
            mode=mode.value,
            model=str(model) if model else None,
            stt=stt.value,
            stt_model=str(stt_model) if stt_model else None,
            stt_threads=stt_threads,
            min_silence_ms=min_silence_ms,
            vad_threshold=vad_threshold,
            steps=steps,
            keyboard=keyboard,
            reward_mode=reward_mode.value,
            video=str(video) if video else None,
            seed=seed,
            out=str(out) if out else None,
        )
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    if cfg.out:
        from nli_taxonomy.outdir import ForeignOutputError, check_output

        try:  # before the microphone and the models: the cheapest mistake to report
            check_output(cfg.out, "nli live")
        except ForeignOutputError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
    if cfg.source in ("mic", "microphone"):
        from corpus.speech.sources import MicrophoneSource

        try:  # fail before loading models when there is no microphone at all
            probe = MicrophoneSource(cfg.device)
            probe.open()
            probe.close()
        except SourceError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(1) from None
    try:
        result = run_live(cfg)
    except SourceError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None
    except Exception as e:  # model folders etc.: the engines' own messages name the file
        from corpus.speech.stt import SttError

        if isinstance(e, (SttError, RuntimeError, OSError, ValueError)):
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(1) from None
        raise
    tot = result.summary.get("total")
    applied = sum(1 for r in result.rows if r.get("applied_step") is not None)
    typer.echo(
        f"{applied} instruction(s) applied of {len(result.rows)} heard; {result.steps} env steps "
        f"({result.steps_per_s:.0f}/s); listener {result.listener_state}"
    )
    if tot:
        typer.echo(f"end of speech -> applied: p50 {tot.p50_ms:.0f} ms, p95 {tot.p95_ms:.0f} ms")
    for f in result.failures:
        typer.echo(f"reported: {f}", err=True)
    if result.paths:
        typer.echo(f"report: {result.paths.get('md')}")


def register(app: typer.Typer) -> None:
    app.command("live")(live)
