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


def test_strict_json_writes_null_for_nan_and_plain_numbers_for_numpy(tmp_path):
    """One strict writer for every part: strict parsers reject NaN, so it is null in the file."""
    import json
    from dataclasses import dataclass

    import numpy as np

    from nli_taxonomy.atomic import atomic_write_json

    @dataclass
    class Point:
        x: float

    p = atomic_write_json(
        tmp_path / "s.json",
        {"a": float("nan"), "b": np.float32(1.5), "c": np.array([1, 2]), "d": Point(float("inf")), "e": (1, None)},
        strict=True,
    )

    def refuse(c):
        raise ValueError(c)

    assert json.loads(p.read_text(), parse_constant=refuse) == {
        "a": None,
        "b": 1.5,
        "c": [1, 2],
        "d": {"x": None},
        "e": [1, None],
    }
    assert "NaN" in atomic_write_json(tmp_path / "loose.json", {"a": float("nan")}).read_text()  # the default keeps it
