"""The leave-families-out measure (issue 24): every corpus item has a phrasing family, and the folds hold each
family out exactly once."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from leave_family_out import family_folds  # noqa: E402

from corpus.build_instruction_corpus import DEFAULT_SOURCES_DIR, record_families  # noqa: E402
from corpus.instructions import DEFAULT_DATA_DIR  # noqa: E402


def test_every_shipped_item_has_the_family_it_was_written_in():
    families = record_families()
    stems = {p.stem for p in DEFAULT_SOURCES_DIR.glob("*.txt")} | {"templates"}
    for split in ("train", "validation", "test"):
        for line in (DEFAULT_DATA_DIR / f"{split}.jsonl").read_text(encoding="utf-8").splitlines():
            rid = json.loads(line)["id"]
            assert families.get(rid) in stems, (split, rid)


@pytest.mark.parametrize("groups", [0, 2, 5])
def test_folds_hold_every_family_out_exactly_once(groups):
    sizes = {"stop": 120, "v3_praise": 300, "templates": 200, "paper": 15, "v2_rewards": 800, "good": 110}
    folds = family_folds(sizes, groups)
    held = [f for fold in folds for f in fold]
    assert sorted(held) == sorted(sizes)  # each family exactly once
    assert len(folds) == (len(sizes) if groups == 0 else groups)
    if groups:
        load = sorted(sum(sizes[f] for f in fold) for fold in folds)
        assert load[-1] - load[0] <= max(sizes.values())  # dealt about evenly
    assert family_folds(sizes, groups) == folds  # deterministic


def test_a_candidate_recipe_is_parsed_and_a_bad_one_is_refused_naming_it():
    from leave_family_out import _train_args

    assert _train_args(["pool_layers=[4,5,6]", "dropout=0.5"]) == {"pool_layers": [4, 5, 6], "dropout": 0.5}
    for bad, says in (("pool=[1]", "TrainingArguments field"), ("dropout=high", "JSON"), ("seed=3", "--seed")):
        with pytest.raises(SystemExit, match=says):
            _train_args([bad])
