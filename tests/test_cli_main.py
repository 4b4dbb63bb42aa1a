"""The `nli` entry point: every part mounts its commands, and `make demo`'s orchestrator reports failures."""

import json
import re
import subprocess
import sys

from typer.testing import CliRunner

from nli_coach import demo
from nli_coach.cli import app


def test_every_part_is_mounted():
    out = CliRunner().invoke(app, ["--help"]).output
    for command in ("train", "evaluate", "predict", "transcribe", "record", "live", "corpus", "annotate", "rl"):
        assert f" {command} " in out, f"`nli {command}` missing from `nli --help`"


def test_cli_help_is_light():
    code = "import sys; from nli_coach.cli import app; print(sorted(m for m in ('torch','transformers','faster_whisper','highway_env','datasets') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def test_demo_keeps_going_past_a_failed_step_and_exits_nonzero(tmp_path, monkeypatch):
    steps = (
        demo.Step("bad", "Broken step", ("exit 3",)),
        demo.Step(
            "good",
            "Working step",
            ("mkdir -p {out}/report && printf '# ok\\n![p](p.png)\\n' > {out}/report/REPORT.md",),
        ),
    )
    monkeypatch.setattr(demo, "STEPS", steps)
    result = CliRunner().invoke(demo_app(), ["--out", str(tmp_path)])
    assert result.exit_code == 1
    index = (tmp_path / "REPORT.md").read_text()
    assert "FAILED" in index and "| Working step | ok |" in index
    assert "](good/report/p.png)" in index  # image links re-anchored to the index folder


def test_demo_step_runner_tees_output_and_says_it_is_still_running(tmp_path):
    """make demo's step output reaches the terminal as it comes (not only the step's log), with a
    'still running' line while a step is silent, and each command's seconds recorded."""
    import io

    shown: list[str] = []
    log = io.StringIO()
    code = "import sys, time; print('x'); print('to stderr', file=sys.stderr); time.sleep(0.5); print('y')"
    rc, seconds = demo.run_command(f'{sys.executable} -c "{code}"', log, "fake", echo=shown.append, heartbeat_s=0.2)
    assert rc == 0 and 0.5 <= seconds < 10
    assert log.getvalue() == "x\nto stderr\ny\n"
    assert shown[:2] == ["[fake] x", "[fake] to stderr"] and shown[-1] == "[fake] y"
    assert any(line.startswith("[fake] still running (") for line in shown[2:-1]), shown
    rc, _ = demo.run_command("printf 'half\\rdone\\n'; exit 4", log, "fake", echo=shown.append)
    assert rc == 4 and shown[-2:] == ["[fake] half", "[fake] done"]  # a bar's \r redraws are lines too


def test_demo_prints_and_reports_how_long_each_step_took(tmp_path, monkeypatch):
    steps = (
        demo.Step(
            "fake",
            "Fake step",
            (
                f"{sys.executable} -c \"import time; print('x'); time.sleep(0.1)\"",
                "mkdir -p {out}/report && echo '# ok' > {out}/report/REPORT.md",
            ),
        ),
    )
    monkeypatch.setattr(demo, "STEPS", steps)
    result = CliRunner().invoke(demo_app(), ["--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert "[fake] x" in result.output  # the step's own output, on the terminal
    assert "how long each step took:" in result.output and re.search(r"^  fake +\d+s  ok$", result.output, re.M)
    (r,) = json.loads((tmp_path / "demo_summary.json").read_text())
    assert [c["exit"] for c in r["commands"]] == [0, 0] and r["commands"][0]["seconds"] >= 0.1
    assert r["seconds"] >= sum(c["seconds"] for c in r["commands"]) - 0.1
    index = (tmp_path / "REPORT.md").read_text()
    assert "Total wall time" in index and "| **total** |" in index and "`python -c" in index
    assert (tmp_path / "fake" / "demo.log").read_text().startswith("$ ")


def demo_app():
    import typer

    a = typer.Typer()
    a.command()(demo.main)
    return a


def test_demo_reports_whether_its_retrained_head_is_the_shipped_one(tmp_path):
    """The README claims a fresh clone retrains the shipped head bit for bit; the demo checks it every run."""
    import shutil

    import numpy as np
    from safetensors.numpy import load_file, save_file

    from nli_taxonomy.model import HEAD_NAME, default_model_dir

    shutil.copytree(default_model_dir(), tmp_path / "model")
    assert "is bit-identical to the shipped model's" in demo.same_as_shipped(tmp_path)
    w = load_file(str(tmp_path / "model" / HEAD_NAME))
    k = sorted(w)[0]
    w[k] = w[k] + np.float32(0.25)
    save_file(w, str(tmp_path / "model" / HEAD_NAME))
    assert "differs from (largest tensor difference 0.25)" in demo.same_as_shipped(tmp_path)


def test_a_demo_step_may_write_into_its_own_folder(tmp_path, monkeypatch):
    """`nli corpus demo --out {out}` runs in the step's folder, which already holds demo.log: the folder must be
    nli-coach's, not refused as someone else's (a fresh-clone make demo failed its corpus step on this)."""
    claim = f"{sys.executable} -c \"from nli_taxonomy.outdir import claim_output; claim_output('{{out}}', 'nli corpus demo')\""
    steps = (demo.Step("fake", "Fake step", (claim, "mkdir -p {out}/report && echo '# ok' > {out}/report/REPORT.md")),)
    monkeypatch.setattr(demo, "STEPS", steps)
    result = CliRunner().invoke(demo_app(), ["--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    (r,) = json.loads((tmp_path / "demo_summary.json").read_text())
    assert [c["exit"] for c in r["commands"]] == [0, 0]
