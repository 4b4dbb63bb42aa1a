"""``nli transcribe``, ``nli record`` and the ``nli corpus`` sub-app (``synth``, ``report``, ``demo``; the
annotation part adds ``stats``, which reads its gold labels). Heavy modules are imported inside the
commands so that ``nli --help`` stays instant."""

from __future__ import annotations

import json
import math
from contextlib import contextmanager
from enum import Enum
from pathlib import Path
from typing import Iterator, Optional

import typer

from nli_taxonomy.cli_options import fail, field_option


@contextmanager
def _exit_on(code: int, *errors: type[Exception]) -> Iterator[None]:
    """A part's own errors (bad input, missing files) end the command with one line and ``code``, not a traceback."""
    try:
        yield
    except errors as e:
        raise fail(str(e), code) from None


def _finite(value: Optional[float]) -> Optional[float]:
    """Option callback: a float option takes finite numbers only (``inf``/``nan`` parse, but mean nothing here
    and cannot be written as JSON); click names the option in the error and exits 2."""
    if value is not None and not math.isfinite(value):
        raise typer.BadParameter(f"must be a finite number, got {value}")
    return value


def _finite_non_negative(value: float) -> float:
    if not math.isfinite(value) or value < 0:
        raise typer.BadParameter(f"must be a finite number >= 0, got {value}")
    return value


_VAD = "corpus.speech.vad:VadOptions"
_CFG = "corpus.pipeline:TranscribeConfig"
"""``nli transcribe``'s options are these dataclasses' fields: :func:`nli_taxonomy.cli_options.field_option` takes
each default and help text from the field (read from the source: ``nli --help`` imports neither module)"""

app = typer.Typer(
    name="corpus",
    help="Corpus pipeline: synthetic sessions, quality report, statistics.",
    no_args_is_help=True,
    add_completion=False,
)


class SttEngine(str, Enum):
    faster_whisper = "faster-whisper"
    vosk = "vosk"


def transcribe(
    source: Path = typer.Argument(..., help="A manifest .json, a single-session .json, or an audio/video file."),
    out: Path = typer.Option(..., "--out", "-o", help="Output dataset folder (created; resumable)."),
    stt: SttEngine = field_option(_CFG, "stt_engine", "--stt", enum=SttEngine),
    stt_model: Optional[str] = field_option(_CFG, "stt_model", "--stt-model"),
    bias: bool = field_option(_CFG, "bias", "--bias/--no-bias"),
    vosk_grammar: bool = field_option(_CFG, "vosk_grammar", "--vosk-grammar"),
    beam_size: int = field_option(_CFG, "beam_size", min=1),
    workers: int = field_option(
        _CFG,
        "workers",
        "--workers",
        "-j",
        min=1,
        help="Parallel worker processes, one session each (ignored with --ray).",
    ),
    cpu_threads: int = field_option(_CFG, "cpu_threads", min=0),
    offset: Optional[float] = field_option(_CFG, "offset_s", "--offset", callback=_finite),
    reaction_lag: float = field_option(_CFG, "reaction_lag_s", "--reaction-lag", callback=_finite_non_negative),
    vad_threshold: float = field_option(_VAD, "threshold", "--vad-threshold", callback=_finite),
    min_silence_ms: int = field_option(_VAD, "min_silence_ms", min=0),
    min_speech_ms: int = field_option(_VAD, "min_speech_ms", min=0),
    speech_pad_ms: int = field_option(_VAD, "speech_pad_ms", min=0),
    max_utterance_s: float = field_option(_VAD, "max_utterance_s", callback=_finite),
    thumbnails: bool = field_option(_CFG, "thumbnails", "--thumbnails/--no-thumbnails"),
    command_front_end: bool = field_option(
        _CFG,
        "command_front_end",
        "--command-front-end/--no-command-front-end",
        help="Re-hear utterances up to 4 s with the command front end that "
        "nli live uses (n-best readings in the 'hypotheses' column).",
    ),
    overwrite: bool = typer.Option(
        False,
        "--overwrite",
        help="Redo this run's sessions already finished in OUT (needed after changing a setting or a recording).",
    ),
    ray: Optional[str] = typer.Option(
        None,
        "--ray",
        metavar="ADDRESS",
        help="Run the sessions as tasks on a Ray cluster (HOST:6379, auto), or "
        "'local' for a private instance on this machine.",
    ),
) -> None:
    """Turn coaching sessions into an aligned, transcribed utterance dataset (HF dataset + Parquet + SRT/VTT).

    Resumable: re-running the same command skips the sessions already finished from the same recordings
    with the same settings; other settings or recordings are refused (--overwrite redoes them). Ctrl-C
    keeps what is finished (exit 130); run the same command again to go on."""
    from corpus.pipeline import TranscribeConfig
    from corpus.speech.vad import VadOptions

    with _exit_on(2, ValueError):
        config = TranscribeConfig(
            stt_engine=stt.value,
            stt_model=stt_model,
            bias=bias,
            vosk_grammar=vosk_grammar,
            beam_size=beam_size,
            cpu_threads=cpu_threads,
            workers=workers,
            reaction_lag_s=reaction_lag,
            offset_s=offset,
            thumbnails=thumbnails,
            command_front_end=command_front_end,
            vad=VadOptions(
                threshold=vad_threshold,
                min_silence_ms=min_silence_ms,
                min_speech_ms=min_speech_ms,
                speech_pad_ms=speech_pad_ms,
                max_utterance_s=max_utterance_s,
            ),
        )
    run_transcribe(source, out, config, overwrite=overwrite, ray_address=ray)


