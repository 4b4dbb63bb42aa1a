"""`make demo` (``python -m nli_coach.demo``): the whole toolkit end to end on the embedded defaults,
leaving one readable report.

Each part contributes one step (a CLI command that writes its own REPORT.md and plots into a
sub-folder). Steps run in order; a failing step is reported and the others still run, and the
demo exits non-zero if any failed. Each command's output goes, line by line as it comes, both to the
step's ``demo.log`` and to the terminal (``[step] ...``), with a ``still running`` line whenever it
is silent for 10 s; at the end the demo prints how long each step took (also in the index). The index (``<out>/REPORT.md``) links every part's report and
shows its plots, with the wall time of each step.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Callable

import typer

from nli_taxonomy.outdir import claim_output

from nli_taxonomy.atomic import atomic_write_json, atomic_write_text
from nli_taxonomy.progress import HEARTBEAT_S, fmt_seconds


@dataclass(frozen=True)
class Step:
    name: str
    title: str
    commands: tuple[str, ...]  # shell words; {out} = this step's folder, {root} = the demo folder
    report: str = "report/REPORT.md"
    check: Callable[[Path], str] | None = None
    """after the commands: a finding about the step's folder, as Markdown, shown under its report"""


def same_as_shipped(out: Path) -> str:
    """Does the head trained here equal the shipped model's, tensor for tensor? (README's reproducibility claim)"""
    from safetensors.numpy import load_file

    from nli_taxonomy.model import HEAD_NAME, default_model_dir

    mine, shipped = load_file(str(out / "model" / HEAD_NAME)), load_file(str(default_model_dir() / HEAD_NAME))
    if sorted(mine) != sorted(shipped) or any(mine[k].shape != shipped[k].shape for k in mine):
        return "**Reproducibility:** the head trained here has other tensors than the shipped model's."
    diff = max(float(abs(mine[k].astype("float64") - shipped[k]).max()) for k in mine)
    verdict = "bit-identical to" if diff == 0 else f"differs from (largest tensor difference {diff:.3g})"
    return f"**Reproducibility:** the head trained here (seed 0, embedded defaults) is {verdict} the shipped model's."


NLI = f"{shlex.quote(sys.executable)} -m nli_coach"
BENCH = Path(__file__).resolve().parents[1] / "benchmarks"

STEPS: tuple[Step, ...] = (
    Step(
        "classifier",
        "1. Taxonomy classifier: train, evaluate (BERT + 3-layer MLP, baselines)",
        (
            f"{NLI} train --out {{out}}/model --seed 0",
            f"{NLI} evaluate --model {{out}}/model --split test --out {{out}}/report --seed 0",
            f"{NLI} predict --model {{out}}/model 'take left take left left'",
        ),
        check=same_as_shipped,
    ),
    Step(
        "corpus",
        "2. Corpus pipeline: synthetic coaching sessions -> VAD -> Whisper -> frame alignment",
        (f"{NLI} corpus demo --out {{out}}",),
        report="report/report.md",
    ),
    Step(
        "annotation",
        "3. Annotation: simulated annotators, agreement, adjudicated gold, export",
        (f"{NLI} annotate demo --out {{out}}/report --seed 0",),
        report="report/README.md",
    ),
    Step(
        "rl",
        "4. RL harness: Dyna-PPO vs Dyna-PPO+NLI (simulated coach through the real classifier) on highway-env",
        (f"{NLI} rl compare --config demo --out {{out}}/report",),
    ),
    Step(
        "live",
        "5. Live coaching: a WAV of coach speech -> endpointing -> short-window Whisper -> classifier -> agent",
        (f"{shlex.quote(sys.executable)} -m rl_eval.live.demo --out {{out}}/report",),
        report="report/demo.md",
    ),
    Step(
        "real_speech",
        "6. Real voices: real people (Speech Commands, CC BY 4.0; the check half of the speaker split), clean and "
        "in car noise at 10 dB SNR, and real-world text, next to synthetic voices",
        (
            f"{shlex.quote(sys.executable)} {shlex.quote(str(BENCH / 'bench_real_speech.py'))} --out {{out}}/report "
            "--half check --snr 10 --synthetic-voices espeak:en-us",
            f"{shlex.quote(sys.executable)} {shlex.quote(str(BENCH / 'bench_external_text.py'))} --out {{out}}/report",
            "cat {out}/report/real_speech.md {out}/report/external_text.md > {out}/report/REPORT.md",
        ),
    ),
)


def run_command(
    cmd: str, log: IO[str], name: str, *, echo: Callable[[str], None] = typer.echo, heartbeat_s: float = HEARTBEAT_S
) -> tuple[int, float]:
    """Run ``cmd`` (a shell line): its output (stdout and stderr, in order) goes line by line to ``log``
    and to the terminal as ``[name] line``, as it comes; while it prints nothing for ``heartbeat_s``
    seconds, a ``[name] still running`` line says for how long. Returns (exit status, seconds)."""
    t0 = time.monotonic()
    last = [t0]
    lock = threading.Lock()
    proc = subprocess.Popen(
        cmd, shell=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"}
    )  # a child's lines as it prints them

    def emit(line: bytes) -> None:
        text = line.decode("utf-8", "replace").rstrip()
        with lock:
            log.write(text + "\n")
            log.flush()
            echo(f"[{name}] {text}")
            last[0] = time.monotonic()

    def pump() -> None:
        assert proc.stdout is not None
        rest = b""
        while chunk := proc.stdout.read1(1 << 16):
            # a progress bar redraws its line with \r: each redraw is a line here
            *lines, rest = (rest + chunk).replace(b"\r\n", b"\n").replace(b"\r", b"\n").split(b"\n")
            for line in lines:
                if line.strip():
                    emit(line)
        if rest.strip():
            emit(rest)

    reader = threading.Thread(target=pump, name="nli-demo-tee", daemon=True)
    reader.start()
    try:
        while True:
            try:
                rc = proc.wait(timeout=min(1.0, heartbeat_s))
                break
            except subprocess.TimeoutExpired:
                with lock:
                    now = time.monotonic()
                    if now - last[0] >= heartbeat_s:
                        last[0] = now
                        echo(f"[{name}] still running ({fmt_seconds(now - t0)}): {_short(cmd)}")
    finally:
        if proc.poll() is None:  # interrupted: do not leave the command running
            proc.kill()
            proc.wait()
        reader.join(timeout=5)
    return rc, time.monotonic() - t0


