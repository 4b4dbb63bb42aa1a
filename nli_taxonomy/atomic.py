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


def atomic_write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2,
                      default: Callable[[Any], Any] | None = None) -> Path:
    """Write ``obj`` as JSON to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=indent, default=default, ensure_ascii=False) + "\n")


def atomic_write_jsonl(path: str | os.PathLike, rows: Iterable[Any], *,
                       default: Callable[[Any], Any] | None = None) -> Path:
    """Write ``rows`` to ``path`` as JSON Lines, atomically: the format :mod:`nli_taxonomy.jsonl` reads back."""
    return atomic_write_text(path, "".join(json.dumps(r, default=default, ensure_ascii=False) + "\n" for r in rows))
