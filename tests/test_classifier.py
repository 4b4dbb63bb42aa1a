"""The BERT + MLP classifier on a tiny random BERT: training, determinism, persistence, ONNX, metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch  # a core dependency: a broken install fails here, it does not skip

from nli_taxonomy import load_taxonomy  # noqa: E402
from nli_taxonomy.baselines import KeywordMatcher, TfidfLogReg  # noqa: E402
from nli_taxonomy.data import DataError, LabeledExamples, load_labeled_splits  # noqa: E402
from nli_taxonomy.evaluation import (  # noqa: E402
    Predictions,
    choose_thresholds,
    command_key,
    evaluate_predictions,
    expected_calibration_error,
    stratified_folds,
)
from nli_taxonomy.model import InstructionClassifier, ModelLoadError  # noqa: E402
from nli_taxonomy.taxonomy import TaxonomyError  # noqa: E402
from nli_taxonomy.tiny import fixture_examples, make_tiny_bert, tiny_training_args  # noqa: E402
from nli_taxonomy.training import TrainingArguments, class_weight_vector, train_classifier  # noqa: E402

TAX = load_taxonomy()


@pytest.fixture(scope="module", autouse=True)
def _cache(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("NLI_COACH_CACHE", str(tmp_path_factory.mktemp("onnx-cache")))
    torch.set_num_threads(1)
    yield
    mp.undo()


@pytest.fixture(scope="module")
def tiny_bert(tmp_path_factory):
    return make_tiny_bert(tmp_path_factory.mktemp("tiny-bert"))


def tiny_args(encoder, **kw) -> TrainingArguments:
    return tiny_training_args(encoder, **kw)


@pytest.fixture(scope="module")
def trained(tiny_bert, tmp_path_factory):
    ex = fixture_examples(TAX)
    clf, res = train_classifier(ex, ex, TAX, tiny_args(tiny_bert), on_epoch=lambda e: None, progress=False)
    d = clf.save_pretrained(tmp_path_factory.mktemp("model") / "m")
    return clf, res, d


def test_frozen_mlp_overfits_twenty_examples(trained):
    clf, res, _ = trained
    ex = fixture_examples(TAX)
    clf.backend = "torch"
    assert clf.predict(ex.texts) == ex.label
    assert res.val_accuracy == 1.0


def test_multilabel_head_learns_stop_plus_causal(trained):
    clf, _, _ = trained
    multi = clf.predict_scores(["there is a stop sign so stop"]).multi[0]
    names = TAX.label_names
    assert multi[names.index("stop")] > 0.5 and multi[names.index("causal")] > 0.5
    assert multi[names.index("great")] < 0.5


def test_save_load_round_trip_gives_identical_outputs(trained):
    clf, _, d = trained
    assert sorted(p.name for p in d.iterdir()) == ["config.json", "head.safetensors"]
    texts = fixture_examples(TAX).texts
    a = InstructionClassifier.from_pretrained(d, backend="torch").predict_scores(texts)
    clf.backend = "torch"
    b = clf.predict_scores(texts)
    np.testing.assert_array_equal(a.probs, b.probs)
    np.testing.assert_array_equal(a.multi, b.multi)
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["label_names"] == TAX.label_names and cfg["taxonomy_version"] == TAX.version
    assert cfg["training"]["seed"] == 0 and "val_accuracy" in cfg["metrics"]


def test_same_seed_same_weights_other_seed_differs(tiny_bert):
    ex = fixture_examples(TAX)
    runs = [
        train_classifier(ex, ex, TAX, tiny_args(tiny_bert, epochs=5, seed=s), on_epoch=lambda e: None, progress=False)[
            0
        ]
        for s in (1, 1, 2)
    ]
    for k in runs[0].head_weights:
        np.testing.assert_array_equal(runs[0].head_weights[k], runs[1].head_weights[k])
    assert not np.array_equal(runs[0].head_weights["fc1.weight"], runs[2].head_weights["fc1.weight"])


def test_onnx_matches_torch(trained):
    _, _, d = trained
    texts = fixture_examples(TAX).texts
    ref = InstructionClassifier.from_pretrained(d, backend="torch").predict_scores(texts).probs
    fp32 = InstructionClassifier.from_pretrained(d, backend="onnx", quantize=False)
    np.testing.assert_allclose(fp32.predict_scores(texts).probs, ref, atol=1e-4)
    # batch of one runs unpadded; it must agree with the padded batch
    np.testing.assert_allclose(fp32.predict_scores(texts[3:4]).probs[0], ref[3], atol=1e-4)
    int8 = InstructionClassifier.from_pretrained(d, backend="onnx", quantize=True)
    assert (int8.predict_scores(texts).probs.argmax(1) == ref.argmax(1)).mean() >= 0.9


def test_token_budget_batches_cover_every_row_once_within_the_budget():
    from nli_taxonomy.encoder import token_budget_batches

    lengths = [5, 40, 7, 7, 200, 3, 12, 9, 9, 9, 30]
    batches = token_budget_batches(lengths, max_tokens=32, max_batch=3)
    flat = np.concatenate(batches)
    assert sorted(flat.tolist()) == list(range(len(lengths)))
    assert [lengths[i] for i in flat] == sorted(lengths)  # length order: padding stays small
    for b in batches:
        assert len(b) <= 3
        assert len(b) == 1 or len(b) * max(lengths[i] for i in b) <= 32  # a lone long row still gets a call


def test_finetune_mode_trains_and_saves_its_encoder(tiny_bert, tmp_path):
    ex = fixture_examples(TAX)
    args = tiny_args(tiny_bert, mode="finetune", epochs=25, encoder_lr=1e-3)
    clf, _ = train_classifier(ex, ex, TAX, args, on_epoch=lambda e: None, progress=False)
    assert clf.predict(ex.texts) == ex.label
    d = clf.save_pretrained(tmp_path / "ft")
    assert (d / "encoder" / "model.safetensors").is_file() and (d / "encoder" / "tokenizer.json").is_file()
    assert json.loads((d / "config.json").read_text())["encoder"] == "encoder"
    again = InstructionClassifier.from_pretrained(d, backend="torch")
    np.testing.assert_allclose(again.predict_scores(ex.texts).probs, clf.predict_scores(ex.texts).probs, atol=1e-6)


def test_missing_or_corrupt_model_dir_names_the_file(trained, tmp_path):
    _, _, d = trained
    with pytest.raises(ModelLoadError, match="model directory not found"):
        InstructionClassifier.from_pretrained(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelLoadError, match=r"config\.json: missing"):
        InstructionClassifier.from_pretrained(tmp_path / "empty")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text("{not json")
    with pytest.raises(ModelLoadError, match=r"config\.json: corrupt JSON"):
        InstructionClassifier.from_pretrained(bad)
    (bad / "config.json").write_text((d / "config.json").read_text())
    with pytest.raises(ModelLoadError, match=r"head\.safetensors: missing"):
        InstructionClassifier.from_pretrained(bad)
    (bad / "head.safetensors").write_bytes((d / "head.safetensors").read_bytes()[:100])
    with pytest.raises(ModelLoadError, match=r"head\.safetensors: corrupt"):
        InstructionClassifier.from_pretrained(bad)
    cfg = json.loads((d / "config.json").read_text())
    cfg["hidden_sizes"] = [16, 8]
    (bad / "config.json").write_text(json.dumps(cfg))
    (bad / "head.safetensors").write_bytes((d / "head.safetensors").read_bytes())
    with pytest.raises(ModelLoadError, match="has shape"):
        InstructionClassifier.from_pretrained(bad)
    cfg["hidden_sizes"], cfg["learning_rate"] = [64, 32], 0.1
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelLoadError, match=r"unknown key\(s\) \['learning_rate'\]"):
        InstructionClassifier.from_pretrained(bad)
    cfg.pop("learning_rate")
    cfg["encoder"] = str(tmp_path / "no-such-encoder")
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelLoadError, match="encoder folder not found"):
        InstructionClassifier.from_pretrained(bad)


def test_training_arguments_validate_up_front():
    with pytest.raises(ValueError, match="mode must be"):
        TrainingArguments(mode="distill")
    with pytest.raises(ValueError, match="epochs must be >= 1"):
        TrainingArguments(epochs=0)
    assert TrainingArguments(mode="finetune").epochs == 4 and TrainingArguments().epochs == 300


def test_class_weights_balance_counts():
    w = class_weight_vector(np.array([0, 0, 0, 1]), 3)
    assert w[2] == 0 and w[1] == pytest.approx(3 * w[0])
    assert (w[0] * 3 + w[1] * 1) == pytest.approx(4.0)


# --- metrics ------------------------------------------------------------------------------------
def _onehot_probs(pred_ids: list[str], conf: float = 0.9) -> np.ndarray:
    names = TAX.label_names
    p = np.full((len(pred_ids), len(names)), (1 - conf) / (len(names) - 1))
    for i, s in enumerate(pred_ids):
        p[i, names.index(s)] = conf
    return p


def test_command_accuracy_counts_same_implementation_as_right():
    assert command_key(TAX, "mistake") == command_key(TAX, "terrible")
    assert command_key(TAX, "causal") == command_key(TAX, "none")
    assert command_key(TAX, "turn_left") != command_key(TAX, "turn_right")
    gold = ["mistake", "turn_left", "describe", "great"]
    ex = LabeledExamples(["a", "b", "c", "d"], [(g,) for g in gold], gold)
    res = evaluate_predictions(
        Predictions("m", _onehot_probs(["terrible", "turn_right", "none", "great"])), ex, TAX, n_boot=50
    )
    assert res["accuracy"] == 0.25
    assert res["command_accuracy"] == 0.75  # mistake->terrible and describe->none have the gold command
    assert res["type_accuracy"] == 0.75  # reward, action(yes), state->none(no), reward
    assert res["per_subtype"]["great"] == {"precision": 1.0, "recall": 1.0, "f1": 1.0, "support": 1}
    assert len(res["misclassified"]) == 3
    lo, hi = res["accuracy_ci95"]
    assert 0.0 <= lo <= 0.25 <= hi <= 1.0


def test_ece_zero_when_calibrated_and_large_when_overconfident():
    conf = np.array([0.8] * 10)
    assert expected_calibration_error(conf, np.array([1] * 8 + [0] * 2, bool))[0] == pytest.approx(0.0)
    assert expected_calibration_error(np.array([0.99] * 10), np.zeros(10, bool))[0] == pytest.approx(0.99)


def test_thresholds_abstain_on_the_unsure_wrong_ones():
    y = np.array([0, 1, 2, 3] * 5)
    probs = np.eye(15)[y] * 0.9 + 0.1 / 15
    probs[0] = np.eye(15)[5] * 0.3 + 0.7 / 15  # one wrong, unsure prediction
    t, m = choose_thresholds(probs, y, min_coverage=0.9)
    conf = probs.max(1)
    assert conf[0] < t <= conf[1:].min() or m > 0
    # whichever knob does it (threshold or margin), the chosen pair abstains on exactly the unsure wrong one
    from nli_taxonomy.evaluation import acted_mask

    acted = acted_mask(probs, t, m)
    assert not acted[0] and acted[1:].all(), (t, m, acted)
    assert choose_thresholds(probs, y, min_coverage=1.0) == (0.0, 0.0)


def test_stratified_folds_partition_and_stratify():
    y = np.repeat(np.arange(4), 10)
    folds = stratified_folds(y, 5, seed=0)
    allidx = np.sort(np.concatenate(folds))
    np.testing.assert_array_equal(allidx, np.arange(40))
    for f in folds:
        assert np.bincount(y[f], minlength=4).tolist() == [2, 2, 2, 2]
    with pytest.raises(ValueError, match="folds must be >= 2"):
        stratified_folds(y, 1, 0)


# --- data and baselines ---------------------------------------------------------------------------
def test_data_loaders_read_jsonl_csv_and_hf_and_name_bad_rows(tmp_path):
    (tmp_path / "d.jsonl").write_text(
        '{"text": "take a left", "label": "turn_left"}\n{"text": "stop so stop", "labels": ["causal", "stop"]}\n'
    )
    ex = load_labeled_splits(tmp_path / "d.jsonl")["d"]
    assert ex.label == ["turn_left", "stop"] and ex.labels[1] == ("stop", "causal")
    (tmp_path / "d.csv").write_text("text,label,labels\ntake a right,turn_right,\nstop now,stop,stop;causal\n")
    ex = load_labeled_splits(tmp_path / "d.csv")["d"]
    assert ex.label == ["turn_right", "stop"] and ex.labels[1] == ("stop", "causal")
    import datasets

    ds = datasets.Dataset.from_dict(
        {"text": ["go faster"], "label": [TAX.label_names.index("speed_up")]},
        features=datasets.Features(
            {"text": datasets.Value("string"), "label": datasets.ClassLabel(names=TAX.label_names)}
        ),
    )
    datasets.DatasetDict({"test": ds}).save_to_disk(str(tmp_path / "hf"))
    assert load_labeled_splits(tmp_path / "hf")["test"].label == ["speed_up"]
    (tmp_path / "bad.jsonl").write_text('{"text": "ok", "label": "turn_left"}\n{"text": "x", "label": "fly"}\n')
    with pytest.raises(DataError, match=r"bad\.jsonl:2: unknown label 'fly'"):
        load_labeled_splits(tmp_path / "bad.jsonl")
    (tmp_path / "bad.csv").write_text("words,label\nhi,none\n")
    with pytest.raises(DataError, match="needs a 'text' column"):
        load_labeled_splits(tmp_path / "bad.csv")
    with pytest.raises(DataError, match="no such file"):
        load_labeled_splits(tmp_path / "missing.jsonl")


def test_tfidf_baseline_json_round_trip_and_keyword_rules(tmp_path):
    ex = fixture_examples(TAX)
    m = TfidfLogReg(TAX.label_names).fit(ex, TAX)
    assert (m.predict_proba(ex.texts).argmax(1) == ex.label_indices(TAX)).mean() >= 0.9
    m.save(tmp_path / "tfidf.json")
    again = TfidfLogReg.load(tmp_path / "tfidf.json")
    np.testing.assert_allclose(again.predict_proba(ex.texts), m.predict_proba(ex.texts))
    assert not (tmp_path / "tfidf.json").read_bytes().startswith(b"\x80")  # JSON, not a pickle
    kw = KeywordMatcher.from_file(TAX)
    assert kw.predict_one("take a left") == "turn_left"
    assert kw.predict_one("you crashed into the wall") == "accident"
    assert kw.predict_one("blah blah") == "none"
    (tmp_path / "rules.toml").write_text('fallback = "none"\n[[rules]]\nsubtype = "fly"\npatterns = ["x"]\n')
    with pytest.raises(TaxonomyError, match=r"rules\[0\]\.subtype 'fly'"):
        KeywordMatcher.from_file(TAX, tmp_path / "rules.toml")


def test_report_has_every_section_and_plot(trained, tmp_path):
    from nli_taxonomy.harness import run_evaluation
    from nli_taxonomy.report import write_report

    _, _, d = trained
    data = tmp_path / "data"
    data.mkdir()
    rows = "".join(
        json.dumps({"text": t, "labels": list(l)}) + "\n"
        for t, l in zip(fixture_examples(TAX).texts, fixture_examples(TAX).labels)
    )
    for s in ("train", "validation", "test"):
        (data / f"{s}.jsonl").write_text(rows)
    rep = run_evaluation(d, data, "test", folds=2, n_boot=50)
    md = write_report(rep, tmp_path / "report").read_text()
    for section in (
        "## Summary",
        "accuracy",
        "macro-F1",
        "command accuracy",
        "## Abstention",
        "ECE",
        "## Per subtype",
        "## Confusion matrix",
        "2-fold cross-validation",
        "## Misclassified",
        "tfidf_logreg",
        "keyword_rules",
        "Multi-label",
    ):
        assert section in md, section
    for png in ("confusion_matrix", "confidence_hist", "reliability", "coverage_accuracy", "per_subtype_f1"):
        assert (tmp_path / "report" / f"{png}.png").stat().st_size > 1000
    js = json.loads((tmp_path / "report" / "report.json").read_text())
    assert js["results"]["bert_mlp"]["accuracy"] == 1.0
    assert len(js["cv"]["models"]["bert_mlp"]["folds"]) == 2


# --- ensembles of heads, batch-invariant sentence vectors -------------------------------------


def test_ensemble_saves_stacked_heads_and_averages_their_probabilities(tiny_bert, tmp_path):
    from nli_taxonomy.model import head_forward_numpy

    ex = fixture_examples(TAX)
    clf, res = train_classifier(
        ex, ex, TAX, tiny_args(tiny_bert, epochs=20, ensemble=3), on_epoch=lambda e: None, progress=False
    )
    assert clf.config.ensemble_size == 3 and len(res.member_val_accuracy) == 3
    assert {e.member for e in res.history} == {0, 1, 2}
    w = clf.head_weights
    assert w["fc1.weight"].shape == (3, 64, 32) and w["out.bias"].shape == (3, len(TAX.label_names))
    assert not np.array_equal(w["fc1.weight"][0], w["fc1.weight"][1])  # members are initialised apart
    x = clf.embed(ex.texts)
    members = [head_forward_numpy({k: v[i] for k, v in w.items()}, x, True)[0] for i in range(3)]
    np.testing.assert_allclose(clf.scores_from_embeddings(x).probs, np.mean(members, axis=0), rtol=1e-5, atol=1e-7)
    d = clf.save_pretrained(tmp_path / "ens")
    back = InstructionClassifier.from_pretrained(d)
    assert back.config.ensemble_size == 3
    np.testing.assert_array_equal(back.predict_scores(ex.texts).probs, clf.predict_scores(ex.texts).probs)
    cfg = json.loads((d / "config.json").read_text())
    assert [h["val_accuracy"] for h in cfg["metrics"]["heads"]] == res.member_val_accuracy


def test_ensemble_training_is_deterministic_whatever_the_thread_order(tiny_bert):
    ex = fixture_examples(TAX)
    a, b = (
        train_classifier(
            ex, ex, TAX, tiny_args(tiny_bert, epochs=5, ensemble=3), on_epoch=lambda e: None, progress=False
        )[0]
        for _ in range(2)
    )
    for k in a.head_weights:
        np.testing.assert_array_equal(a.head_weights[k], b.head_weights[k])


def test_stacked_head_file_with_the_wrong_member_count_is_refused(trained, tmp_path):
    import shutil

    _, _, d = trained
    bad = tmp_path / "bad"
    shutil.copytree(d, bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["ensemble_size"] = 2  # the file holds one head
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ModelLoadError, match="head.safetensors.*shape"):
        InstructionClassifier.from_pretrained(bad)


def test_finetuning_refuses_an_ensemble(tiny_bert):
    with pytest.raises(ValueError, match="frozen"):
        tiny_args(tiny_bert, mode="finetune", ensemble=2)


def test_sentence_vectors_do_not_depend_on_their_batch_and_match_the_plug_in(tiny_bert, trained):
    from nli_taxonomy.training import EmbeddingCache

    texts = fixture_examples(TAX).texts
    together = EmbeddingCache(tiny_bert, pool_layers=[-1], persist=False, progress=False)(texts)
    alone = EmbeddingCache(tiny_bert, pool_layers=[-1], persist=False, progress=False)(texts[5:6])[0]
    reversed_ = EmbeddingCache(tiny_bert, pool_layers=[-1], persist=False, progress=False)(texts[::-1])[::-1]
    np.testing.assert_array_equal(together[5], alone)
    np.testing.assert_array_equal(together, reversed_)
    clf = trained[0]
    onnx = InstructionClassifier(clf.config, clf.head_weights, clf.encoder_dir, backend="onnx")
    np.testing.assert_array_equal(onnx.embed(texts[5:6])[0], alone)  # what interpret() computes for one utterance


def test_encoder_fingerprint_follows_weight_content_not_path(tiny_bert, tmp_path):
    import shutil

    from nli_taxonomy.onnx_runtime import encoder_fingerprint

    copy = tmp_path / "elsewhere"
    shutil.copytree(tiny_bert, copy)
    assert encoder_fingerprint(copy) == encoder_fingerprint(tiny_bert)
    assert encoder_fingerprint(copy, [1, 2]) != encoder_fingerprint(copy)
    other = make_tiny_bert(tmp_path / "other", seed=1)
    assert encoder_fingerprint(other) != encoder_fingerprint(tiny_bert)