def run_transcribe(source: Path, out: Path, config, overwrite: bool = False, ray_address: Optional[str] = None) -> None:
    """The body of ``nli transcribe`` for a built :class:`~corpus.pipeline.TranscribeConfig` (exits like it:
    0 all done, 1 some session failed, 2 a usage error (nothing written), 130 interrupted)."""
    try:
        _transcribe(source, out, config, overwrite, ray_address)
    except KeyboardInterrupt as e:
        from corpus.pipeline import PipelineInterrupted

        if not isinstance(e, PipelineInterrupted):  # before the batch started, or while its results were written
            typer.secho(
                f"interrupted; {out} holds the sessions finished so far: run the same command again to resume",
                err=True,
                fg=typer.colors.YELLOW,
            )
            raise typer.Exit(130) from None
        s = json.loads((out / "summary.json").read_text())
        typer.secho(
            f"interrupted: {s['done']} done, {s['skipped']} skipped, {s['failed']} failed, {s['not_run']} not "
            f"run; {s['n_utterances_in_dataset']} utterances in {out} (partial). To resume, run the same command "
            "again: finished sessions are kept and skipped.",
            err=True,
            fg=typer.colors.YELLOW,
        )
        raise typer.Exit(128 + e.signum) from None


def _transcribe(source: Path, out: Path, config, overwrite: bool, ray_address: Optional[str]) -> None:
    from rich.console import Console

    from corpus.pipeline import OutputFolderError, PipelineError, preflight, run_pipeline
    from corpus.session import Manifest, SessionError
    from nli_taxonomy.outdir import ForeignOutputError, check_output, claim_output
    from nli_taxonomy.progress import Progress

    console = Console(stderr=True, soft_wrap=True)
    with _exit_on(2, ForeignOutputError):  # before the manifest: the cheapest mistake to report
        check_output(out, "nli transcribe")
    with _exit_on(2, SessionError):
        manifest, invalid = Manifest.load_lenient(source)
    stt_model = config.stt_model
    if config.stt_engine == "vosk":  # fail fast, before any worker starts, when the model folder is missing
        from corpus.speech.stt import SttError, resolve_vosk_model

        with _exit_on(2, SttError):
            resolve_vosk_model(stt_model)
    elif stt_model and ("/" in stt_model or stt_model.startswith(".")) and not Path(stt_model).expanduser().is_dir():
        raise fail(f"--stt-model {stt_model}: folder not found")
    n = len(manifest.sessions) + len(invalid)
    with _exit_on(2, ForeignOutputError):
        claim_output(out, "nli transcribe")
    try:
        preflight(manifest, out, config, overwrite=overwrite)  # run_pipeline checks again, under its lock
    except OutputFolderError as e:
        raise fail(f"--out {e}") from None
    except PipelineError as e:
        raise fail(str(e)) from None
    # a bar on a terminal; piped (make demo, a log), a line at least every 10 s: sessions done, eta
    with Progress("transcribe", total=n, unit="session") as prog:

        def on_result(r) -> None:
            if r.status == "failed":
                prog.write(f"FAILED {r.session_id}: {r.error}")
                prog.advance()
            else:
                prog.advance(note=f"{r.session_id}: {r.status} ({r.n_utterances} utt)")

        try:
            runner = None
            if ray_address:
                from corpus.cluster import RaySessions

                runner = RaySessions(ray_address)
            results = run_pipeline(
                manifest, out, config, overwrite=overwrite, invalid=invalid, on_result=on_result, runner=runner
            )
        except OutputFolderError as e:
            raise fail(f"--out {e}") from None
        except PipelineError as e:
            raise fail(str(e)) from None
    failed = [r for r in results if r.status == "failed"]
    done = [r for r in results if r.status == "done"]
    summary = json.loads((out / "summary.json").read_text())
    rtf = sum(r.seconds for r in done) / max(sum(r.audio_s for r in done), 1e-9) if done else 0.0
    console.print(
        f"{len(done)} done, {summary['skipped']} skipped, {len(failed)} failed; "
        f"{summary['n_utterances_in_dataset']} utterances in {out} " + (f"(worker RTF {rtf:.3f})" if done else "")
    )
    if failed:
        console.print(f"[red]{len(failed)} session(s) failed[/red]; see {out / 'failures.json'}")
        raise typer.Exit(1)


