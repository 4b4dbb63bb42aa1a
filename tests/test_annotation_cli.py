"""`nli annotate ...` as a user runs it: terminal labeling, agreement, adjudication, export, import."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from annotation.dataset import load_utterances
from annotation.interop import export_label_studio, label_studio_config
from annotation.shortcuts import label_shortcuts
from annotation.store import AnnotationStore, Suggestion
from annotation.synthetic import make_fixture_dataset
from nli_taxonomy import load_taxonomy
from nli_coach.cli import app

runner = CliRunner()


@pytest.fixture()
def dataset(tmp_path):
    return make_fixture_dataset(tmp_path / "data", n_sessions=2, per_session=5)


def _nli(*args, input=None):
    return runner.invoke(app, [str(a) for a in args], input=input)


def test_tui_labels_with_taxonomy_keys_and_resumes(dataset):
    tax = load_taxonomy()
    keys = label_shortcuts(tax)
    # item 1: an action plus Causal by keys; item 2: skip; item 3: by subtype id; then quit
    answers = f"{keys['stop']} {keys['causal']}\ns\ngood\nq\n"
    r = _nli("annotate", dataset, "--tui", "--no-model", "--annotator", "ana", input=answers)
    assert r.exit_code == 0, r.output
    assert all(f"[{keys[s.id]}] {s.name}" in r.output for s in tax.subtypes)  # the legend is the taxonomy
    cur = AnnotationStore(dataset / "annotations" / "annotations.sqlite").current()
    ids = [it.item_id for it in load_utterances(dataset).items]
    assert cur[ids[0]]["ana"].labels == ("stop", "causal")
    assert cur[ids[1]]["ana"].status == "skipped"
    assert cur[ids[2]]["ana"].labels == ("good",)
    # a restart starts at the first item ana has not done
    r = _nli("annotate", "serve", dataset, "--tui", "--no-model", "--annotator", "ana", input="q\n")
    assert f"[4/{len(ids)}] {ids[3]}" in r.output


def test_tui_rejects_unknown_labels_and_keeps_going(dataset):
    r = _nli("annotate", dataset, "--tui", "--no-model", "--annotator", "ana", input="flying\nstop\nq\n")
    assert r.exit_code == 0
    assert "unknown label 'flying'" in r.output
    assert len(AnnotationStore(dataset / "annotations" / "annotations.sqlite").events()) == 1


def test_serve_refuses_a_public_address(dataset):
    r = _nli("annotate", dataset, "--host", "0.0.0.0", "--no-model")
    assert r.exit_code != 0 and "--allow-remote" in r.output


def test_missing_dataset_is_a_clear_error(tmp_path):
    r = _nli("annotate", "agreement", tmp_path / "nope")
    assert r.exit_code == 2 and "no such file or folder" in r.output


def _label_two_annotators(dataset):
    utts = load_utterances(dataset)
    st = AnnotationStore(utts.default_db_path())
    for n, it in enumerate(utts.items):
        st.record(it.item_id, "ana", "label", labels=list(it.labels))
        other = list(it.labels) if n % 3 else ["none"] if it.labels[0] != "none" else ["good"]
        st.record(it.item_id, "ben", "label", labels=other)
    return utts, st


def test_agreement_adjudicate_export(dataset, tmp_path):
    utts, st = _label_two_annotators(dataset)
    out = tmp_path / "agree"
    r = _nli("annotate", "agreement", dataset, "--out", out)
    assert r.exit_code == 0, r.output
    rep = json.loads((out / "agreement.json").read_text())
    n_dis = rep["n_disagreements"]
    assert n_dis == 4 and "Cohen's kappa ana / ben" in r.output
    assert (out / "agreement.md").is_file() and (out / "agreement_per_subtype.png").is_file()
    # adjudicate in the terminal: take ana's labels for every disagreement
    r = _nli("annotate", "adjudicate", dataset, "--annotator", "lead", input="ana\n" * n_dis)
    assert r.exit_code == 0 and f"{n_dis} gold label(s) saved" in r.output
    exp = tmp_path / "exp"
    r = _nli("annotate", "export", dataset, "--out", exp, "--seed", "3")
    assert r.exit_code == 0, r.output
    rows = [
        json.loads(x) for s in ("train", "validation", "test") for x in (exp / f"{s}.jsonl").read_text().splitlines()
    ]
    assert len(rows) == len(utts)
    assert all(set(r) == {"id", "text", "labels", "label", "source"} for r in rows)
    assert {r["id"]: r["labels"] for r in rows} == {it.item_id: list(it.labels) for it in utts.items}
    cfg = json.loads((exp / "export_config.json").read_text())
    assert cfg["config"]["seed"] == 3 and sum(cfg["splits"].values()) == len(utts)
    # the same seed gives the same splits
    _nli("annotate", "export", dataset, "--out", tmp_path / "exp2", "--seed", "3")
    assert (exp / "test.jsonl").read_text() == (tmp_path / "exp2" / "test.jsonl").read_text()


def test_export_without_gold_fails_clearly(dataset, tmp_path):
    r = _nli("annotate", "export", dataset, "--out", tmp_path / "x")
    assert r.exit_code == 1 and "no gold-labeled utterances" in r.output


def test_label_studio_round_trip(dataset, tmp_path):
    utts, st = _label_two_annotators(dataset)
    out = tmp_path / "ls"
    r = _nli("annotate", "export", dataset, "--out", out, "--format", "label-studio", "--no-model")
    assert r.exit_code == 0, r.output
    tasks = json.loads((out / "label_studio_tasks.json").read_text())
    assert len(tasks) == len(utts) and tasks[0]["data"]["audio"].startswith("/data/local-files/?d=audio/")
    assert not any("predictions" in t for t in tasks)  # --no-model: no pre-annotations
    cfg = (out / "label_config.xml").read_text()
    assert cfg == label_studio_config(load_taxonomy()) and 'alias="causal"' in cfg
    # with a model's suggestions in the cache they become Label Studio predictions
    st.put_suggestions([(it.item_id, it.text, Suggestion("stop", ("stop",), 0.4, "m")) for it in utts.items])
    export_label_studio(st, utts, load_taxonomy(), out / "label_studio_tasks.json", model="m")
    tasks = json.loads((out / "label_studio_tasks.json").read_text())
    assert (
        tasks[0]["predictions"][0]["result"][0]["value"]["choices"] == ["stop"]
        and tasks[0]["predictions"][0]["score"] == 0.4
    )
    # simulate what Label Studio exports after a person labeled two tasks (one cancelled)
    tasks[0]["annotations"] = [
        {
            "id": 11,
            "completed_by": {"email": "cy@lab"},
            "result": [
                {"from_name": "labels", "to_name": "text", "type": "choices", "value": {"choices": ["Stop", "causal"]}}
            ],
        }
    ]
    tasks[1]["annotations"] = [{"id": 12, "completed_by": 7, "was_cancelled": True, "result": []}]
    tasks[2]["annotations"] = [
        {
            "id": 13,
            "completed_by": 7,
            "result": [{"from_name": "labels", "to_name": "text", "type": "choices", "value": {"choices": ["Flying"]}}],
        }
    ]
    ls_export = tmp_path / "ls_export.json"
    ls_export.write_text(json.dumps(tasks))
    r = _nli("annotate", "import", dataset, ls_export)
    assert r.exit_code == 1 and "unknown label 'Flying'" in r.output and "2 label(s) imported" in r.output
    cur = AnnotationStore(utts.default_db_path()).current()
    assert cur[utts.items[0].item_id]["ls:cy@lab"].labels == ("stop", "causal")
    assert cur[utts.items[0].item_id]["ls:cy@lab"].suggestion == ("stop",)  # prediction kept beside the label
    assert cur[utts.items[1].item_id]["ls:7"].status == "skipped"
    r = _nli("annotate", "import", dataset, ls_export)
    assert "0 label(s) imported, 2 already present" in r.output


@pytest.mark.parametrize("fmt", ["jsonl", "csv"])
def test_plain_export_import_round_trip(dataset, tmp_path, fmt):
    utts, st = _label_two_annotators(dataset)
    out = tmp_path / "plain"
    r = _nli("annotate", "export", dataset, "--out", out, "--format", fmt, "--no-model")
    assert r.exit_code == 0, r.output
    other = make_fixture_dataset(tmp_path / "copy", n_sessions=2, per_session=5)  # same ids, fresh log
    r = _nli("annotate", "import", other, out / f"annotations.{fmt}")
    assert r.exit_code == 0, r.output
    assert AnnotationStore(other / "annotations" / "annotations.sqlite").current().keys() == st.current().keys()
    a = {
        i: {k: v.labels for k, v in per.items()}
        for i, per in AnnotationStore(other / "annotations" / "annotations.sqlite").current().items()
    }
    b = {i: {k: v.labels for k, v in per.items()} for i, per in st.current().items()}
    assert a == b


def test_plain_import_of_simple_rows_needs_an_annotator(dataset, tmp_path):
    f = tmp_path / "labels.csv"
    ids = [it.item_id for it in load_utterances(dataset).items]
    f.write_text(f"id,labels\n{ids[0]},stop|causal\n{ids[1]},good\n")
    r = _nli("annotate", "import", dataset, f)
    assert r.exit_code == 1 and "pass --annotator" in r.output
    r = _nli("annotate", "import", dataset, f, "--annotator", "dee")
    assert r.exit_code == 0 and "2 label(s) imported" in r.output


def test_demo_writes_a_report(tmp_path):
    r = _nli("annotate", "demo", "--out", tmp_path / "demo", "--no-model")
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "demo" / "summary.json").read_text())
    assert summary["n_items"] == 40 and summary["n_adjudicated"] == summary["n_disagreements"]
    assert 0 < summary["fleiss_kappa"] < 1
    for f in (
        "README.md",
        "agreement/agreement.md",
        "export/train.jsonl",
        "dataset-stats/stats.md",
        "label_studio/label_config.xml",
    ):
        assert (tmp_path / "demo" / f).is_file(), f
