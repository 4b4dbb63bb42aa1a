"""Sessions and manifests: what ``nli transcribe`` takes in.

A session is the coach's audio, optionally the driving video it was recorded against, and
metadata. A manifest is a JSON file listing sessions; relative paths are relative to it:

.. code-block:: json

    {"version": 1,
     "sessions": [{"session_id": "p01-trained", "audio": "p01.wav", "video": "trained.mp4",
                   "participant_id": "p01", "training_level": "trained", "offset_s": null}]}

``audio`` may be omitted when the video carries the coach's audio track. ``offset_s`` is the audio-clock
time at which the video starts (``null``: detect the sync tone). A bare audio/video file, or a JSON
file holding one session object, is a session too. Errors name the manifest, the session and the field.

A manifest's top level holds ``version`` (:data:`MANIFEST_VERSION`; optional), ``sessions`` and an optional
``notes`` string; any other key, or another version, is refused (a typo such as ``"sesions"`` must not
pass silently). :meth:`Manifest.load_lenient` (what ``nli transcribe`` uses) isolates a session with a bad
field -- a missing file, an unknown ``training_level``, a non-finite ``offset_s`` -- as an error for that
session alone; structural errors (bad JSON, top-level keys, version, duplicated ids) fail the manifest.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path

from nli_taxonomy.atomic import atomic_write_json

TRAINING_LEVELS = ("non_trained", "mid_trained", "trained", "autopilot")
"""The paper's four agent levels the coach watched (Section 3: non-trained, mid-trained, trained, autopilot)."""

AUDIO_SUFFIXES = {".wav", ".flac", ".mp3", ".ogg", ".oga", ".opus", ".m4a", ".aac", ".wma", ".webm"}
VIDEO_SUFFIXES = {".mp4", ".mkv", ".mov", ".avi", ".webm", ".m4v"}
_SESSION_KEYS = {"session_id", "audio", "video", "participant_id", "training_level", "offset_s", "gold", "notes"}
MANIFEST_VERSION = 1
"""The manifest format this code reads and writes."""
_MANIFEST_KEYS = ("notes", "sessions", "version")
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


class SessionError(ValueError):
    """A manifest or session is invalid; the message names the file, the session and the field."""


def is_session_id(sid: object) -> bool:
    """True for a safe session id: it names the folder ``OUT/sessions/<id>``, so ``.``, ``..``, ``a/b``, a
    leading dot (a hidden name the pipeline uses for its temporary folders) and anything else are refused."""
    return isinstance(sid, str) and bool(_ID_RE.match(sid))


@dataclass(frozen=True)
class Session:
    """One coaching session. Paths are absolute after loading."""

    session_id: str
    audio_path: Path
    video_path: Path | None = None
    participant_id: str = ""
    training_level: str = ""
    offset_s: float | None = None
    gold_path: Path | None = None

    def __post_init__(self) -> None:  # every way in (manifest, bare file, API, Ray) meets this check
        if not is_session_id(self.session_id):
            raise SessionError(
                f"session id {self.session_id!r}: letters, digits, '_', '-', '.' (starting with a "
                "letter or digit, max 128); it names the session's folder"
            )

    def as_json(self) -> dict:
        d = asdict(self)
        for k in ("audio_path", "video_path", "gold_path"):
            d[k] = str(d[k]) if d[k] is not None else None
        return d


def _field_error(where: str, sid: str, field: str, problem: str) -> SessionError:
    return SessionError(f"{where}: session {sid!r}: field {field!r}: {problem}")


def session_from_dict(d: dict, base: Path, where: str, index: int = 0, check_files: bool = True) -> Session:
    """Validate one session object (paths relative to ``base``)."""
    if not isinstance(d, dict):
        raise SessionError(f"{where}: session #{index}: expected an object, got {type(d).__name__}")
    sid = d.get("session_id")
    label = sid if isinstance(sid, str) else f"#{index}"
    unknown = set(d) - _SESSION_KEYS
    if unknown:
        raise _field_error(
            where, label, sorted(unknown)[0], f"unknown field (known: {', '.join(sorted(_SESSION_KEYS))})"
        )
    if not isinstance(sid, str) or not _ID_RE.match(sid):
        raise _field_error(
            where, label, "session_id", f"required; letters, digits, '_', '-', '.' (max 128), got {sid!r}"
        )

    def path_field(name: str, required: bool) -> Path | None:
        v = d.get(name)
        if v in (None, ""):
            if required:
                raise _field_error(where, sid, name, "required")
            return None
        if not isinstance(v, str):
            raise _field_error(where, sid, name, f"expected a path string, got {type(v).__name__}")
        p = Path(v).expanduser()
        p = p if p.is_absolute() else (base / p)
        if check_files and not p.is_file():
            raise _field_error(where, sid, name, f"file not found: {p}")
        return p.resolve() if p.exists() else p

    video = path_field("video", required=False)
    audio = path_field("audio", required=video is None) or video
    gold = path_field("gold", required=False)
    level = d.get("training_level", "") or ""
    if level not in ("",) + TRAINING_LEVELS:
        raise _field_error(where, sid, "training_level", f"{level!r} is not one of {', '.join(TRAINING_LEVELS)}")
    off = d.get("offset_s")
    if off is not None and (isinstance(off, bool) or not isinstance(off, (int, float)) or not math.isfinite(off)):
        raise _field_error(where, sid, "offset_s", f"expected seconds (a finite number) or null, got {off!r}")
    pid = d.get("participant_id", "") or ""
    if not isinstance(pid, str):
        raise _field_error(where, sid, "participant_id", f"expected a string, got {pid!r}")
    return Session(sid, audio, video, pid, level, float(off) if off is not None else None, gold)