def record(
    video: Path = typer.Argument(..., help="The driving video to play to the coach."),
    out: Path = typer.Option(Path("recordings"), "--out", "-o", help="Folder for the session (audio, manifest)."),
    session_id: Optional[str] = typer.Option(None, help="Session id (default: video name + time)."),
    participant: str = typer.Option("", help="Anonymous participant id."),
    level: str = typer.Option("", help="Training level shown: non_trained | mid_trained | trained | autopilot."),
    device: Optional[str] = typer.Option(None, help="Input device name or index (default: the system's)."),
    no_window: bool = typer.Option(False, "--no-window", help="Do not show the video (record only)."),
) -> None:
    """Play VIDEO and record the coach's voice at the same time: a session with an exactly known offset."""
    from corpus.record import RecordError, record_session
    from nli_taxonomy.outdir import ForeignOutputError, check_output

    with _exit_on(2, ForeignOutputError):  # before the device and the video: the cheapest mistake to report
        check_output(out, "nli record")
    with _exit_on(1, RecordError):
        path = record_session(
            video,
            out,
            session_id=session_id,
            participant_id=participant,
            training_level=level,
            device=device,
            show=not no_window,
        )
    typer.echo(f"recorded session -> {path}")


@app.command("synth")
def synth(
    out: Path = typer.Option(..., "--out", "-o", help="Output folder (sessions + manifest.json)."),
    sessions: int = typer.Option(4, help="Number of sessions (training levels cycle)."),
    duration: float = typer.Option(40.0, help="Video length per session, seconds."),
    seed: int = typer.Option(0, help="Random seed."),
    snr_db: float = typer.Option(20.0, help="Speech-to-noise ratio (dB)."),
    offset: Optional[float] = typer.Option(None, help="Lead-in before the video (sync tone), s; default random."),
    voice: Optional[list[str]] = typer.Option(
        None, "--voice", help="TTS voice(s) engine:voice (default: all offline)."
    ),
    levels: Optional[list[str]] = typer.Option(None, "--level", help="Training level(s) to use."),
) -> None:
    """Render synthetic coaching sessions: highway-env video + TTS coach + noise + sync tone + gold."""
    from corpus.synth import SynthConfig, synth_sessions
    from corpus.tts import TtsError
    from nli_taxonomy.outdir import claim_output

    with _exit_on(2, ValueError, TtsError):
        cfg = SynthConfig(
            sessions=sessions,
            duration_s=duration,
            seed=seed,
            snr_db=snr_db,
            offset_s=offset,
            voices=tuple(voice or ()),
            **({"levels": tuple(levels)} if levels else {}),
        )
        claim_output(out, "nli corpus synth")  # its ForeignOutputError is a ValueError
        from nli_taxonomy.progress import Progress

        # a bar on a terminal, else a line per session and at least every 10 s while one renders
        with Progress("synth", total=sessions, unit="session", every_s=10) as bar:

            def rendered(sid: str) -> None:
                bar.write(f"  rendered {sid}")
                bar.advance(note=f"last: {sid}")

            path = synth_sessions(cfg, out, progress=rendered)
    typer.echo(f"{sessions} session(s) -> {path}")


