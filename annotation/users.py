"""Team mode's annotator accounts: one secret token per annotator, kept hashed in the annotation database.

``nli annotate users add DATASET NAME`` creates a token and prints it once. A token looks like
``nli_<key id: 12 hex>_<secret: 43 url-safe chars, 256 random bits>``; the ``users`` table keeps the key id,
a random 16-byte salt and ``sha256(salt + token)``, never the token. With 256 random bits a fast salted hash is
the right tool (as for API tokens): there is nothing to brute-force, and every request can be checked against the
database, so removing an annotator locks them out at once. The table lives in the annotation database (the
same SQLite file as the event log, ``DATASET/annotations/annotations.sqlite`` by default) and, unlike the event
log, rows are deleted on ``users remove``.

The browser keeps no token: ``POST /api/login`` puts it in an ``HttpOnly; SameSite=Strict`` cookie, and a write
with that cookie must also carry ``X-CSRF-Token`` (:func:`csrf_for`, derived from the token, returned by the
login) — a page on another origin can make the browser send the cookie but can neither read nor send the header.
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
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from annotation.store import StoreError, check_annotator, private_db_files

CSRF_HEADER = "X-CSRF-Token"
_TOKEN_RE = re.compile(r"^nli_([0-9a-f]{12})_([A-Za-z0-9_-]{40,100})$")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS users (
    name TEXT PRIMARY KEY,
    key_id TEXT NOT NULL UNIQUE,        -- public part of the token, to find the row
    salt TEXT NOT NULL,                 -- hex, 16 random bytes
    token_sha256 TEXT NOT NULL,         -- hex sha256(salt || token)
    created_at TEXT NOT NULL
);
"""


class UserError(ValueError):
    """A users command that cannot be done (duplicate name, bad name, unreadable database); says why."""


def _hash(salt_hex: str, token: str) -> str:
    return hashlib.sha256(bytes.fromhex(salt_hex) + token.encode("utf-8")).hexdigest()


def csrf_for(token: str) -> str:
    """The CSRF value that goes with a token: derived (HMAC), so a restart keeps it, and it reveals nothing of the token."""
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

    def add(self, name: str, *, replace: bool = False) -> str:
        """Create ``name``'s token and return it (the only time it is seen). ``replace``: a new token, the old one stops working."""
        try:
            name = check_annotator(name)
        except StoreError as e:
            raise UserError(str(e)) from None
        key_id = secrets.token_hex(6)
        token = f"nli_{key_id}_{secrets.token_urlsafe(32)}"
        salt = secrets.token_hex(16)
        now = datetime.now(timezone.utc).isoformat(timespec="seconds")
        with self._lock:
            if not replace and self._conn.execute("SELECT 1 FROM users WHERE name=?", (name,)).fetchone():
                raise UserError(f"annotator {name!r} already has a token; pass --replace for a new one (the old one stops working), "
                                "or `nli annotate users remove` it")
            self._conn.execute("INSERT OR REPLACE INTO users VALUES (?,?,?,?,?)", (name, key_id, salt, _hash(salt, token), now))
        return token

    def remove(self, name: str) -> bool:
        with self._lock:
            return self._conn.execute("DELETE FROM users WHERE name=?", (name.strip(),)).rowcount > 0

    def list(self) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._conn.execute("SELECT name, key_id, created_at FROM users ORDER BY name").fetchall()
        return [{"name": n, "key_id": k, "created_at": c} for n, k, c in rows]

    def __len__(self) -> int:
        with self._lock:
            return int(self._conn.execute("SELECT count(*) FROM users").fetchone()[0])

    def verify(self, token: str | None) -> str | None:
        """The annotator whose token this is, or ``None`` (malformed, unknown, or removed)."""
        m = _TOKEN_RE.match(token or "")
        if not m:
            return None
        with self._lock:
            row = self._conn.execute("SELECT name, salt, token_sha256 FROM users WHERE key_id=?", (m.group(1),)).fetchone()
        if row is None:
            return None
        name, salt, digest = row
        return name if hmac.compare_digest(_hash(salt, token), digest) else None
