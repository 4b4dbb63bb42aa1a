"""The `nli` entry point: every part mounts its commands, and `make demo`'s orchestrator reports failures."""

import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from nli_taxonomy import demo
from nli_taxonomy.cli import app


def test_every_part_is_mounted():
    out = CliRunner().invoke(app, ["--help"]).output
    for command in ("train", "evaluate", "predict", "transcribe", "record", "live", "corpus", "annotate", "rl"):
        assert f" {command} " in out, f"`nli {command}` missing from `nli --help`"


def test_cli_help_is_light():
    code = "import sys; from nli_taxonomy.cli import app; print(sorted(m for m in ('torch','transformers','faster_whisper','highway_env','datasets') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def test_demo_keeps_going_past_a_failed_step_and_exits_nonzero(tmp_path, monkeypatch):
    steps = (
        demo.Step("bad", "Broken step", ("exit 3",)),
        demo.Step("good", "Working step", ("mkdir -p {out}/report && printf '# ok\\n![p](p.png)\\n' > {out}/report/REPORT.md",)),
    )
    monkeypatch.setattr(demo, "STEPS", steps)
    result = CliRunner().invoke(demo_app(), ["--out", str(tmp_path)])
    assert result.exit_code == 1
    index = (tmp_path / "REPORT.md").read_text()
    assert "FAILED" in index and "| Working step | ok |" in index
    assert "](good/report/p.png)" in index  # image links re-anchored to the index folder


def demo_app():
    import typer

    a = typer.Typer()
    a.command()(demo.main)
    return a
