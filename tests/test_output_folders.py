"""Issue 21 item 1: ``-o/--out`` never writes into a non-empty folder that nli-coach did not write.

Each command is pointed at someone else's Hugging Face dataset folder: it must exit 2 with an error
naming the folder, and leave every file as it was (same names, same bytes).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from nli_coach.cli import app
from nli_taxonomy.outdir import MARKER, ForeignOutputError, check_output, claim_output


def _foreign(root: Path) -> dict[str, bytes]:
    """A dataset someone else saved with ``datasets.save_to_disk``: what must survive."""
    d = root / "their-dataset"
    d.mkdir()
    (d / "data-00000-of-00001.arrow").write_bytes(b"\x00arrow shard, not ours")
    (d / "dataset_info.json").write_text('{"their": "info"}')
    (d / "state.json").write_text('{"their": "state"}')
    return {p.name: p.read_bytes() for p in d.iterdir()}


COMMANDS = {  # every command with -o/--out; DIR is the foreign folder; each fails on the folder before any work
    "transcribe": ["transcribe", "{src}/clip.wav", "-o", "{dir}"],
    "corpus synth": ["corpus", "synth", "--out", "{dir}", "--sessions", "1"],
    "corpus report": ["corpus", "report", "{src}", "--gold", "{src}", "--out", "{dir}"],
    "corpus demo": ["corpus", "demo", "--out", "{dir}"],
    "corpus stats": ["corpus", "stats", "shipped", "--out", "{dir}"],
    "annotate export": ["annotate", "export", "{src}", "--out", "{dir}"],
    "annotate export csv": ["annotate", "export", "{src}", "--out", "{dir}", "--format", "csv"],
    "annotate agreement": ["annotate", "agreement", "{src}", "--out", "{dir}"],
    "annotate demo": ["annotate", "demo", "--out", "{dir}"],
    "rl compare": ["rl", "compare", "--config", "smoke", "--methods", "ppo", "--out", "{dir}"],
    "rl train": ["rl", "train", "--method", "ppo", "--config", "smoke", "--out", "{dir}"],
    "rl report": ["rl", "report", "{dir}"],
    "rl report --out": ["rl", "report", "{src}", "--out", "{dir}"],
    "rl robustness": ["rl", "robustness", "--config", "smoke", "--out", "{dir}"],
    "train": ["train", "-o", "{dir}"],
    "evaluate": ["evaluate", "-o", "{dir}"],
}


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_a_foreign_folder_is_refused_and_left_as_it_was(tmp_path, name):
    before = _foreign(tmp_path)
    d = tmp_path / "their-dataset"
    src = tmp_path / "src"
    src.mkdir()
    (src / "clip.wav").write_bytes(b"RIFF")  # never read: the folder is refused first
    args = [a.format(dir=d, src=src) for a in COMMANDS[name]]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 2, (r.exit_code, r.output)
    assert "not written by nli-coach" in r.output and "their-dataset" in r.output, r.output
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before  # nothing deleted, replaced or added


def test_empty_missing_and_own_folders_are_fine(tmp_path):
    new = claim_output(tmp_path / "a" / "new", "nli test")
    assert json.loads((new / MARKER).read_text())["tool"] == "nli-coach"
    (new / "REPORT.md").write_text("ours")
    assert claim_output(new, "nli test") == new  # marked: ours, kept
    empty = tmp_path / "empty"
    empty.mkdir()
    claim_output(empty, "nli test")
    assert (empty / MARKER).is_file()


def test_an_output_of_an_older_nli_coach_is_recognised_and_marked(tmp_path):
    old = tmp_path / "dataset"
    (old / "sessions").mkdir(parents=True)
    (old / "transcribe_config.json").write_text("{}")
    (old / "data-00000-of-00001.arrow").write_bytes(b"ours")
    claim_output(old, "nli transcribe")
    assert (old / MARKER).is_file() and (old / "data-00000-of-00001.arrow").read_bytes() == b"ours"


def test_a_file_and_a_foreign_folder_are_named_errors(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(ForeignOutputError, match="is a file, not a folder"):
        check_output(f, "nli test")
    home = tmp_path / "home"
    home.mkdir()
    for i in range(6):
        (home / f"notes{i}.txt").write_text("mine")
    with pytest.raises(ForeignOutputError, match=r"home: the folder is not empty .*notes0.txt.* and 2 more"):
        claim_output(home, "nli test")
    assert not (home / MARKER).exists()


def test_transcribe_refuses_before_reading_a_bad_manifest_and_creates_nothing(tmp_path):
    """A usage error still writes nothing: the folder is only claimed once the input is good."""
    r = CliRunner().invoke(app, ["transcribe", str(tmp_path / "missing.json"), "-o", str(tmp_path / "out")])
    assert r.exit_code == 2 and not (tmp_path / "out").exists(), r.output