@app.command("report")
def report(
    dataset: Path = typer.Argument(..., help="A dataset folder written by `nli transcribe`."),
    gold: Path = typer.Option(..., "--gold", help="Folder (or manifest.json) of sessions with gold.json."),
    out: Path = typer.Option(..., "--out", "-o", help="Report folder (report.md, metrics.json, plots)."),
    classify: bool = typer.Option(True, "--classify/--no-classify", help="Classifier accuracy ASR vs gold text."),
) -> None:
    """Pipeline quality vs gold: WER, boundary error, segmentation P/R, frame and sync error, accuracy."""
    from corpus.quality import QualityError, write_report
    from nli_taxonomy.outdir import ForeignOutputError, claim_output

    with _exit_on(2, ForeignOutputError):
        claim_output(out, "nli corpus report")
    with _exit_on(2, QualityError):
        path = write_report(dataset, gold, out, classify=classify)
    typer.echo(f"report -> {path}")


@app.command("predict")
def predict(
    dataset: Path = typer.Argument(..., help="A dataset folder written by `nli transcribe`."),
    out: Optional[Path] = typer.Option(
        None, "--out", "-o", help="Where predictions.jsonl / .parquet go (default: DATASET/predictions)."
    ),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Classifier folder (default: the shipped model)."),
) -> None:
    """Each utterance's instruction, from its n-best readings: the same decision as `nli live` makes."""
    from corpus.predict import PredictError, predict_dataset
    from nli_taxonomy.interpreter import Interpreter
    from nli_taxonomy.model import ModelLoadError
    from nli_taxonomy.outdir import ForeignOutputError, claim_output

    target = out or dataset / "predictions"
    with _exit_on(2, ForeignOutputError):
        claim_output(target, "nli corpus predict")
    with _exit_on(2, PredictError, ModelLoadError):
        preds = predict_dataset(dataset, target, Interpreter.from_pretrained(model))
    acted = sum(not ins.is_noop for ins in preds)
    typer.echo(
        f"{len(preds)} utterances, {acted} with a command -> {target / 'predictions.jsonl'}, "
        f"{target / 'predictions.parquet'}"
    )


@app.command("demo")
def demo(
    out: Path = typer.Option(..., "--out", "-o", help="Folder for sessions/, dataset/ and report/."),
    sessions: int = typer.Option(2, help="Synthetic sessions."),
    duration: float = typer.Option(40.0, help="Seconds per session."),
    seed: int = typer.Option(0, help="Random seed."),
    workers: int = typer.Option(2, "--workers", "-j", help="Transcription worker processes."),
) -> None:
    """The corpus part end to end: synth -> transcribe -> report (report in OUT/report/report.md)."""
    from nli_taxonomy.outdir import ForeignOutputError, claim_output

    with _exit_on(2, ForeignOutputError):
        claim_output(out, "nli corpus demo")
    synth(
        out=out / "sessions",
        sessions=sessions,
        duration=duration,
        seed=seed,
        snr_db=20.0,
        offset=None,
        voice=None,
        levels=None,
    )
    from corpus.pipeline import TranscribeConfig

    try:
        run_transcribe(
            out / "sessions" / "manifest.json", out / "dataset", TranscribeConfig(workers=workers), overwrite=True
        )
    finally:
        if (out / "dataset" / "summary.json").exists():
            report(dataset=out / "dataset", gold=out / "sessions", out=out / "report", classify=True)


def register(parent: typer.Typer) -> None:
    """Add ``transcribe`` and ``record`` at the top level and the ``corpus`` sub-app."""
    parent.command("transcribe")(transcribe)
    parent.command("record")(record)
    parent.add_typer(app, name="corpus")
