"""Team mode's annotator accounts: one secret token per annotator, kept hashed in the annotation database.

``nli annotate users add DATASET NAME`` creates a token and prints it once. A token looks like
``nli_<key id: 12 hex>_<secret: 43 url-safe chars, 256 random bits>``; the ``users`` table keeps the key id,
a random 16-byte salt and ``sha256(salt + token)``, never the token. With 256 random bits a fast salted hash is
the right tool (as for API tokens): there is nothing to brute-force, and every request can be checked against the
database, so removing an annotator locks them out at once. The table lives in the annotation database (the
same SQLite file as the event log, ``DATASET/annotations/annotations.sqlite`` by default) and, unlike the event
log, rows are deleted on ``users remove``.

Each account has a role (``--role``): ``annotator`` (the default, and what every account made before roles is)
labels; ``adjudicator`` also decides gold (:mod:`annotation.gold` says when an adjudication counts).

The browser keeps no token: ``POST /api/login`` checks it and opens a server-side session: a random session id
(256 bits) goes in an ``HttpOnly; SameSite=Strict`` cookie, the ``sessions`` table keeps only its sha256 and an
expiry (:data:`SESSION_TTL_S`), and ``POST /api/logout`` deletes the row, so the old cookie stops working at once
(as do a removed annotator's and a replaced token's sessions). A write with that cookie must also carry
``X-CSRF-Token`` (:func:`csrf_for`, derived from the session id, returned by the login) — a page on another
origin can make the browser send the cookie but can neither read nor send the header.
Scripts send ``Authorization: Bearer TOKEN`` instead (a header no foreign page can add without a CORS preflight,
which this server never grants).
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import sqlite3
import threading
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from annotation.store import StoreError, check_annotator, private_db_files

CSRF_HEADER = "X-CSRF-Token"
ROLES = ("annotator", "adjudicator")
SESSION_TTL_S = 12 * 3600  # a working day: then the annotator pastes their token again
_TOKEN_RE = re.compile(r"^nli_([0-9a-f]{12})_([A-Za-z0-9_-]{40,100})$")
_SID_RE = re.compile(r"^nls_[A-Za-z0-9_-]{40,100}$")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS users (
    name TEXT PRIMARY KEY,
    key_id TEXT NOT NULL UNIQUE,        -- public part of the token, to find the row
    salt TEXT NOT NULL,                 -- hex, 16 random bytes
    token_sha256 TEXT NOT NULL,         -- hex sha256(salt || token)
    created_at TEXT NOT NULL,
    role TEXT NOT NULL DEFAULT 'annotator' CHECK (role IN ('annotator', 'adjudicator'))
);
CREATE TABLE IF NOT EXISTS sessions (
    sid_sha256 TEXT PRIMARY KEY,        -- hex sha256 of the session id in the login cookie (never the id itself)
    name TEXT NOT NULL,
    created_at TEXT NOT NULL,
    expires_at REAL NOT NULL            -- unix time
);
"""


@dataclass(frozen=True)
class Account:
    """Who a token or a session id belongs to, and what they may do."""

    name: str
    role: str


class UserError(ValueError):
    """A users command that cannot be done (duplicate name, bad name, unreadable database); says why."""


def _hash(salt_hex: str, token: str) -> str:
    return hashlib.sha256(bytes.fromhex(salt_hex) + token.encode("utf-8")).hexdigest()


def _sid_hash(sid: str) -> str:
    return hashlib.sha256(sid.encode("utf-8")).hexdigest()


def check_role(role: str) -> str:
    """``role`` if it is one of :data:`ROLES`, else a :class:`UserError` naming it and the choices."""
    if role not in ROLES:
        raise UserError(f"unknown role {role!r}: use annotator (labels items) or adjudicator (also decides gold)")
    return role


def csrf_for(token: str) -> str:
    """The CSRF value that goes with a session id (or a token): derived (HMAC), so a restart keeps it, and it reveals
    nothing of the secret."""
    return hmac.new(token.encode("utf-8"), b"nli-annotate csrf v1", hashlib.sha256).hexdigest()


