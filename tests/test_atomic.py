"""Outputs are written atomically: a failed write leaves the previous file whole and no temp files."""

import json

import pytest

from nli_taxonomy.atomic import atomic_write_json, atomic_write_text


def test_replaces_whole_file_and_creates_parents(tmp_path):
    p = tmp_path / "a" / "b" / "out.json"
    atomic_write_json(p, {"x": 1})
    atomic_write_json(p, {"x": 2})
    assert json.loads(p.read_text()) == {"x": 2}
    assert oct(p.stat().st_mode & 0o777) == "0o644"
    assert [f.name for f in p.parent.iterdir()] == ["out.json"]


def test_failed_write_keeps_the_old_file(tmp_path, monkeypatch):
    p = tmp_path / "report.md"
    atomic_write_text(p, "old report\n")

    def crash(*_):  # the process dies between writing the new bytes and renaming them into place
        raise KeyboardInterrupt

    monkeypatch.setattr("nli_taxonomy.atomic.os.replace", crash)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(p, "new report that never lands\n")
    assert p.read_text() == "old report\n"
    assert [f.name for f in tmp_path.iterdir()] == ["report.md"]
