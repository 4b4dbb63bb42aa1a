"""Atomic file writes, shared by every part: a reader (or a crash) never sees a half-written file.

Write to a unique temporary file in the target's folder, flush it to disk, then ``os.replace`` it over
the target. Unique names make concurrent writers (parallel workers, two annotators) safe.

* :func:`atomic_write_bytes` / :func:`atomic_write_text` / :func:`atomic_write_json`: the bytes are
  in hand.
* :func:`atomic_path`: a library writes the file itself (pyarrow, matplotlib, PIL, PyAV, ``wave``,
  ``csv``); it gets a temporary path with the target's suffix, so it picks the right format.
"""

from __future__ import annotations

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a unique temporary path next to ``path``; on success it replaces ``path``, on error it is removed.

    The temporary name is hidden (``.name.XXXX.tmp.suffix``) and keeps ``path``'s suffix, so writers
    that choose the format by extension do the right thing and globs like ``*.mp4`` never see it.
    Parents are created; the result is flushed to disk and has mode 0644.

    >>> import tempfile, os
    >>> target = os.path.join(tempfile.mkdtemp(), "table.csv")
    >>> with atomic_path(target) as tmp:
    ...     _ = tmp.write_text("a,b\\n")
    >>> open(target).read()
    'a,b\\n'
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=p.parent, prefix=f".{p.stem}.", suffix=f".tmp{p.suffix}")
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        with open(tmp, "rb") as f:  # the bytes reach the disk before the name does
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, p)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (parents created, mode 0644); returns the path."""
    p = Path(path)
    with atomic_path(p) as tmp:
        tmp.write_bytes(data)
    return p


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` (``\\n`` line ends) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def json_safe(o: Any) -> Any:
    """``o`` with numpy values as Python ones, dataclasses as dicts and NaN / +-Infinity as ``None``:
    what strict JSON parsers accept (Python's ``json`` would write ``NaN``, which they reject)."""
    import math
    from dataclasses import asdict, is_dataclass

    if isinstance(o, dict):
        return {k: json_safe(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_safe(v) for v in o]
    if hasattr(o, "tolist") and type(o).__module__ == "numpy":  # an array or a numpy scalar
        return json_safe(o.tolist())
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if is_dataclass(o) and not isinstance(o, type):
        return json_safe(asdict(o))
    return o


def atomic_write_json(
    path: str | os.PathLike,
    obj: Any,
    *,
    indent: int | None = 2,
    default: Callable[[Any], Any] | None = None,
    strict: bool = False,
) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically. ``strict``: through :func:`json_safe` first (no NaN in
    the file; a value it cannot make finite raises instead of being written)."""
    if strict:
        obj = json_safe(obj)
    text = json.dumps(obj, indent=indent, default=default, ensure_ascii=False, allow_nan=not strict)
    return atomic_write_text(path, text + "\n")


def atomic_write_jsonl(
    path: str | os.PathLike, rows: Iterable[Any], *, default: Callable[[Any], Any] | None = None
) -> Path:
    """Write ``rows`` to ``path`` as JSON Lines, atomically: the format :mod:`nli_taxonomy.jsonl` reads back."""
    return atomic_write_text(path, "".join(json.dumps(r, default=default, ensure_ascii=False) + "\n" for r in rows))