class UserStore:
    """Annotator tokens in the ``users`` table of an annotation database."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        self._lock = threading.Lock()
        try:
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            private_db_files(self.path)  # the token hashes: 0600, as the event log
            self._conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None, check_same_thread=False)
            self._conn.execute("PRAGMA busy_timeout=30000")
            self._conn.executescript(_SCHEMA)
            cols = {r[1] for r in self._conn.execute("PRAGMA table_info(users)")}
            if "role" not in cols:  # an accounts table from before roles: everyone stays an annotator
                try:
                    self._conn.execute(
                        "ALTER TABLE users ADD COLUMN role TEXT NOT NULL DEFAULT 'annotator' "
                        "CHECK (role IN ('annotator', 'adjudicator'))"
                    )
                except sqlite3.OperationalError as e:  # another process added it just now
                    if "duplicate column" not in str(e):
                        raise
            private_db_files(self.path)
        except (OSError, sqlite3.DatabaseError) as e:
            raise UserError(f"annotation database {self.path}: cannot keep annotator tokens there ({e})") from None

    @staticmethod
    def count_in(path: str | Path) -> int:
        """How many annotators have a token in the database at ``path``, creating nothing (0 if none or no file)."""
        p = Path(path)
        if not p.is_file():
            return 0
        try:
            conn = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro", uri=True, timeout=30.0)
            try:
                return int(conn.execute("SELECT count(*) FROM users").fetchone()[0])
            finally:
                conn.close()
        except sqlite3.DatabaseError:  # no users table yet, or not a database (the store says so when it opens it)
            return 0

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    @staticmethod
    def local_role(path: str | Path, name: str) -> str | None:
        """The role ``name`` acts in without a login (the terminal, a single-user server) on the database at ``path``:
        ``single-user`` when it has no accounts (its owner decides), else the account's role (None: no such account)."""
        p = Path(path)
        if UserStore.count_in(p) == 0:
            return "single-user"
        conn = sqlite3.connect(f"{p.resolve().as_uri()}?mode=ro", uri=True, timeout=30.0)
        try:
            cols = {r[1] for r in conn.execute("PRAGMA table_info(users)")}
            sql = (
                "SELECT role FROM users WHERE name=?"
                if "role" in cols
                else "SELECT 'annotator' FROM users WHERE name=?"
            )
            row = conn.execute(sql, (name.strip(),)).fetchone()
        finally:
            conn.close()
        return None if row is None else row[0]

    def add(self, name: str, *, replace: bool = False, role: str = "annotator") -> str:
        """Create ``name``'s token and return it (the only time it is seen). ``replace``: a new token, the old one and
        its login sessions stop working."""
        try:
            name = check_annotator(name)
        except StoreError as e:
            raise UserError(str(e)) from None
        role = check_role(role)
        key_id = secrets.token_hex(6)
        token = f"nli_{key_id}_{secrets.token_urlsafe(32)}"
        salt = secrets.token_hex(16)
        now = datetime.now(timezone.utc).isoformat(timespec="seconds")
        with self._lock:
            if not replace and self._conn.execute("SELECT 1 FROM users WHERE name=?", (name,)).fetchone():
                raise UserError(
                    f"annotator {name!r} already has a token; pass --replace for a new one (the old one stops working), "
                    "or `nli annotate users remove` it"
                )
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                self._conn.execute(
                    "INSERT OR REPLACE INTO users (name, key_id, salt, token_sha256, created_at, role) "
                    "VALUES (?,?,?,?,?,?)",
                    (name, key_id, salt, _hash(salt, token), now, role),
                )
                self._conn.execute("DELETE FROM sessions WHERE name=?", (name,))
                self._conn.execute("COMMIT")
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
        return token

    def remove(self, name: str) -> bool:
        """Remove ``name``'s account and end their login sessions (their labels stay in the log)."""
        with self._lock:
            self._conn.execute("DELETE FROM sessions WHERE name=?", (name.strip(),))
            return self._conn.execute("DELETE FROM users WHERE name=?", (name.strip(),)).rowcount > 0

    def list(self) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._conn.execute("SELECT name, key_id, created_at, role FROM users ORDER BY name").fetchall()
        return [{"name": n, "key_id": k, "created_at": c, "role": r} for n, k, c, r in rows]

    def role(self, name: str) -> str | None:
        """``name``'s role, or None when there is no such account."""
        with self._lock:
            row = self._conn.execute("SELECT role FROM users WHERE name=?", (name.strip(),)).fetchone()
        return None if row is None else row[0]

    def owner_of(self, token: str | None) -> str | None:
        """The account a token's key id names, whether or not its secret is right (to count failed logins per user)."""
        m = _TOKEN_RE.match(token or "")
        if not m:
            return None
        with self._lock:
            row = self._conn.execute("SELECT name FROM users WHERE key_id=?", (m.group(1),)).fetchone()
        return None if row is None else row[0]

    # --- login sessions ------------------------------------------------------------------------------------
    def open_session(self, name: str, ttl_s: float = SESSION_TTL_S) -> str:
        """A new login session for ``name``: returns the session id for the cookie (only its hash is stored)."""
        sid = "nls_" + secrets.token_urlsafe(32)
        now = time.time()
        with self._lock:
            self._conn.execute("DELETE FROM sessions WHERE expires_at <= ?", (now,))  # expired ones: no longer needed
            self._conn.execute(
                "INSERT INTO sessions VALUES (?,?,?,?)",
                (_sid_hash(sid), name, datetime.now(timezone.utc).isoformat(timespec="seconds"), now + ttl_s),
            )
        return sid

    def session(self, sid: str | None) -> Account | None:
        """The account a login session belongs to, or None (malformed, logged out, expired, or the account is gone)."""
        if not _SID_RE.match(sid or ""):
            return None
        with self._lock:
            row = self._conn.execute(
                "SELECT u.name, u.role FROM sessions s JOIN users u ON u.name = s.name WHERE s.sid_sha256=? AND s.expires_at > ?",
                (_sid_hash(sid), time.time()),
            ).fetchone()
        return None if row is None else Account(row[0], row[1])

    def close_session(self, sid: str | None) -> bool:
        """Log out: delete the session, so its cookie no longer works anywhere. False when there was none."""
        if not _SID_RE.match(sid or ""):
            return False
        with self._lock:
            return self._conn.execute("DELETE FROM sessions WHERE sid_sha256=?", (_sid_hash(sid),)).rowcount > 0

    def __len__(self) -> int:
        with self._lock:
            return int(self._conn.execute("SELECT count(*) FROM users").fetchone()[0])

    def verify(self, token: str | None) -> str | None:
        """The annotator whose token this is, or ``None`` (malformed, unknown, or removed)."""
        acct = self.identify(token)
        return None if acct is None else acct.name

    def identify(self, token: str | None) -> Account | None:
        """The account whose token this is, with its role, or ``None`` (malformed, unknown, or removed)."""
        m = _TOKEN_RE.match(token or "")
        if not m:
            return None
        with self._lock:
            row = self._conn.execute(
                "SELECT name, salt, token_sha256, role FROM users WHERE key_id=?", (m.group(1),)
            ).fetchone()
        if row is None:
            return None
        name, salt, digest, role = row
        return Account(name, role) if hmac.compare_digest(_hash(salt, token), digest) else None
