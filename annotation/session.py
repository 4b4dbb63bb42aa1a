"""One annotation session over a dataset: the queue, each item's view, and validated writes.

The web app and the terminal mode are thin layers over :class:`AnnotationSession`, so both label
the same way, validate labels against the same taxonomy and store the same events.
"""

from __future__ import annotations

import random
import zlib
from enum import Enum
from pathlib import Path
from typing import Any, Iterable
from urllib.parse import quote

from nli_taxonomy.taxonomy import Taxonomy

from annotation.dataset import Item, UtteranceSet, resolve_media
from annotation.gold import adjudication_states, disagreements, has_disagreement, judge_adjudications, labeled_only
from annotation.shortcuts import taxonomy_config, validate_labels
from annotation.store import ADJUDICATOR_ROLES, AnnotationStore, Event, check_annotator
from annotation.suggest import SuggestionService
from annotation.users import UserStore


class Order(str, Enum):
    """Queue order. ``least_confident``: the model's least confident items first (active learning)."""

    dataset = "dataset"
    least_confident = "least-confident"
    random = "random"


class ConflictError(ValueError):
    """The transcript changed since the client loaded it (another annotator edited it)."""


class AdjudicationError(ValueError):
    """An adjudication the rules refuse; ``status`` is the HTTP answer that fits (403: not an adjudicator, 409:
    nothing to decide), so the web app and the terminal give the same message."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


class AnnotationSession:
    def __init__(
        self,
        utterances: UtteranceSet,
        store: AnnotationStore,
        taxonomy: Taxonomy,
        suggestions: SuggestionService | None = None,
        *,
        media_roots: Iterable[Path] = (),
        default_order: Order = Order.dataset,
    ) -> None:
        self.utterances = utterances
        self.store = store
        self.taxonomy = taxonomy
        self.suggestions = suggestions or SuggestionService(store, [], enabled=False)
        self.media_roots = [utterances.root, *[Path(p).resolve() for p in media_roots]]
        self.default_order = default_order

    # --- reading -------------------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        return {
            "dataset": self.utterances.name,
            "n_items": len(self.utterances),
            "taxonomy": taxonomy_config(self.taxonomy),
            "model": {"status": self.suggestions.status, "name": getattr(self.suggestions.model, "name", None)},
            "orders": [o.value for o in Order],
            "default_order": self.default_order.value,
        }

    def transcript(self, item: Item, transcripts: dict[str, tuple[str, int]] | None = None) -> tuple[str, int]:
        t = (transcripts if transcripts is not None else self.store.transcripts()).get(item.item_id)
        return t if t is not None else (item.text, 0)

    def ordered_ids(self, annotator: str, order: Order) -> list[str]:
        ids = [it.item_id for it in self.utterances.items]
        if order is Order.least_confident:
            big = float("inf")
            ids.sort(key=lambda i: c if (c := self.suggestions.confidence(i)) is not None else big)
        elif order is Order.random:  # stable per annotator, so a restart gives the same queue
            random.Random(zlib.crc32(annotator.encode("utf-8"))).shuffle(ids)
        return ids

    def queue(self, annotator: str, order: Order) -> dict[str, Any]:
        """The annotator's queue with each item's status, and where to resume."""
        annotator = check_annotator(annotator)
        current = self.store.current()
        rows = []
        for i in self.ordered_ids(annotator, order):
            mine = current.get(i, {}).get(annotator)
            rows.append({"item_id": i, "status": mine.status if mine else "todo"})
        resume = next((r["item_id"] for r in rows if r["status"] == "todo"), None)
        if resume is None:
            resume = next((r["item_id"] for r in rows if r["status"] == "skipped"), rows[0]["item_id"])
        return {"order": order.value, "items": rows, "resume": resume, "progress": self.progress(annotator, current)}

    def progress(self, annotator: str, current=None) -> dict[str, Any]:
        current = current if current is not None else self.store.current()
        mine = [per[annotator] for per in current.values() if annotator in per]
        n_lab = sum(m.status == "labeled" for m in mine)
        n_skip = sum(m.status == "skipped" for m in mine)
        n = len(self.utterances)
        return {
            "total": n,
            "labeled": n_lab,
            "skipped": n_skip,
            "remaining": n - n_lab - n_skip,
            "labeled_by_anyone": sum(1 for per in current.values() if labeled_only(per)),
            "annotators": self.store.annotators(),
        }

    def media_url(self, rel: str) -> str | None:
        if rel and resolve_media(self.media_roots, rel) is not None:
            return "/media/" + quote(rel)
        return None

    def item_view(self, item_id: str, annotator: str) -> dict[str, Any]:
        annotator = check_annotator(annotator)
        item = self.utterances.get(item_id)
        text, version = self.transcript(item)
        sug = self.suggestions.get(item_id, text)
        per = self.store.current().get(item_id, {})
        mine = per.get(annotator)
        video = self.media_url(item.video_path)
        if video and item.start_s is not None and item.end_s is not None:
            video += f"#t={max(0.0, item.start_s - 1.0):.2f},{item.end_s + 1.0:.2f}"  # a short clip around it
        return {
            **item.public(),
            "text": text,
            "original_text": item.text,
            "transcript_version": version,
            "audio_url": self.media_url(item.audio_path),
            "image_url": self.media_url(item.thumbnail_path),
            "video_url": video,
            "suggestion": None
            if sug is None
            else {"label": sug.label, "labels": list(sug.labels), "confidence": sug.confidence, "model": sug.model},
            "mine": None if mine is None else {"status": mine.status, "labels": list(mine.labels), "note": mine.note},
            "model_status": self.suggestions.status,
            "n_other_annotators": len([a for a in per if a != annotator]),
            "position": self.utterances.position(item_id),
        }

    # --- writing -------------------------------------------------------------------------------
    def _suggestion_fields(self, item: Item) -> dict[str, Any]:
        text, _ = self.transcript(item)
        sug = self.suggestions.get(item.item_id, text)
        if sug is None:
            return {}
        return {
            "suggestion": sug.labels or ((sug.label,) if sug.label else ()),
            "suggestion_confidence": sug.confidence,
            "model": sug.model,
        }

    def label(
        self,
        item_id: str,
        annotator: str,
        labels: list[str],
        *,
        note: str | None = None,
        event_id: str | None = None,
        source: str = "web",
    ) -> Event:
        """Record ``annotator``'s label set for an item (empty list: clear it), with the suggestion shown."""
        item = self.utterances.get(item_id)
        labs = validate_labels(self.taxonomy, labels)
        _, version = self.transcript(item)
        return self.store.record(
            item_id,
            annotator,
            "label",
            labels=labs,
            note=note,
            transcript_version=version,
            event_id=event_id,
            source=source,
            **self._suggestion_fields(item),
        )

    def skip(
        self, item_id: str, annotator: str, *, note: str | None = None, event_id: str | None = None, source: str = "web"
    ) -> Event:
        item = self.utterances.get(item_id)
        _, version = self.transcript(item)
        return self.store.record(
            item_id,
            annotator,
            "skip",
            note=note,
            transcript_version=version,
            event_id=event_id,
            source=source,
            **self._suggestion_fields(item),
        )

    def edit_transcript(
        self,
        item_id: str,
        annotator: str,
        text: str,
        *,
        base_version: int | None = None,
        event_id: str | None = None,
        source: str = "web",
    ) -> Event:
        """Store a corrected transcript; the original stays in the dataset and the log keeps every version."""
        item = self.utterances.get(item_id)
        cur_text, version = self.transcript(item)
        if base_version is not None and base_version != version:
            raise ConflictError(
                f"item {item_id}: the transcript was changed to {cur_text!r} (version {version}) since you loaded version {base_version}; reload it"
            )
        text = text.strip()
        if text == cur_text:
            raise ValueError(f"item {item_id}: transcript unchanged")
        return self.store.record(
            item_id,
            annotator,
            "edit_transcript",
            transcript=text,
            transcript_version=version,
            event_id=event_id,
            source=source,
        )

    def undo(
        self, annotator: str, *, scope: str = "annotate", event_id: str | None = None, source: str = "web"
    ) -> Event | None:
        return self.store.undo(annotator, scope=scope, event_id=event_id, source=source)

    def adjudicator_role(self, annotator: str, role: str | None = None) -> str:
        """The role ``annotator`` adjudicates as, or an :class:`AdjudicationError` (403) when it is not an adjudicator's.
        ``role`` is a logged-in account's; without it (terminal, single-user server) the database says: its owner
        when it has no accounts, else the account's role."""
        name = check_annotator(annotator)
        if role is None:
            role = UserStore.local_role(self.store.path, name)
        if role in ADJUDICATOR_ROLES:
            return role
        how = "`nli annotate users add DATASET NAME --role adjudicator` (with --replace for an existing account)"
        if role is None:
            raise AdjudicationError(
                f"{name!r} has no account in this team database ({self.store.path}): only an adjudicator "
                f"adjudicates; the owner makes one with {how}",
                403,
            )
        raise AdjudicationError(
            f"{name!r} is an {role}: only an adjudicator adjudicates (an adjudicator's account: {how})", 403
        )

    def adjudicate(
        self,
        item_id: str,
        annotator: str,
        labels: list[str],
        *,
        role: str | None = None,
        force: bool = False,
        reason: str | None = None,
        event_id: str | None = None,
        source: str = "web",
    ) -> Event:
        """Record an adjudicator's gold label for an item with a disagreement, or, with ``force`` and a ``reason``, a
        forced review of any item (logged as such). One in the adjudicator's own favour is recorded but is not gold
        until a second adjudicator chooses the same labels (:mod:`annotation.gold`)."""
        item = self.utterances.get(item_id)
        labs = validate_labels(self.taxonomy, labels)
        if not labs:
            raise ValueError(f"item {item_id}: a gold label needs at least one subtype")
        role = self.adjudicator_role(annotator, role)
        reason = (reason or "").strip() or None
        if force and reason is None:
            raise ValueError(f"item {item_id}: a forced review needs a reason (it is logged with the gold label)")
        retry = event_id is not None and self.store.has_event(
            event_id
        )  # the stored event (or a 409), whatever the item is now
        if not force and not retry and not has_disagreement(self.store.current().get(item_id, {})):
            theirs = {a: list(x.labels) for a, x in labeled_only(self.store.current().get(item_id, {})).items()}
            raise AdjudicationError(
                f"item {item_id} has no disagreement between annotators (labels: {theirs or 'none yet'}): "
                "nothing to adjudicate; an adjudicator can force a review (force: true, with a reason)",
                409,
            )
        _, version = self.transcript(item)
        return self.store.record(
            item_id,
            annotator,
            "adjudicate",
            labels=labs,
            transcript_version=version,
            event_id=event_id,
            source=source,
            note=reason if force else None,
            review="forced" if force else "disagreement",
            role=role,
        )

    def adjudication_status(self, item_id: str, adjudicator: str | None = None) -> dict[str, Any]:
        """The item's gold label under the rules now, who chose it, and why ``adjudicator``'s choice is not gold (if not)."""
        st = judge_adjudications(
            self.store.current().get(item_id, {}),
            self.store.adjudication_events().get(item_id, ()),
            self.store.has_accounts(),
        )
        why = next((p["why"] for p in st.pending if p["adjudicator"] == adjudicator), None)
        return {"gold": list(st.gold) if st.gold else None, "adjudicators": list(st.adjudicators), "pending": why}

    def disagreement_views(self) -> list[dict[str, Any]]:
        current = self.store.current()
        adj = adjudication_states(self.store)
        transcripts = self.store.transcripts()
        out = []
        for i in sorted(
            disagreements(current), key=lambda i: self.utterances.position(i) if i in self.utterances else 1 << 30
        ):
            if i not in self.utterances:
                continue
            item = self.utterances.get(i)
            text, _ = self.transcript(item, transcripts)
            lab = labeled_only(current[i])
            out.append(
                {
                    "item_id": i,
                    "text": text,
                    "audio_url": self.media_url(item.audio_path),
                    "image_url": self.media_url(item.thumbnail_path),
                    "labels": {a: list(x.labels) for a, x in sorted(lab.items())},
                    "notes": {a: x.note for a, x in sorted(lab.items()) if x.note},
                    "gold": list(adj[i].gold) if i in adj and adj[i].gold else None,
                    "adjudicator": ", ".join(adj[i].adjudicators) if i in adj and adj[i].gold else None,
                    "pending": list(adj[i].pending) if i in adj else [],
                }
            )
        return out
