"""Agreement coefficients against published worked examples, and the report over a store."""

from __future__ import annotations

import json
import random

import pytest
from sklearn.metrics import cohen_kappa_score

from annotation.agreement import (
    agreement_report,
    cohen_kappa,
    fleiss_kappa,
    krippendorff_alpha_nominal,
    write_agreement_report,
)
from annotation.gold import gold_labels
from annotation.store import AnnotationStore
from nli_taxonomy import load_taxonomy


def test_cohen_kappa_matches_sklearn():
    rng = random.Random(1)
    cats = ["a", "b", "c", "d"]
    for _ in range(20):
        a = [rng.choice(cats) for _ in range(50)]
        b = [x if rng.random() < 0.6 else rng.choice(cats) for x in a]
        assert cohen_kappa(a, b) == pytest.approx(cohen_kappa_score(a, b), abs=1e-12)


def test_cohen_kappa_undefined_when_everyone_uses_one_label():
    assert cohen_kappa(["x", "x"], ["x", "x"]) is None
    with pytest.raises(ValueError, match="same items"):
        cohen_kappa(["x"], ["x", "y"])


def test_fleiss_kappa_wikipedia_example():
    # Fleiss (1971) as worked on Wikipedia: 10 subjects, 14 raters, 5 categories -> 0.210
    table = [
        [0, 0, 0, 0, 14],
        [0, 2, 6, 4, 2],
        [0, 0, 3, 5, 6],
        [0, 3, 9, 2, 0],
        [2, 2, 8, 1, 1],
        [7, 7, 0, 0, 0],
        [3, 2, 6, 3, 0],
        [2, 5, 3, 2, 2],
        [6, 5, 2, 1, 0],
        [0, 2, 2, 3, 7],
    ]
    assert fleiss_kappa(table) == pytest.approx(0.210, abs=5e-4)


def test_krippendorff_alpha_worked_example():
    # Krippendorff (2011) "Computing Krippendorff's alpha-reliability", 4 coders x 12 units, nominal: 0.743
    units = [
        [1, 1, 1],
        [2, 2, 3, 2],
        [3, 3, 3, 3],
        [3, 3, 3, 3],
        [2, 2, 2, 2],
        [1, 2, 3, 4],
        [4, 4, 4, 4],
        [1, 1, 2, 1],
        [2, 2, 2, 2],
        [5, 5, 5],
        [1, 1],
        [3],
    ]
    assert krippendorff_alpha_nominal(units) == pytest.approx(0.743, abs=5e-4)


def test_krippendorff_equals_fleiss_family_on_perfect_agreement():
    assert krippendorff_alpha_nominal([["a", "a"], ["b", "b"]]) == pytest.approx(1.0)
    assert fleiss_kappa([[2, 0], [0, 2]]) == pytest.approx(1.0)


def _store(tmp_path):
    st = AnnotationStore(tmp_path / "a.sqlite")
    # ana and ben agree on u1, u2; disagree on u3; ben labels u4 alone; the model was shown each time
    st.record("u1", "ana", "label", labels=["stop", "causal"], suggestion=["stop"], suggestion_confidence=0.9)
    st.record("u1", "ben", "label", labels=["causal", "stop"], suggestion=["stop"], suggestion_confidence=0.9)
    st.record("u2", "ana", "label", labels=["good"], suggestion=["great"], suggestion_confidence=0.5)
    st.record("u2", "ben", "label", labels=["good"], suggestion=["great"], suggestion_confidence=0.5)
    st.record("u3", "ana", "label", labels=["turn_left"], suggestion=["turn_left"], suggestion_confidence=0.7)
    st.record("u3", "ben", "label", labels=["turn_right"], suggestion=["turn_left"], suggestion_confidence=0.7)
    st.record("u4", "ben", "label", labels=["none"])
    return st


def test_report_pairwise_disagreements_and_model(tmp_path):
    tax = load_taxonomy()
    st = _store(tmp_path)
    rep = agreement_report(st, tax)
    (pair,) = rep["pairwise"]
    assert pair["annotators"] == ["ana", "ben"] and pair["n_items"] == 3
    assert pair["percent_agreement"] == pytest.approx(2 / 3, abs=1e-4)
    assert pair["cohen_kappa"] == pytest.approx(
        cohen_kappa_score(["stop", "good", "turn_left"], ["stop", "good", "turn_right"]), abs=1e-4
    )
    assert rep["overall"]["n_items_multi_annotated"] == 3
    assert [d["item_id"] for d in rep["disagreements"]] == ["u3"]
    stop = next(s for s in rep["per_subtype"] if s["subtype"] == "stop")
    assert stop["positive_agreement"] == 1.0
    ana = next(m for m in rep["model_vs_human"] if m["annotator"] == "ana")
    assert ana["n_items"] == 3 and ana["accuracy"] == pytest.approx(2 / 3, abs=1e-4)  # model said great for good
    # gold: u1, u2 unanimous, u4 single; u3 waits for adjudication
    assert set(gold_labels(st)) == {"u1", "u2", "u4"}
    assert set(gold_labels(st, min_annotators=2)) == {"u1", "u2"}


def test_adjudication_resolves_a_disagreement_and_changes_agreement(tmp_path):
    tax = load_taxonomy()
    st = _store(tmp_path)
    st.record("u3", "lead", "adjudicate", labels=["turn_left"])
    g = gold_labels(st)
    assert g["u3"].labels == ("turn_left",) and g["u3"].how == "adjudicated"
    rep = agreement_report(st, tax)
    assert rep["n_disagreements_adjudicated"] == 1
    before = rep["pairwise"][0]["cohen_kappa"]
    st.record("u3", "ben", "label", labels=["turn_left"])  # ben changes their mind
    assert agreement_report(st, tax)["pairwise"][0]["cohen_kappa"] > before


def test_report_files(tmp_path):
    rep = agreement_report(_store(tmp_path), load_taxonomy())
    paths = write_agreement_report(rep, tmp_path / "out")
    md = paths["markdown"].read_text()
    assert "Cohen's kappa per pair" in md and "| ana / ben | 3 |" in md and "u3" in md
    assert json.loads(paths["json"].read_text())["n_disagreements"] == 1
    assert paths["plot"].stat().st_size > 1000
