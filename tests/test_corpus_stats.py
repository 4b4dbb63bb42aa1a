"""`nli corpus stats`: the paper's data analysis on an annotated utterance dataset and on the shipped corpus."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from annotation.dataset import load_utterances
from annotation.stats import write_stats_report
from annotation.store import AnnotationStore
from annotation.synthetic import make_fixture_dataset
from corpus.stats import CorpusRow, corpus_stats
from nli_taxonomy import load_taxonomy


def test_counts_shares_and_lengths_on_known_rows():
    tax = load_taxonomy()
    act, rew = tax.action_ids()[0], tax.reward_ids()[0]
    rows = [
        CorpusRow("a", "turn now", (act,), training_level="trained", participant_id="p1"),
        CorpusRow("b", "well done you", (rew,), training_level="trained", participant_id="p2"),
        CorpusRow("c", "there is a sign so stop", ("causal", act), training_level="non_trained", participant_id="p1"),
        CorpusRow("d", "um", ("none",), training_level="autopilot", participant_id="p2"),
        CorpusRow("e", "not labeled yet", (), training_level="trained", participant_id="p1"),
    ]
    st = corpus_stats(rows, tax)
    assert st["n_utterances"] == 5 and st["n_labeled"] == 4 and st["n_multi_label"] == 1
    assert st["by_type"]["action"] == 2  # 'causal + action' counts as action: the primary label is actionable
    assert st["share_action_or_reward"] == 0.75 and st["share_action"] == 0.5 and st["share_reward"] == 0.25
    assert st["label_occurrences"]["causal"] == 1 and st["by_subtype"]["causal"] == 0
    assert st["by_training_level"]["trained"] == {"action": 1, "reward": 1, "(unlabeled)": 1}
    assert st["by_participant"]["p1"]["action"] == 2
    assert st["length_words"]["all"]["max"] == 6 and st["length_words"]["all"]["n"] == 5


def test_stats_on_annotated_dataset_uses_gold_from_the_log(tmp_path):
    ds = make_fixture_dataset(tmp_path / "d", n_sessions=2, per_session=4)
    utts = load_utterances(ds)
    st = AnnotationStore(utts.default_db_path())
    first = utts.items[0]
    new = "none" if first.labels[0] != "none" else "good"
    st.record(first.item_id, "ana", "label", labels=[new])
    rep = write_stats_report(ds, tmp_path / "out")
    expected = [new] + [
        it.labels[0] if len(it.labels) == 1 else load_taxonomy().primary_label(it.labels) for it in utts.items[1:]
    ]
    assert sum(rep["by_subtype"].values()) == len(utts)
    assert rep["by_subtype"][new] == sum(1 for x in expected if x == new)
    assert set(rep["by_training_level"]) == {it.training_level for it in utts.items}
    md = (tmp_path / "out" / "stats.md").read_text()
    assert "By training level" in md and "By participant" in md and "action or reward" in md
    for png in ("by_type.png", "by_subtype.png", "by_training_level.png", "by_participant.png", "length.png"):
        assert (tmp_path / "out" / png).stat().st_size > 2000, png


def test_corpus_alone_reads_instruction_corpora_and_names_the_reader_of_datasets(tmp_path):
    from corpus.stats import load_corpus_rows

    rows, described = load_corpus_rows("shipped")
    assert len(rows) > 100 and "shipped instruction corpus" in described
    ds = make_fixture_dataset(tmp_path / "d", n_sessions=1, per_session=2)
    with pytest.raises(ValueError, match="annotation.stats"):
        load_corpus_rows(ds)


def test_stats_on_the_shipped_corpus(tmp_path):
    rep = write_stats_report("shipped", tmp_path / "out")
    assert rep["n_utterances"] > 100 and rep["n_labeled"] == rep["n_utterances"]
    assert rep["share_action_or_reward"] > 0.5  # the paper: most instructions are actions and rewards
    assert json.loads((tmp_path / "out" / "stats.json").read_text())["by_split"].keys() >= {
        "train",
        "validation",
        "test",
    }


def test_cli_and_bad_input(tmp_path):
    from nli_coach.cli import app

    r = CliRunner().invoke(app, ["corpus", "stats", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "no such file or folder" in r.output
    f = tmp_path / "instr.jsonl"
    f.write_text(
        json.dumps({"id": "1", "text": "go left", "labels": ["turn_left"], "label": "turn_left", "source": "x"}) + "\n"
    )
    r = CliRunner().invoke(app, ["corpus", "stats", str(f), "--out", str(tmp_path / "o")])
    assert r.exit_code == 0, r.output
    assert "action or reward 100.0%" in r.output
