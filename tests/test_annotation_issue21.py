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
    assert {i: per["ana"].labels for i, per in back.items()} == {i: per["ana"].labels for i, per in st.current().items()}


def test_csv_cell_is_undone_exactly():
    from annotation.interop import csv_cell, csv_uncell

    for v in FORMULAS + ("plain", "", "a=b", "''", 0.5, None):
        assert csv_uncell(csv_cell(v)) == v
