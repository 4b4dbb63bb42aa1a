"""Issue 21 item 2: every path into a session id is validated; a failing session never touches the others.

A recording named ``..wav`` had the stem ``.``: as a session id, ``OUT/sessions/.`` is ``OUT/sessions``
itself, so installing it moved every finished session aside and rewrote the dataset index with 0 rows.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from corpus.session import Manifest, Session, SessionError
from corpus_helpers import TEXTS, make_session

os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _run(args):
    from nli_coach.cli import app

    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


def _rows(out: Path) -> int:
    import pyarrow.parquet as pq

    return pq.read_table(out / "utterances.parquet").num_rows


@pytest.mark.parametrize("name", ["..wav", "...wav", "-.wav", "_.mp4"])
def test_a_bare_file_whose_name_gives_no_session_id_is_a_named_error(tmp_path, name):
    p = tmp_path / name
    p.write_bytes(b"RIFF")
    with pytest.raises(SessionError, match=rf"{name}: the file name gives no usable session id"):
        Manifest.load(p)


def test_a_bare_file_id_never_starts_with_a_dot_or_holds_a_slash(tmp_path):
    p = tmp_path / ".take 1.wav"
    p.write_bytes(b"RIFF")
    (s,) = Manifest.load(p).sessions
    assert s.session_id == "take_1"


@pytest.mark.parametrize("sid", [".", "..", "a/b", ".hidden", "", "x" * 129])
def test_a_session_built_in_code_gets_the_same_check(sid):
    with pytest.raises(SessionError, match="session id"):
        Session(sid, Path("a.wav"))


def test_installing_outside_the_sessions_folder_moves_nothing(tmp_path):
    from corpus.pipeline import install_session

    sessions = tmp_path / "sessions"
    (sessions / "good").mkdir(parents=True)
    (sessions / "good" / "session.json").write_text("{}")
    tmp = sessions / ".x.1.tmp"
    tmp.mkdir()
    with pytest.raises(ValueError, match="not a session folder"):
        install_session(tmp, sessions / ".")  # == sessions itself
    assert (sessions / "good" / "session.json").is_file() and tmp.is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sessions"]


@pytest.mark.integration
def test_a_recording_named_dot_dot_wav_leaves_the_dataset_as_it_was(tmp_path):
    entry = make_session(tmp_path / "s0", "s0", offset_s=0.5, seed=0, starts=(1.0, 3.6, 6.4), texts=TEXTS)
    good = tmp_path / entry["audio"]
    out = tmp_path / "dataset"
    first = _run(["transcribe", good, "-o", out, "-j", "1"])
    assert first.exit_code == 0, first.output
    n = _rows(out)
    assert n > 0
    before = sorted(p.relative_to(out) for p in (out / "sessions").rglob("*"))
    (tmp_path / "bad").mkdir()
    dotdot = tmp_path / "bad" / "..wav"
    shutil.copy(good, dotdot)
    res = _run(["transcribe", dotdot, "-o", out, "-j", "1"])
    assert res.exit_code == 2, res.output
    assert "..wav" in res.output and "session id" in res.output, res.output
    assert sorted(p.relative_to(out) for p in (out / "sessions").rglob("*")) == before
    assert not list(out.glob(".sessions.old.*")) and _rows(out) == n
