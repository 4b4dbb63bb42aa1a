"""Gold labels: what an item's final label is, from the annotators' labels and any adjudication.

Policy (the usual one in Label Studio / Prodigy review workflows): a valid adjudicated label wins;
otherwise an item is gold when at least ``min_annotators`` people labeled it and they all chose
the same label set; items where people disagree wait for adjudication.

An adjudication is valid (issue 21) when all of these hold, judged on the log as it is now, so an event
written by an older version or straight into the store is held to the same rules as one made through the app:

- it was made as an adjudicator: the role recorded with it is ``adjudicator`` (a team account) or
  ``single-user`` (a database without accounts); an event from before roles counts only while the
  database has no accounts;
- the item has a disagreement between annotators, or the adjudicator forced a review (logged as such);
- it is not in the adjudicator's own favour (the labels they gave the item themselves), unless a second
  adjudicator's latest adjudication of the item chose the same labels.

Each adjudicator's latest adjudication of an item is the one that counts; the gold label is the most recent
valid one. The rest are *pending*, with the reason.
"""

from __future__ import annotations

from dataclasses import dataclass

from annotation.store import ADJUDICATOR_ROLES, AnnotationStore, Event, ItemLabel


@dataclass(frozen=True)
class GoldLabel:
    labels: tuple[str, ...]
    how: str  # "adjudicated" | "unanimous"
    annotators: tuple[str, ...]


def labeled_only(per_item: dict[str, ItemLabel]) -> dict[str, ItemLabel]:
    return {a: lab for a, lab in per_item.items() if lab.status == "labeled"}


def disagreements(current: dict[str, dict[str, ItemLabel]]) -> list[str]:
    """Items labeled by two or more people whose label sets differ (order-insensitive)."""
    return [item_id for item_id, per in current.items() if has_disagreement(per)]


def has_disagreement(per_item: dict[str, ItemLabel]) -> bool:
    """Two or more people labeled the item with different label sets."""
    lab = labeled_only(per_item)
    return len(lab) >= 2 and len({frozenset(x.labels) for x in lab.values()}) > 1


@dataclass(frozen=True)
class AdjudicationState:
    """Where an item's adjudication stands: the valid gold (labels and who chose them), and what does not count."""

    gold: tuple[str, ...] | None
    adjudicators: tuple[str, ...]
    pending: tuple[
        dict[str, object], ...
    ]  # {"adjudicator", "labels", "why"} for each latest adjudication that is not gold


def _role_ok(e: Event, accounts: bool) -> bool:
    return e.role in ADJUDICATOR_ROLES or (e.role is None and not accounts)


def judge_adjudications(per_item: dict[str, ItemLabel], events: tuple[Event, ...], accounts: bool) -> AdjudicationState:
    """The rules of this module's docstring for one item: ``events`` are its effective adjudications in log order."""
    latest: dict[str, Event] = {}
    for e in events:
        latest[e.annotator] = e
    disputed = has_disagreement(per_item)
    own = {a: frozenset(x.labels) for a, x in labeled_only(per_item).items()}
    valid: list[Event] = []
    pending: list[dict[str, object]] = []
    for a, e in latest.items():
        labels = frozenset(e.labels or ())
        why = None
        if not _role_ok(e, accounts):
            why = (
                f"{a} adjudicated as {e.role or 'an annotator of the version before roles'}: only an adjudicator's "
                "adjudication is gold"
            )
        elif e.review != "forced" and not disputed:
            why = "the item has no disagreement between annotators and this was not a forced review"
        elif own.get(a) == labels and not any(
            b != a and _role_ok(f, accounts) and frozenset(f.labels or ()) == labels for b, f in latest.items()
        ):
            why = f"{a} labeled this item so themselves: a second adjudicator must choose the same labels"
        if why is None:
            valid.append(e)
        else:
            pending.append({"adjudicator": a, "labels": list(e.labels or ()), "why": why})
    if not valid:
        return AdjudicationState(None, (), tuple(pending))
    best = max(valid, key=lambda e: e.seq)
    gold = frozenset(best.labels or ())
    who = tuple(sorted(e.annotator for e in valid if frozenset(e.labels or ()) == gold))
    return AdjudicationState(tuple(best.labels or ()), who, tuple(pending))


def adjudication_states(store: AnnotationStore) -> dict[str, AdjudicationState]:
    """``{item_id: AdjudicationState}`` for every item with an effective adjudication."""
    current = store.current()
    accounts = store.has_accounts()
    return {i: judge_adjudications(current.get(i, {}), evs, accounts) for i, evs in store.adjudication_events().items()}


def valid_adjudications(store: AnnotationStore) -> dict[str, tuple[tuple[str, ...], tuple[str, ...]]]:
    """``{item_id: (gold labels, adjudicators)}``: only adjudications that follow the rules."""
    return {i: (s.gold, s.adjudicators) for i, s in adjudication_states(store).items() if s.gold is not None}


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
    for item_id, (labels, who) in valid_adjudications(store).items():
        out[item_id] = GoldLabel(labels, "adjudicated", who)
    return out