@dataclass(frozen=True)
class Manifest:
    """A batch of sessions, with the file it came from."""

    sessions: tuple[Session, ...]
    path: Path | None = None

    @classmethod
    def load(cls, path: str | Path, *, check_files: bool = True) -> "Manifest":
        """Load a manifest JSON, a single-session JSON, or a bare audio/video file."""
        p = Path(path).expanduser()
        if not p.exists():
            raise SessionError(f"{p}: not found")
        if p.suffix.lower() != ".json":
            suffix = p.suffix.lower()
            if suffix not in AUDIO_SUFFIXES | VIDEO_SUFFIXES:
                raise SessionError(
                    f"{p}: expected a manifest .json or an audio/video file, got {suffix or 'no suffix'}"
                )
            sid = re.sub(r"[^A-Za-z0-9_.-]", "_", p.stem).lstrip("._-")
            if not is_session_id(sid):
                raise SessionError(
                    f"{p}: the file name gives no usable session id ({p.stem!r}: it needs a letter or digit, "
                    "at most 128 characters): rename the file, or list it in a manifest .json with a session_id"
                )
            is_video = suffix in VIDEO_SUFFIXES and suffix != ".webm"
            return cls((Session(sid, p.resolve(), p.resolve() if is_video else None),), p)
        items = _read_items(p)
        sessions = [session_from_dict(d, p.parent, str(p), i, check_files) for i, d in enumerate(items)]
        _check_unique(p, [s.session_id for s in sessions])
        return cls(tuple(sessions), p)

    @classmethod
    def load_lenient(cls, path: str | Path) -> tuple["Manifest", list[tuple[str, str]]]:
        """Like :meth:`load`, but a session with a bad field (a missing file, an unknown training level, a
        bad offset...) is returned as an error instead of failing the batch:
        ``(manifest of the good sessions, [(session_id, message), ...])``. Structural errors (bad JSON,
        unknown top-level keys, an unsupported version, duplicated session ids) still fail up front."""
        p = Path(path).expanduser()
        if p.suffix.lower() != ".json":
            return cls.load(p), []
        if not p.exists():
            raise SessionError(f"{p}: not found")
        items = _read_items(p)
        _check_unique(
            p, [d.get("session_id") for d in items if isinstance(d, dict) and isinstance(d.get("session_id"), str)]
        )
        good, bad = [], []
        for i, d in enumerate(items):
            try:
                good.append(session_from_dict(d, p.parent, str(p), i, check_files=True))
            except SessionError as e:
                sid = d.get("session_id") if isinstance(d, dict) else None
                bad.append((sid if isinstance(sid, str) and sid else f"#{i}", str(e)))
        return cls(tuple(good), p), bad


def _read_items(p: Path) -> list:
    """The session objects of manifest ``p`` (a manifest or a single-session object), structure checked."""
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SessionError(f"{p}: not valid JSON ({e})") from e
    if isinstance(data, dict) and ("sessions" in data or "version" in data):
        unknown = sorted(set(data) - set(_MANIFEST_KEYS))
        if unknown:
            raise SessionError(
                f"{p}: unknown top-level key {unknown[0]!r} (supported keys: "
                f"{', '.join(_MANIFEST_KEYS)}; manifest version {MANIFEST_VERSION})"
            )
        v = data.get("version", MANIFEST_VERSION)
        if type(v) is not int or v != MANIFEST_VERSION:
            raise SessionError(f"{p}: 'version' {v!r} is not supported (supported: {MANIFEST_VERSION})")
        if not isinstance(data.get("notes", ""), str):
            raise SessionError(f"{p}: 'notes' must be a string")
        items = data.get("sessions")
        if not isinstance(items, list) or not items:
            raise SessionError(f"{p}: field 'sessions' must be a non-empty list")
        return items
    if isinstance(data, dict) and ("audio" in data or "video" in data):
        return [data]
    raise SessionError(f"{p}: expected {{'sessions': [...]}} or one session object with 'audio'/'video'")


def _check_unique(p: Path, ids: list[str]) -> None:
    seen: set[str] = set()
    for sid in ids:
        if sid in seen:
            raise _field_error(str(p), sid, "session_id", "duplicated in the manifest")
        seen.add(sid)


def write_manifest(path: str | Path, sessions: list[dict]) -> Path:
    """Write a manifest atomically (paths in ``sessions`` should be relative to ``path``'s folder)."""
    return atomic_write_json(path, {"version": MANIFEST_VERSION, "sessions": sessions})
