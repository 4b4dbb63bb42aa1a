"""The shipped instruction corpus: loads as a DatasetDict, is big and broad enough, never leaks
across splits, rebuilds byte for byte, and rejects bad files with the file and line named."""

import json
import shutil

import pytest

from corpus.build_instruction_corpus import DEFAULT_SOURCES_DIR, BuildConfig, build, dedup_key, read_source_file
from corpus.instructions import (
    DEFAULT_DATA_DIR,
    SPLITS,
    CorpusError,
    load_instruction_corpus,
    load_instruction_records,
)
from nli_taxonomy import load_taxonomy

MIN_DISTINCT = 1500  # issue 2: at least 1,500 distinct utterances
MIN_PER_SUBTYPE = 80  # issue 2: at least 80 per subtype including `none`


@pytest.fixture(scope="module")
def tax():
    return load_taxonomy()


@pytest.fixture(scope="module")
def records():
    return load_instruction_records()


@pytest.fixture(scope="module")
def dsd():
    return load_instruction_corpus()


def test_loads_as_datasetdict_with_taxonomy_classlabels(dsd, tax):
    import datasets

    assert isinstance(dsd, datasets.DatasetDict)
    assert list(dsd) == ["train", "validation", "test"]
    for split in dsd.values():
        assert split.column_names == ["id", "text", "label", "labels", "source"]
        assert isinstance(split.features["label"], datasets.ClassLabel)
        assert split.features["label"].names == tax.label_names
        assert split.features["labels"].feature.names == tax.label_names
    row = dsd["train"][0]
    names = dsd["train"].features["label"].names
    # the primary label is the one the plug-in acts on
    assert names[row["label"]] == tax.primary_label([names[i] for i in row["labels"]])


def test_size_and_every_subtype_covered(records, tax):
    all_recs = [r for s in SPLITS for r in records[s]]
    keys = {dedup_key(r.text) for r in all_recs}
    assert len(keys) == len(all_recs), "two records share a normalised text"
    assert len(keys) >= MIN_DISTINCT
    for lab in tax.label_names:
        n = sum(r.label == lab for r in all_recs)
        assert n >= MIN_PER_SUBTYPE, f"{lab}: only {n} utterances"
        for s in SPLITS:  # stratified: every subtype is in every split
            assert any(r.label == lab for r in records[s]), f"{lab} missing from {s}"
    multi = [r for r in all_recs if len(r.labels) > 1]
    assert len(multi) >= 60
    assert {"causal", "describe"} <= {lab for r in multi for lab in r.labels}


def test_split_shares_are_about_70_15_15(records):
    """The fixed corpus splits 70/15/15; extension data (train/validation only) splits 70:15 between those two."""
    stats = json.loads((DEFAULT_DATA_DIR / "stats.json").read_text())
    n = sum(len(records[s]) for s in SPLITS)
    n_fixed = n - stats["extension_items"]
    assert abs(len(records["test"]) / n_fixed - 0.15) < 0.03
    tv = len(records["train"]) + len(records["validation"])
    assert abs(len(records["train"]) / tv - 0.70 / 0.85) < 0.03


def test_no_normalised_text_in_two_splits(records):
    where = {}
    for s in SPLITS:
        for r in records[s]:
            k = dedup_key(r.text)
            assert where.setdefault(k, s) == s, f"{r.text!r} is in {where[k]} and {s}"


def test_paper_examples_are_there_with_table1_labels(records, tax):
    by_text = {r.text: r for s in SPLITS for r in records[s]}
    assert by_text["There's a stop sign so we have to stop."].labels == ("stop", "causal")
    assert by_text["You blew a stop sign."].label == "accident"
    assert by_text["Take left, take left, left."].label == "turn_left"
    paper = [r for r in by_text.values() if r.source == "paper"]
    # every example in the taxonomy file (Table 1) is in the corpus, with its subtype among the labels
    for sub in tax.subtypes:
        for ex in sub.examples:
            assert sub.id in by_text[ex].labels, ex
    assert len(paper) >= 25


def test_templates_are_a_minority(records):
    all_recs = [r for s in SPLITS for r in records[s]]
    share = sum(r.source == "template" for r in all_recs) / len(all_recs)
    assert share < 0.25