def _short(cmd: str, width: int = 100) -> str:
    cmd = cmd.replace(shlex.quote(sys.executable), "python")
    return cmd if len(cmd) <= width else cmd[: width - 3] + "..."


def _run_step(step: Step, root: Path) -> dict:
    out = root / step.name
    # the step's folder is nli-coach's (marked before demo.log goes in), so a command writing into it with
    # --out {out} (nli corpus demo) does not refuse it as someone else's folder
    claim_output(out, "make demo")
    log_path = out / "demo.log"
    t0 = time.perf_counter()
    ok = True
    commands = []
    with open(log_path, "w") as log:
        for cmd in step.commands:
            cmd = cmd.format(out=shlex.quote(str(out)), root=shlex.quote(str(root)))
            log.write(f"$ {cmd}\n")
            log.flush()
            typer.echo(f"[{step.name}] $ {cmd}")
            rc, seconds = run_command(cmd, log, step.name)
            commands.append({"command": _short(cmd), "seconds": round(seconds, 1), "exit": rc})
            typer.echo(f"[{step.name}] exit {rc} after {fmt_seconds(seconds)}")
            if rc != 0:
                ok = False
                typer.echo(f"[{step.name}] FAILED (exit {rc}); see {log_path}", err=True)
                break
        finding = ""
        if ok and step.check is not None:
            try:
                finding = step.check(out)
            except (OSError, ValueError) as e:  # a missing or unreadable file: the step's output is incomplete
                ok, finding = False, f"**Check failed:** {e}"
            log.write(finding + "\n")
            typer.echo(f"[{step.name}] {finding}")
    return {
        "name": step.name,
        "title": step.title,
        "ok": ok,
        "seconds": round(time.perf_counter() - t0, 1),
        "report": str(Path(step.name) / step.report),
        "log": str(Path(step.name) / "demo.log"),
        "finding": finding,
        "commands": commands,
    }


def step_times(results: list[dict]) -> list[str]:
    """How long each step (and each of its commands) took, as Markdown lines, the total last."""
    lines = ["| step | command | wall time |", "|---|---|---|"]
    for r in results:
        lines.append(f"| {r['name']} | | {fmt_seconds(r['seconds'])} |")
        for c in r.get("commands", []):
            lines.append(f"| | `{c['command']}` | {fmt_seconds(c['seconds'])} |")
    lines.append(f"| **total** | | **{fmt_seconds(sum(r['seconds'] for r in results))}** |")
    return lines


def _write_index(root: Path, results: list[dict]) -> Path:
    lines = [
        "# nli-coach demo report",
        "",
        "Every part of the toolkit run end to end on the embedded defaults (`make demo`).",
        "",
        "| step | status | wall time | report |",
        "|---|---|---|---|",
    ]
    for r in results:
        status = "ok" if r["ok"] else f"FAILED (see `{r['log']}`)"
        lines.append(f"| {r['title']} | {status} | {r['seconds']:.0f} s | [{r['report']}]({r['report']}) |")
    lines += [
        "",
        f"Total wall time {fmt_seconds(sum(r['seconds'] for r in results))}; per command:",
        "",
        *step_times(results),
        "",
    ]
    for r in results:
        lines += [f"## {r['title']}", ""]
        if r.get("finding"):
            lines += [r["finding"], ""]
        rep = root / r["report"]
        if rep.is_file():
            body = rep.read_text()
            base = Path(r["report"]).parent
            # re-anchor relative image links so they resolve from the index
            body = re.sub(
                r"\]\((?!https?:|/)([^)]+\.(?:png|jpg|svg|gif|mp4))\)",
                lambda m: f"]({base / m.group(1)})",  # noqa: B023  used at once
                body,
            )
            body = re.sub(r"^(#+) ", lambda m: "##" + m.group(1) + " ", body, flags=re.M)
            lines += [body, ""]
        else:
            lines += [f"(no report: {r['report']} was not written)", ""]
    path = atomic_write_text(root / "REPORT.md", "\n".join(lines))
    atomic_write_json(root / "demo_summary.json", results)
    return path


def main(
    out: Path = typer.Option(Path("reports/demo"), help="Folder for the demo report."),
    only: list[str] = typer.Option([], help="Run only these steps (by name)."),
) -> None:
    """Run every part's demo step and write <out>/REPORT.md."""
    out.mkdir(parents=True, exist_ok=True)
    steps = [s for s in STEPS if not only or s.name in only]
    results = [_run_step(s, out.resolve()) for s in steps]
    index = _write_index(out, results)
    typer.echo("\nhow long each step took:")
    for r in results:
        typer.echo(f"  {r['name']:<12} {fmt_seconds(r['seconds']):>7}  {'ok' if r['ok'] else 'FAILED'}")
    typer.echo(f"  {'total':<12} {fmt_seconds(sum(r['seconds'] for r in results)):>7}")
    typer.echo(f"report: {index}")
    if not all(r["ok"] for r in results):
        raise typer.Exit(1)


if __name__ == "__main__":
    typer.run(main)
