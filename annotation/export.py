"""``nli annotate export``: the gold-labeled utterances as the train/validation/test splits ``nli train`` reads.

The records have the format of ``corpus/data/instructions/*.jsonl``:
``{"id", "text", "labels", "label", "source"}``; ``text`` is the corrected transcript when an
annotator fixed the speech-to-text, ``label`` is the primary label (``Taxonomy.primary_label``).
Splits are stratified by primary label with a fixed seed, and the config is written beside them.
"""

from __future__ import annotations

import random
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nli_taxonomy.atomic import atomic_write_json, atomic_write_jsonl
from nli_taxonomy.config_base import ConfigBase
from nli_taxonomy.taxonomy import Taxonomy

from annotation.dataset import UtteranceSet
from annotation.gold import gold_labels
from annotation.store import AnnotationStore

SPLITS = ("train", "validation", "test")


@dataclass(frozen=True)
class ExportConfig(ConfigBase):
    """How gold utterances are split for training."""

    seed: int = 0
    """Shuffling seed: the same seed and labels give the same splits."""
    validation_fraction: float = 0.1
    """Share of each label's items in the validation split."""
    test_fraction: float = 0.1
    """Share of each label's items in the held-out test split."""
    min_annotators: int = 1
    """An unadjudicated item is gold only if at least this many people labeled it, all alike."""

    def validate(self) -> None:
        for name in ("validation_fraction", "test_fraction"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {v}")
        if self.validation_fraction + self.test_fraction >= 1.0:
            raise ValueError(
                f"validation_fraction + test_fraction must leave room for train, got {self.validation_fraction} + {self.test_fraction}"
            )
        if self.min_annotators < 1:
            raise ValueError(f"min_annotators must be >= 1, got {self.min_annotators}")


def gold_records(
    store: AnnotationStore, utterances: UtteranceSet, taxonomy: Taxonomy, min_annotators: int = 1
) -> list[dict[str, Any]]:
    """One instruction-corpus record per gold item, in dataset order."""
    gold = gold_labels(store, min_annotators=min_annotators)
    transcripts = store.transcripts()
    known = set(taxonomy.label_names)
    out = []
    for it in utterances.items:
        g = gold.get(it.item_id)
        if g is None:
            continue
        labels = [x for x in g.labels if x in known]  # a taxonomy edit may drop a subtype; never export it
        if not labels:
            continue
        text = transcripts.get(it.item_id, (it.text, 0))[0]
        out.append(
            {
                "id": it.item_id,
                "text": text,
                "labels": labels,
                "label": taxonomy.primary_label(labels),
                "source": f"annotation/{g.how}",
            }
        )
    return out


def split_records(records: list[dict[str, Any]], config: ExportConfig) -> dict[str, list[dict[str, Any]]]:
    """Stratified split that also works for rare labels.

    Within each label the items are shuffled and spread evenly over [0, 1) (rank + jitter over the
    label's count); sorting all items by that key interleaves the labels, so taking the first
    ``test_fraction`` for test and the next ``validation_fraction`` for validation samples every
    label in proportion. The last item of each label always stays in train.
    """
    by_label: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        by_label[r["label"]].append(r)
    rng = random.Random(config.seed)
    keyed: list[tuple[float, str]] = []
    train_only: set[str] = set()
    for label in sorted(by_label):
        group = by_label[label]
        rng.shuffle(group)
        for rank, r in enumerate(group):
            if rank == len(group) - 1:
                train_only.add(r["id"])
            else:
                keyed.append(((rank + rng.random()) / len(group), r["id"]))
    keyed.sort()
    n = len(records)
    n_test = min(len(keyed), int(round(n * config.test_fraction)))
    n_val = min(len(keyed) - n_test, int(round(n * config.validation_fraction)))
    split_of = {rid: "test" for _, rid in keyed[:n_test]}
    split_of.update({rid: "validation" for _, rid in keyed[n_test : n_test + n_val]})
    out: dict[str, list[dict[str, Any]]] = {s: [] for s in SPLITS}
    for r in records:  # dataset order inside each split
        out[split_of.get(r["id"], "train")].append(r)
    return out


def export_splits(
    store: AnnotationStore,
    utterances: UtteranceSet,
    taxonomy: Taxonomy,
    out_dir: str | Path,
    config: ExportConfig | None = None,
) -> dict[str, Any]:
    """Write ``{train,validation,test}.jsonl`` and ``export_config.json`` into ``out_dir``; returns a summary."""
    config = config or ExportConfig()
    records = gold_records(store, utterances, taxonomy, config.min_annotators)
    if not records:
        raise ValueError(
            f"{utterances.source}: no gold-labeled utterances yet (label items, and adjudicate disagreements with `nli annotate adjudicate`)"
        )
    splits = split_records(records, config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for s in SPLITS:
        atomic_write_jsonl(out / f"{s}.jsonl", splits[s])
    summary = {
        "dataset": str(utterances.source),
        "taxonomy": {"name": taxonomy.name, "version": taxonomy.version},
        "config": config.to_dict(),
        "n_gold": len(records),
        "n_items": len(utterances),
        "splits": {s: len(splits[s]) for s in SPLITS},
        "labels": dict(Counter(r["label"] for r in records)),
        "how": dict(Counter(r["source"] for r in records)),
    }
    atomic_write_json(out / "export_config.json", summary)
    return summary