def test_builder_is_deterministic_and_matches_the_shipped_files(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    build(out_dir=a)
    build(out_dir=b)
    for name in [f"{s}.jsonl" for s in SPLITS] + ["stats.json", "duplicates.json", "build_config.json"]:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
        # the shipped files are the builder's output (nobody edited them by hand)
        assert (a / name).read_bytes() == (DEFAULT_DATA_DIR / name).read_bytes(), name
    stats = json.loads((a / "stats.json").read_text())
    assert stats["exact_duplicates_removed"] + stats["near_duplicates_removed"] > 0


def test_builder_keeps_similar_items_in_one_split(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    lines = ["Take a left.", "take a left take a left", "Um, take a LEFT!", "your on the grass | mistake"]
    lines += ["you're on the grass | mistake"] + [f"go left number {i}" for i in range(40)]
    (src / "turn_left.txt").write_text("\n".join(lines) + "\n")
    stats = build(sources_dir=src, out_dir=tmp_path / "out", cfg=BuildConfig(seed=1))
    assert stats["near_duplicates_removed"] == 1  # "Um, take a LEFT!" == "Take a left." after normalising
    recs = load_instruction_records(tmp_path / "out")
    split_of = {r.text: s for s in SPLITS for r in recs[s]}
    assert split_of["Take a left."] == split_of["take a left take a left"]
    assert split_of["your on the grass"] == split_of["you're on the grass"]


def test_extension_data_never_moves_the_fixed_test_split(tmp_path):
    """`@splits train validation` data is added without changing a byte of the test split; an extension
    item that duplicates or resembles a held-out item is dropped, never put in training."""
    src = tmp_path / "src"
    src.mkdir()
    base = [f"go left number {i}" for i in range(40)] + ["bear left at the fork please"]
    (src / "turn_left.txt").write_text("\n".join(base) + "\n")
    build(sources_dir=src, out_dir=tmp_path / "before", cfg=BuildConfig(seed=1))
    before = load_instruction_records(tmp_path / "before")
    held_out = before["test"][0].text
    ext = ["@splits train validation", "@labels turn_left", held_out.upper() + "!", held_out + " now"]
    ext += [f"swing it left thing {i} quickly" for i in range(20)]
    (src / "v2.txt").write_text("\n".join(ext) + "\n")
    stats = build(sources_dir=src, out_dir=tmp_path / "after", cfg=BuildConfig(seed=1))
    after = load_instruction_records(tmp_path / "after")
    assert (tmp_path / "after" / "test.jsonl").read_bytes() == (tmp_path / "before" / "test.jsonl").read_bytes()
    assert all(r.text in {b.text for s in SPLITS for b in before[s]} for r in after["test"])
    new_texts = {r.text for s in ("train", "validation") for r in after[s]} - {
        r.text for s in SPLITS for r in before[s]
    }
    assert {f"swing it left thing {i} quickly" for i in range(20)} <= new_texts
    assert held_out + " now" not in new_texts  # similar to a test item: dropped
    assert stats["extension_items"] == 20 and stats["extension_items_dropped"] == 1
    assert stats["near_duplicates_removed"] == 1  # the upper-cased copy of the held-out item


def test_extension_directive_rejects_the_test_split(tmp_path, tax):
    p = tmp_path / "v2.txt"
    p.write_text("@splits train test\n@labels stop\nbrake\n")
    with pytest.raises(CorpusError, match=r"v2\.txt:1: @splits .*test split is fixed"):
        read_source_file(p, tax)


def test_check_file_lints_without_quoting_existing_utterances(tmp_path, capsys):
    from corpus.build_instruction_corpus import main

    src = tmp_path / "src"
    src.mkdir()
    (src / "turn_left.txt").write_text(
        "\n".join(f"go left number {i}" for i in range(30)) + "\nsecret held out words\n"
    )
    (src / "v2.txt").write_text(
        "@splits train validation\n@labels turn_left\nnew wording here\nnew wording here\n"
        "secret held out words | stop\n"
    )
    assert main(["--sources", str(src), "--check-file", str(src / "v2.txt")]) == 1
    out = capsys.readouterr().out
    assert "line 4: 'new wording here' duplicates line 3" in out
    assert "line 5: 'secret held out words' conflicts with an existing utterance labelled ['turn_left']" in out
    assert out.count("secret held out words") == 1  # only the file's own line is quoted


def test_builder_rejects_a_labelling_conflict(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "stop.txt").write_text("Stop!\n")
    (src / "bad.txt").write_text("stop\n")
    with pytest.raises(CorpusError, match=r"labelling conflict: .*(stop|bad)\.txt:1"):
        build(sources_dir=src, out_dir=tmp_path / "out")


def test_source_file_errors_name_file_and_line(tmp_path, tax):
    p = tmp_path / "stop.txt"
    p.write_text("Stop!\nbrake now | stopp\n")
    with pytest.raises(CorpusError, match=r"stop\.txt:2: unknown label 'stopp'"):
        read_source_file(p, tax)


def _copy_corpus(tmp_path):
    d = tmp_path / "corpus"
    d.mkdir()
    for s in SPLITS:
        shutil.copy(DEFAULT_DATA_DIR / f"{s}.jsonl", d / f"{s}.jsonl")
    return d


def _append(path, line):
    with path.open("a", encoding="utf-8") as f:
        f.write(line + "\n")


@pytest.mark.parametrize(
    "line, message",
    [
        ('{"id": "x1", "text": "turn", ', r"bad JSON"),
        ('{"id": "x1", "text": "   ", "labels": ["stop"], "label": "stop", "source": "handwritten"}', r"empty text"),
        (
            '{"id": "x1", "text": "go", "labels": ["fly"], "label": "fly", "source": "handwritten"}',
            r"unknown label 'fly'",
        ),
        (
            '{"id": "x1", "text": "go", "labels": ["stop", "causal"], "label": "causal", "source": "handwritten"}',
            r"'label' is 'causal' but the primary label",
        ),
        ('{"id": "x1", "text": "go", "labels": ["stop"], "label": "stop", "source": "gpt"}', r"unknown source 'gpt'"),
        ('{"id": "x1", "text": "go", "labels": ["stop"], "label": "stop"}', r"missing key"),
    ],
)
def test_bad_line_error_names_file_and_line(tmp_path, line, message):
    d = _copy_corpus(tmp_path)
    path = d / "validation.jsonl"
    n_lines = len(path.read_text().splitlines())
    _append(path, line)
    with pytest.raises(CorpusError, match=rf"validation\.jsonl:{n_lines + 1}: {message}"):
        load_instruction_corpus(d)


def test_duplicate_id_across_splits_and_missing_file(tmp_path, records):
    d = _copy_corpus(tmp_path)
    _append(d / "test.jsonl", json.dumps(records["train"][0].to_json()))
    with pytest.raises(CorpusError, match=rf"test\.jsonl: id '{records['train'][0].id}' already used"):
        load_instruction_records(d)
    (d / "train.jsonl").unlink()
    with pytest.raises(CorpusError, match=r"train\.jsonl: split file not found"):
        load_instruction_corpus(d)


def test_sources_exist_and_import_is_light():
    import subprocess
    import sys

    assert DEFAULT_SOURCES_DIR.is_dir()
    code = "import sys, corpus.instructions; print('datasets' in sys.modules, 'torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]


def test_similarity_join_matches_brute_force():
    import random

    from corpus.build_instruction_corpus import _jaccard, _similar_pairs

    rng = random.Random(0)
    vocab = [f"w{i}" for i in range(12)]
    sets = [frozenset(rng.sample(vocab, rng.randint(1, 8))) for _ in range(300)]
    for t in (0.5, 0.8, 0.9, 1.0):
        brute = [(i, j) for i in range(len(sets)) for j in range(i + 1, len(sets)) if _jaccard(sets[i], sets[j]) >= t]
        assert _similar_pairs(sets, t) == brute, t


def test_dedup_key_drops_case_punctuation_apostrophes_and_fillers():
    assert dedup_key("Um, you're on the SIDEWALK!") == dedup_key("youre on the sidewalk")
    assert dedup_key("Uh...") == "uh"  # filler-only speech keeps its words
    assert dedup_key("OK, alright") == dedup_key("okay all right")
    assert dedup_key("take left") != dedup_key("take right")


def test_check_and_report_cli(tmp_path, capsys):
    from corpus.build_instruction_corpus import main

    out = tmp_path / "corpus"
    assert main(["--out", str(out), "--seed", "13"]) == 0
    assert main(["--out", str(out), "--check", "--report", str(tmp_path / "report")]) == 0
    md = (tmp_path / "report" / "instruction_corpus.md").read_text()
    assert "reproduces the shipped files byte for byte" in md and "| none |" in md
    assert (tmp_path / "report" / "counts_per_subtype.png").stat().st_size > 1000
    _append(out / "test.jsonl", "")  # a blank line is a byte change: --check must notice it
    assert main(["--out", str(out), "--check"]) == 1
    assert "test.jsonl differ from a fresh build" in capsys.readouterr().err
