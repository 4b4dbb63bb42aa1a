"""Annotation storage that never loses work: an append-only event log in SQLite (WAL mode).

Every click is one committed row (``synchronous=FULL``): killing the app at any moment loses at
most the click whose request had not returned yet. Rows are never updated or deleted (triggers
enforce it); the current label of an item for an annotator, the current transcript and the gold
label are *derived* by replaying the log, so two annotators labeling at once never overwrite
each other, and an undo is itself an event that names the event it cancels.
"""

from __future__ import annotations

import json
import os
import sqlite3
import threading
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

SCHEMA_VERSION = 2  # 2: adjudications record the adjudicator's role and why the item was reviewed (issue 21)
ACTIONS = ("label", "skip", "undo", "edit_transcript", "adjudicate")
# What an undo may cancel, by scope: an annotator's undo never touches their adjudications.
UNDO_SCOPES = {"annotate": ("label", "skip", "edit_transcript"), "adjudicate": ("adjudicate",)}
MAX_NAME_LEN = 64
# Why an adjudicator decided an item: it had a disagreement, or an adjudicator forced a review (with a reason, in note).
REVIEWS = ("disagreement", "forced")
# Who an adjudication was made as: an adjudicator's account, or the owner of a database without accounts (single-user).
ADJUDICATOR_ROLES = ("adjudicator", "single-user")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS events (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    event_id TEXT NOT NULL UNIQUE,          -- client-chosen id: a retried request is stored once
    item_id TEXT NOT NULL,
    annotator TEXT NOT NULL,
    action TEXT NOT NULL CHECK (action IN ('label','skip','undo','edit_transcript','adjudicate')),
    labels TEXT,                            -- JSON list of subtype ids (label / adjudicate)
    transcript TEXT,                        -- edit_transcript: the new text
    transcript_version INTEGER NOT NULL DEFAULT 0,  -- seq of the edit the annotator saw (0 = original)
    suggestion TEXT,                        -- JSON list: the model's labels shown at the time
    suggestion_confidence REAL,
    model TEXT,
    note TEXT,
    undoes INTEGER REFERENCES events(seq),  -- undo: the event it cancels
    source TEXT NOT NULL DEFAULT 'web',
    created_at TEXT NOT NULL,
    review TEXT,                            -- adjudicate: 'disagreement' or 'forced' (schema 2)
    role TEXT                               -- adjudicate: the adjudicator's role when they decided (schema 2)
);
CREATE INDEX IF NOT EXISTS events_item ON events(item_id);
CREATE INDEX IF NOT EXISTS events_annotator ON events(annotator);
CREATE TRIGGER IF NOT EXISTS events_no_update BEFORE UPDATE ON events
    BEGIN SELECT RAISE(ABORT, 'annotation events are append-only'); END;
CREATE TRIGGER IF NOT EXISTS events_no_delete BEFORE DELETE ON events
    BEGIN SELECT RAISE(ABORT, 'annotation events are append-only'); END;
CREATE TABLE IF NOT EXISTS suggestions (
    item_id TEXT NOT NULL,
    text TEXT NOT NULL,
    model TEXT NOT NULL,
    label TEXT,
    labels TEXT NOT NULL,
    confidence REAL,
    PRIMARY KEY (item_id, text, model)
);
"""


class StoreError(ValueError):
    """A request the store refuses (bad annotator name, unknown action, ...); the message says why."""


class EventConflictError(StoreError):
    """An ``event_id`` already stored for a different event: a retry must repeat the same request."""


# What a client chose (a retry repeats them); the rest (suggestion shown, transcript version, time) is the
# server's record of the moment and may differ between a request and its retry.
_CLIENT_FIELDS = ("item_id", "annotator", "action", "labels", "transcript", "note", "review")


@dataclass(frozen=True)
class Event:
    seq: int
    event_id: str
    item_id: str
    annotator: str
    action: str
    labels: tuple[str, ...] | None
    transcript: str | None
    transcript_version: int
    suggestion: tuple[str, ...] | None
    suggestion_confidence: float | None
    model: str | None
    note: str | None
    undoes: int | None
    source: str
    created_at: str
    review: str | None = None
    role: str | None = None

    def to_json(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["labels"] = list(self.labels) if self.labels is not None else None
        d["suggestion"] = list(self.suggestion) if self.suggestion is not None else None
        return d


@dataclass(frozen=True)
class ItemLabel:
    """An annotator's current verdict on one item, derived from their effective events."""

    status: str  # "labeled" | "skipped"
    labels: tuple[str, ...]
    note: str
    seq: int
    suggestion: tuple[str, ...] | None
    suggestion_confidence: float | None
    transcript_version: int
    created_at: str


