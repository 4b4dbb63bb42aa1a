"""Pre-annotation with the real Interpreter (a tiny trained BERT+MLP; the shipped model in integration)."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from annotation.agreement import agreement_report
from annotation.dataset import load_utterances
from annotation.store import AnnotationStore
from annotation.suggest import InterpreterSuggester, SuggestionService
from nli_taxonomy import load_taxonomy

TAX = load_taxonomy()


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from nli_taxonomy.tiny import fixture_examples, make_tiny_bert, tiny_training_args
    from nli_taxonomy.training import train_classifier

    mp = pytest.MonkeyPatch()
    mp.setenv("NLI_COACH_CACHE", str(tmp_path_factory.mktemp("onnx-cache")))
    torch.set_num_threads(1)
    bert = make_tiny_bert(tmp_path_factory.mktemp("tiny-bert"))
    ex = fixture_examples(TAX)
    args = tiny_training_args(bert)
    clf, _ = train_classifier(ex, ex, TAX, args, on_epoch=lambda e: None, progress=False)
    yield clf.save_pretrained(tmp_path_factory.mktemp("model") / "m"), ex
    mp.undo()


@pytest.fixture()
def texts_dataset(tmp_path, tiny_model):
    _, ex = tiny_model
    f = tmp_path / "utts.jsonl"
    f.write_text("".join(json.dumps({"id": f"t{i}", "text": t}) + "\n" for i, t in enumerate(ex.texts)))
    return f


def test_tui_accepts_the_models_suggestion_and_records_it(nli_app, tiny_model, texts_dataset):
    model_dir, ex = tiny_model
    r = CliRunner().invoke(
        nli_app,
        ["annotate", str(texts_dataset), "--tui", "--model", str(model_dir), "--annotator", "ana"],
        input="a\n" * 5 + "q\n",
    )
    assert r.exit_code == 0, r.output
    assert "model: ready" in r.output and "model: " in r.output
    store = AnnotationStore(load_utterances(texts_dataset).default_db_path())
    evs = [e for e in store.events() if e.action == "label"]
    assert len(evs) == 5
    for e in evs:  # accepting = the human label equals the suggestion that is recorded beside it
        assert e.suggestion == e.labels and 0.0 < e.suggestion_confidence <= 1.0 and e.model.startswith("interpreter:")
    rep = agreement_report(store, TAX)
    assert rep["model_vs_human"][0]["accuracy"] == 1.0


def test_suggestions_are_cached_per_text(tiny_model, texts_dataset):
    model_dir, _ = tiny_model
    utts = load_utterances(texts_dataset)
    store = AnnotationStore(utts.default_db_path())
    items = [(it.item_id, it.text) for it in utts.items]
    svc = SuggestionService(store, items, lambda: InterpreterSuggester(str(model_dir)))
    svc.start(background=False)
    assert svc.status == "ready"
    first = svc.get("t0", utts.get("t0").text)
    assert first is not None and first.label in TAX.label_names
    cached = store.get_suggestions(svc.model.name)
    assert len(cached) == len(items)
    # an edited transcript gets its own suggestion
    edited = svc.get("t0", "um okay so")
    assert edited is not None and ("t0", "um okay so") in store.get_suggestions(svc.model.name)


def test_missing_model_dir_is_a_clear_cli_error(nli_app, texts_dataset, tmp_path):
    r = CliRunner().invoke(
        nli_app, ["annotate", str(texts_dataset), "--tui", "--model", str(tmp_path / "nope"), "--annotator", "a"]
    )
    assert r.exit_code == 2 and "no such folder" in r.output


@pytest.mark.integration
def test_shipped_model_suggests(texts_dataset):
    sug = InterpreterSuggester(None)  # the shipped model (nli_taxonomy/models/default) is part of the package
    out = sug.suggest(["take a left", "great job"])
    assert [s.label for s in out] == ["turn_left", "great"]
    assert all(0.5 < s.confidence <= 1.0 for s in out) and sug.name.startswith("interpreter:")
