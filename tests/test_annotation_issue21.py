"""Issue 21, the annotation part: CSV formula injection (6), item ids the web app cannot route (5), roles (4)."""

from __future__ import annotations

import csv
import json

import pytest
from typer.testing import CliRunner

from annotation.dataset import load_utterances
from annotation.store import AnnotationStore
from annotation.synthetic import make_fixture_dataset
from nli_coach.cli import app

runner = CliRunner()
FORMULAS = ('=HYPERLINK("http://evil.example/?"&A1,"click")', "+1+2", "-2+3", "@SUM(A1:A9)", "\tx", "'quoted")


@pytest.fixture()
def dataset(tmp_path):
    return make_fixture_dataset(tmp_path / "data", n_sessions=1, per_session=len(FORMULAS))


def _nli(*args, input=None):
    return runner.invoke(app, [str(a) for a in args], input=input)


# --------------------------------------------------------------------------- 6. CSV formula injection
def test_csv_export_escapes_formulas_and_reads_them_back(dataset, tmp_path):
    utts = load_utterances(dataset)
    st = AnnotationStore(utts.default_db_path())
    for it, text in zip(utts.items, FORMULAS):
        st.record(it.item_id, "ana", "label", labels=list(it.labels))
        st.record(it.item_id, "ana", "edit_transcript", transcript=text)  # an annotator's transcript edit
    out = tmp_path / "plain"
    r = _nli("annotate", "export", dataset, "--out", out, "--format", "csv", "--no-model")
    assert r.exit_code == 0, r.output
    with (out / "annotations.csv").open(newline="", encoding="utf-8") as f:
        cells = [c for row in csv.reader(f) for c in row]
    assert not [c for c in cells if c[:1] in ("=", "+", "-", "@", "\t", "\r")]  # nothing a spreadsheet evaluates
    with (out / "annotations.csv").open(newline="", encoding="utf-8") as f:
        texts = [row["text"] for row in csv.DictReader(f)]
    assert texts == ["'" + t for t in FORMULAS]  # the leading apostrophe spreadsheets hide
    other = make_fixture_dataset(tmp_path / "copy", n_sessions=1, per_session=len(FORMULAS))
    r = _nli("annotate", "import", other, out / "annotations.csv")
    assert r.exit_code == 0, r.output
    back = AnnotationStore(load_utterances(other).default_db_path()).current()
    assert {i: per["ana"].labels for i, per in back.items()} == {
        i: per["ana"].labels for i, per in st.current().items()
    }


def test_csv_cell_is_undone_exactly():
    from annotation.interop import csv_cell, csv_uncell

    for v in FORMULAS + ("plain", "", "a=b", "''", 0.5, None):
        assert csv_uncell(csv_cell(v)) == v


# --------------------------------------------------------------------------- 5. ids the web app cannot route
@pytest.mark.parametrize(
    "bad,problem",
    [
        ("clip/001", "contains '/'"),
        ("a\\b", "contains '\\\\'"),
        ("..", "relative path segment"),
        ("a\nb", "control character"),
    ],
)
def test_an_item_id_the_app_cannot_route_is_refused_at_load(tmp_path, bad, problem):
    from annotation.dataset import DatasetError

    f = tmp_path / "utts.jsonl"
    f.write_text(json.dumps({"id": "ok-1", "text": "stop"}) + "\n" + json.dumps({"id": bad, "text": "go"}) + "\n")
    with pytest.raises(DatasetError, match=rf"utts.jsonl:2: utterance id .* {problem}"):
        load_utterances(f)
    r = _nli(
        "annotate", "serve", f, "--tui", "--no-model", "--annotator", "ana", input="q\n"
    )  # refused before it starts
    assert r.exit_code == 2 and "utts.jsonl:2" in r.output and "/api/items/<id>" in r.output, r.output


def test_every_id_the_app_accepts_is_reachable(tmp_path):
    """What load lets through, the server routes: odd but legal ids reach /api/items/{id}."""
    from urllib.parse import quote

    from fastapi.testclient import TestClient

    from annotation.server import create_app
    from annotation.session import AnnotationSession
    from nli_taxonomy import load_taxonomy

    ids = ["clip 001", "a?b", "a#b", "50%", "é.ü", "...", "a..b"]
    f = tmp_path / "utts.jsonl"
    f.write_text("".join(json.dumps({"id": i, "text": "stop"}) + "\n" for i in ids))
    utts = load_utterances(f)
    c = TestClient(
        create_app(AnnotationSession(utts, AnnotationStore(tmp_path / "a.sqlite"), load_taxonomy())),
        base_url="http://127.0.0.1",
    )
    for i in ids:
        r = c.get(f"/api/items/{quote(i, safe='')}", params={"annotator": "ana"})
        assert r.status_code == 200 and r.json()["item_id"] == i, (i, r.status_code, r.text[:200])


# --------------------------------------------------------------------------- 4 (part). the database is private
def test_database_wal_and_token_store_are_0600(tmp_path):
    import os
    import stat

    from annotation.users import UserStore

    old = os.umask(0o022)  # a usual umask: new files would be 0644
    try:
        db = tmp_path / "ann" / "annotations.sqlite"
        st = AnnotationStore(db)
        st.record("u1", "ana", "label", labels=["stop"])
        users = UserStore(db)
        users.add("ana")
        for f in (db, db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")):
            assert f.exists(), f
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, (f, oct(f.stat().st_mode))
        st.close()
        users.close()
        os.chmod(db, 0o644)  # a database made by an older version is tightened when it is opened
        AnnotationStore(db).close()
        assert stat.S_IMODE(db.stat().st_mode) == 0o600
    finally:
        os.umask(old)