@dataclass(frozen=True)
class Suggestion:
    """A model's pre-annotation of one utterance."""

    label: str | None
    labels: tuple[str, ...]
    confidence: float | None
    model: str


def check_annotator(name: str) -> str:
    """Normalise and validate an annotator name (shown in reports, so keep it printable and short)."""
    if not isinstance(name, str):
        raise StoreError("annotator name must be a string")
    name = name.strip()
    if not name:
        raise StoreError("annotator name is empty; enter a name (any nickname) to start labeling")
    if len(name) > MAX_NAME_LEN:
        raise StoreError(f"annotator name is {len(name)} characters long; at most {MAX_NAME_LEN} allowed")
    if not name.isprintable():
        raise StoreError("annotator name contains control characters")
    return name


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def _loads_labels(s: str | None) -> tuple[str, ...] | None:
    return None if s is None else tuple(json.loads(s))


def private_db_files(path: str | os.PathLike) -> None:
    """Make the database at ``path`` and its ``-wal`` / ``-shm`` / ``-journal`` files mode 0600: they hold every
    label, note and transcript and the annotators' token hashes. A new database is created 0600 (never readable
    by others, not even for a moment); a file this user cannot chmod is left as it is."""
    p = os.fspath(path)
    try:
        os.close(os.open(p, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
    except FileExistsError:
        pass
    except OSError:  # a folder, no permission: the open that follows names the problem
        return
    for f in (p, p + "-wal", p + "-shm", p + "-journal"):
        try:
            if os.path.isfile(f) and (os.stat(f).st_mode & 0o077):
                os.chmod(f, 0o600)
        except OSError:
            pass


class AnnotationStore:
    """The event log of one dataset's annotations.

    >>> store = AnnotationStore(":memory:")
    >>> _ = store.record("u1", "ana", "label", labels=["stop", "causal"])
    >>> store.current()["u1"]["ana"].labels
    ('stop', 'causal')
    """

    def __init__(self, path: str | Path, *, dataset: str | None = None) -> None:
        self.path = str(path)
        if self.path != ":memory:":
            try:
                Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise StoreError(f"annotation database {self.path}: cannot create its folder ({e})") from None
        self._lock = (
            threading.RLock()
        )  # one connection shared by server threads; SQLite serialises writers across processes
        self._seen_seq = 0
        self._item_events: dict[str, list[Event]] = {}
        self._undone: set[int] = set()
        self._cur: dict[str, dict[str, ItemLabel]] = {}
        self._tr: dict[str, tuple[str, int]] = {}
        self._adj: dict[str, tuple[tuple[str, ...], str]] = {}
        self._adj_events: dict[str, tuple[Event, ...]] = {}
        try:
            self._open(dataset)
        except (
            sqlite3.DatabaseError,
            StoreError,
        ) as e:  # garbage, a folder, no permission: name the file and the problem
            conn = getattr(self, "_conn", None)
            if conn is not None:
                conn.close()
            if isinstance(e, StoreError):
                raise
            what = "is not an SQLite database" if "not a database" in str(e) else "cannot open it as an SQLite database"
            raise StoreError(
                f"annotation database {self.path}: {what} ({e}); pass --db a file written by `nli annotate`, "
                "or a new path"
            ) from None

    def _open(self, dataset: str | None) -> None:
        if self.path != ":memory:":
            private_db_files(self.path)
        self._conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
        self._conn.row_factory = sqlite3.Row
        with self._lock:
            if self.path != ":memory:":
                mode = self._conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
                if str(mode).lower() != "wal":
                    raise StoreError(f"{self.path}: could not switch SQLite to WAL mode (got {mode!r})")
                private_db_files(self.path)  # the -wal / -shm files SQLite just made
            self._conn.execute("PRAGMA synchronous=FULL")  # a committed click survives power loss too
            self._conn.execute("PRAGMA busy_timeout=30000")
            self._conn.execute("PRAGMA foreign_keys=ON")
            self._conn.executescript(_SCHEMA)
            row = self._conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row is None:
                self._conn.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
            elif int(row[0]) == 1:
                self._migrate_1_to_2()
            elif int(row[0]) != SCHEMA_VERSION:
                raise StoreError(
                    f"{self.path}: annotation database schema {row[0]}, this version reads {SCHEMA_VERSION}"
                )
            if dataset:
                self._conn.execute("INSERT OR IGNORE INTO meta VALUES ('dataset', ?)", (dataset,))

    def _migrate_1_to_2(self) -> None:
        """A database from before roles gains the two adjudication columns (its events stay as they were: their
        role is unknown, see :func:`annotation.gold.adjudication_states`). One transaction, so two processes
        opening it at once migrate it once."""
        self._conn.execute("BEGIN IMMEDIATE")
        try:
            cols = {r[1] for r in self._conn.execute("PRAGMA table_info(events)")}
            for col in ("review", "role"):
                if col not in cols:
                    self._conn.execute(f"ALTER TABLE events ADD COLUMN {col} TEXT")
            self._conn.execute("UPDATE meta SET value=? WHERE key='schema_version'", (str(SCHEMA_VERSION),))
            self._conn.execute("COMMIT")
        except BaseException:
            self._conn.execute("ROLLBACK")
            raise

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    def __enter__(self) -> "AnnotationStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- writing -------------------------------------------------------------------------------
    def record(
        self,
        item_id: str,
        annotator: str,
        action: str,
        *,
        labels: Iterable[str] | None = None,
        transcript: str | None = None,
        transcript_version: int = 0,
        suggestion: Iterable[str] | None = None,
        suggestion_confidence: float | None = None,
        model: str | None = None,
        note: str | None = None,
        source: str = "web",
        event_id: str | None = None,
        created_at: str | None = None,
        review: str | None = None,
        role: str | None = None,
    ) -> Event:
        """Append one event and commit it before returning. The same ``event_id`` twice with the same request is
        stored once (a retry); with a different request it is an :class:`EventConflictError`."""
        annotator = check_annotator(annotator)
        if action not in ACTIONS or action == "undo":
            raise StoreError(
                f"unknown action {action!r}; use one of label, skip, edit_transcript, adjudicate (undo: .undo())"
            )
        if action in ("label", "adjudicate") and labels is None:
            raise StoreError(f"action {action!r} needs labels (an empty list clears the label)")
        if action == "edit_transcript" and (transcript is None or not transcript.strip()):
            raise StoreError("edit_transcript needs a non-empty transcript")
        if (review is not None or role is not None) and action != "adjudicate":
            raise StoreError(f"review and role are recorded with adjudications only, not with {action!r}")
        if review is not None and review not in REVIEWS:
            raise StoreError(f"unknown review {review!r}; use one of {', '.join(REVIEWS)}")
        return self._insert(
            event_id=event_id or uuid.uuid4().hex,
            item_id=str(item_id),
            annotator=annotator,
            action=action,
            labels=json.dumps(list(labels)) if labels is not None else None,
            transcript=transcript,
            transcript_version=int(transcript_version),
            suggestion=json.dumps(list(suggestion)) if suggestion is not None else None,
            suggestion_confidence=None if suggestion_confidence is None else float(suggestion_confidence),
            model=model,
            note=note or None,
            undoes=None,
            source=source,
            created_at=created_at or _now(),
            review=review,
            role=role,
        )

    def undo(
        self, annotator: str, *, scope: str = "annotate", event_id: str | None = None, source: str = "web"
    ) -> Event | None:
        """Cancel ``annotator``'s latest effective event in ``scope``; ``None`` when there is nothing to undo."""
        annotator = check_annotator(annotator)
        if scope not in UNDO_SCOPES:
            raise StoreError(f"unknown undo scope {scope!r}; use one of {sorted(UNDO_SCOPES)}")
        actions = UNDO_SCOPES[scope]
        with self._lock:
            if event_id:
                existing = self._by_event_id(event_id)
                if existing is not None:
                    if (
                        existing.action != "undo"
                        or existing.annotator != annotator
                        or self._undone_action(existing) not in actions
                    ):
                        raise self._conflict(existing, f"an undo by {annotator} (scope {scope})")
                    return existing
            self._conn.execute("BEGIN IMMEDIATE")  # find-and-cancel is atomic across processes
            try:
                q = (
                    f"SELECT seq, item_id FROM events WHERE annotator=? AND action IN ({','.join('?' * len(actions))}) "
                    "AND seq NOT IN (SELECT undoes FROM events WHERE undoes IS NOT NULL) ORDER BY seq DESC LIMIT 1"
                )
                row = self._conn.execute(q, (annotator, *actions)).fetchone()
                if row is None:
                    self._conn.execute("ROLLBACK")
                    return None
                cur = self._conn.execute(
                    "INSERT INTO events (event_id, item_id, annotator, action, undoes, source, created_at) VALUES (?,?,?,?,?,?,?)",
                    (event_id or uuid.uuid4().hex, row["item_id"], annotator, "undo", row["seq"], source, _now()),
                )
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            return self._by_seq(cur.lastrowid)

    def _undone_action(self, undo: Event) -> str | None:
        row = self._conn.execute("SELECT action FROM events WHERE seq=?", (undo.undoes,)).fetchone()
        return None if row is None else row[0]

    @staticmethod
    def _conflict(existing: Event, wanted: str) -> EventConflictError:
        return EventConflictError(
            f"event_id {existing.event_id!r} is already stored for another event ({existing.action} of item {existing.item_id} "
            f"by {existing.annotator}), not {wanted}: a retry must repeat the same request; a new action needs a new event_id"
        )

    def _insert(self, **cols: Any) -> Event:
        with self._lock:
            existing = self._by_event_id(cols["event_id"])
            if existing is not None:
                mine = {k: cols[k] for k in _CLIENT_FIELDS}
                stored = {k: getattr(existing, k) for k in _CLIENT_FIELDS}
                stored["labels"] = None if existing.labels is None else json.dumps(list(existing.labels))
                if mine != stored:
                    raise self._conflict(
                        existing, f"this {cols['action']} of item {cols['item_id']} by {cols['annotator']}"
                    )
                return existing
            names = ",".join(cols)
            try:
                cur = self._conn.execute(
                    f"INSERT INTO events ({names}) VALUES ({','.join('?' * len(cols))})", tuple(cols.values())
                )
            except sqlite3.IntegrityError:  # another process stored this event_id in between: compare with that one
                if self._by_event_id(cols["event_id"]) is None:
                    raise
                return self._insert(**cols)
            return self._by_seq(cur.lastrowid)

    # --- reading -------------------------------------------------------------------------------
    @staticmethod
    def _event(row: sqlite3.Row) -> Event:
        return Event(
            seq=row["seq"],
            event_id=row["event_id"],
            item_id=row["item_id"],
            annotator=row["annotator"],
            action=row["action"],
            labels=_loads_labels(row["labels"]),
            transcript=row["transcript"],
            transcript_version=row["transcript_version"],
            suggestion=_loads_labels(row["suggestion"]),
            suggestion_confidence=row["suggestion_confidence"],
            model=row["model"],
            note=row["note"],
            undoes=row["undoes"],
            source=row["source"],
            created_at=row["created_at"],
            review=row["review"],
            role=row["role"],
        )

    def _by_seq(self, seq: int) -> Event:
        return self._event(self._conn.execute("SELECT * FROM events WHERE seq=?", (seq,)).fetchone())

    def _by_event_id(self, event_id: str) -> Event | None:
        row = self._conn.execute("SELECT * FROM events WHERE event_id=?", (event_id,)).fetchone()
        return None if row is None else self._event(row)

    def events(self, *, annotator: str | None = None, item_id: str | None = None) -> list[Event]:
        """The raw log in commit order, optionally filtered."""
        q, args = "SELECT * FROM events", []
        conds = []
        if annotator is not None:
            conds.append("annotator=?")
            args.append(annotator)
        if item_id is not None:
            conds.append("item_id=?")
            args.append(item_id)
        if conds:
            q += " WHERE " + " AND ".join(conds)
        with self._lock:
            return [self._event(r) for r in self._conn.execute(q + " ORDER BY seq", args)]

    # Derived state is cached per item and brought up to date incrementally: the log is append-only
    # and SQLite commits writers one at a time, so "every seq above the last one seen" is exactly
    # what other connections (threads or processes) added since.
    def _sync(self) -> None:
        with self._lock:
            rows = self._conn.execute("SELECT * FROM events WHERE seq > ? ORDER BY seq", (self._seen_seq,)).fetchall()
            dirty: set[str] = set()
            for r in rows:
                e = self._event(r)
                self._seen_seq = e.seq
                self._item_events.setdefault(e.item_id, []).append(e)
                if e.action == "undo" and e.undoes is not None:
                    self._undone.add(e.undoes)
                dirty.add(e.item_id)
            for item_id in dirty:
                self._derive_item(item_id)

    def _derive_item(self, item_id: str) -> None:
        per: dict[str, ItemLabel] = {}
        transcript: tuple[str, int] | None = None
        adjudication: tuple[tuple[str, ...], str] | None = None
        adj_events: list[Event] = []
        for e in self._item_events.get(item_id, ()):
            if e.action == "undo" or e.seq in self._undone:
                continue
            if e.action == "label" and not e.labels:
                per.pop(e.annotator, None)  # every toggle switched off: the item is unlabeled again
            elif e.action in ("label", "skip"):
                per[e.annotator] = ItemLabel(
                    status="labeled" if e.action == "label" else "skipped",
                    labels=tuple(e.labels or ()),
                    note=e.note or "",
                    seq=e.seq,
                    suggestion=e.suggestion,
                    suggestion_confidence=e.suggestion_confidence,
                    transcript_version=e.transcript_version,
                    created_at=e.created_at,
                )
            elif e.action == "edit_transcript" and e.transcript is not None:
                transcript = (e.transcript, e.seq)
            elif e.action == "adjudicate":
                adjudication = (tuple(e.labels), e.annotator) if e.labels else None
                adj_events.append(e)
        for cache, value in (
            (self._cur, per or None),
            (self._tr, transcript),
            (self._adj, adjudication),
            (self._adj_events, tuple(adj_events) or None),
        ):
            if value is None:
                cache.pop(item_id, None)
            else:
                cache[item_id] = value

    def current(self) -> dict[str, dict[str, ItemLabel]]:
        """``{item_id: {annotator: ItemLabel}}``: each annotator's latest effective label or skip.

        A label event with no labels (every toggle switched off) clears the item for that annotator.
        """
        self._sync()
        with self._lock:
            return {k: dict(v) for k, v in self._cur.items()}

    def transcripts(self) -> dict[str, tuple[str, int]]:
        """``{item_id: (text, version)}`` for items whose transcript was corrected (version = edit seq)."""
        self._sync()
        with self._lock:
            return dict(self._tr)

    def adjudications(self) -> dict[str, tuple[tuple[str, ...], str]]:
        """``{item_id: (labels, adjudicator)}``: the latest effective adjudication event, whether or not it is valid;
        the gold label is :func:`annotation.gold.gold_labels`, which applies the adjudication rules."""
        self._sync()
        with self._lock:
            return dict(self._adj)

    def adjudication_events(self) -> dict[str, tuple[Event, ...]]:
        """``{item_id: (adjudicate events not undone, in log order)}``: what the gold rules judge."""
        self._sync()
        with self._lock:
            return dict(self._adj_events)

    def has_accounts(self) -> bool:
        """Whether this database holds team-mode accounts (the ``users`` table of :mod:`annotation.users`): an
        adjudication made before roles is then nobody's known adjudicator."""
        with self._lock:
            try:
                return self._conn.execute("SELECT 1 FROM users LIMIT 1").fetchone() is not None
            except sqlite3.OperationalError:  # no users table: never a team database
                return False

    def annotators(self) -> list[str]:
        """Annotators with a current label or skip, in order of their earliest one."""
        first: dict[str, int] = {}
        for per in self.current().values():
            for a, lab in per.items():
                first[a] = min(first.get(a, lab.seq), lab.seq)
        return sorted(first, key=first.__getitem__)

    def has_event(self, event_id: str) -> bool:
        with self._lock:
            return self._by_event_id(event_id) is not None

    # --- model suggestions (a cache, not part of the log: the log records what was shown) --------
    def put_suggestions(self, rows: Iterable[tuple[str, str, Suggestion]]) -> None:
        with self._lock:
            self._conn.execute("BEGIN")
            try:
                self._conn.executemany(
                    "INSERT OR REPLACE INTO suggestions VALUES (?,?,?,?,?,?)",
                    [(i, t, s.model, s.label, json.dumps(list(s.labels)), s.confidence) for i, t, s in rows],
                )
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise

    def get_suggestions(self, model: str) -> dict[tuple[str, str], Suggestion]:
        with self._lock:
            rows = self._conn.execute("SELECT * FROM suggestions WHERE model=?", (model,)).fetchall()
        return {
            (r["item_id"], r["text"]): Suggestion(
                r["label"], tuple(json.loads(r["labels"])), r["confidence"], r["model"]
            )
            for r in rows
        }

    def integrity_ok(self) -> bool:
        with self._lock:
            return self._conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
