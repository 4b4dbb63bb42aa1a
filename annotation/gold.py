"""Gold labels: what an item's final label is, from the annotators' labels and any adjudication.

Policy (the usual one in Label Studio / Prodigy review workflows): an adjudicated label wins;
otherwise an item is gold when at least ``min_annotators`` people labeled it and they all chose
the same label set; items where people disagree wait for adjudication.
"""

from __future__ import annotations

from dataclasses import dataclass

from annotation.store import AnnotationStore, ItemLabel


@dataclass(frozen=True)
class GoldLabel:
    labels: tuple[str, ...]
    how: str  # "adjudicated" | "unanimous"
    annotators: tuple[str, ...]


def labeled_only(per_item: dict[str, ItemLabel]) -> dict[str, ItemLabel]:
    return {a: lab for a, lab in per_item.items() if lab.status == "labeled"}


def disagreements(current: dict[str, dict[str, ItemLabel]]) -> list[str]:
    """Items labeled by two or more people whose label sets differ (order-insensitive)."""
    out = []
    for item_id, per in current.items():
        lab = labeled_only(per)
        if len(lab) >= 2 and len({frozenset(x.labels) for x in lab.values()}) > 1:
            out.append(item_id)
    return out


def gold_labels(store: AnnotationStore, *, min_annotators: int = 1) -> dict[str, GoldLabel]:
    """``{item_id: GoldLabel}`` for every item that has a final label under the policy above."""
    if min_annotators < 1:
        raise ValueError(f"min_annotators must be >= 1, got {min_annotators}")
    current = store.current()
    out: dict[str, GoldLabel] = {}
    for item_id, per in current.items():
        lab = labeled_only(per)
        if len(lab) >= min_annotators and len({frozenset(x.labels) for x in lab.values()}) == 1:
            first = next(iter(lab.values()))
            out[item_id] = GoldLabel(first.labels, "unanimous", tuple(lab))
    for item_id, (labels, who) in store.adjudications().items():
        out[item_id] = GoldLabel(labels, "adjudicated", (who,))
    return out
