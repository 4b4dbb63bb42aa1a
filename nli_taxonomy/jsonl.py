"""Reading JSON Lines the same way everywhere: blank lines skipped, each row located as ``file:line``.

Every part reads user JSONL (corpus splits, utterance lists, training data); a bad line must be named
by file and line number, with the exception type of the part that asked.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterator


def iter_jsonl(path: str | Path, error: type[Exception] = ValueError) -> Iterator[tuple[str, dict[str, Any]]]:
    """Yield ``("file:line", object)`` for each non-blank line; raise ``error`` naming the line.

    >>> import tempfile, os
    >>> p = os.path.join(tempfile.mkdtemp(), "u.jsonl"); _ = open(p, "w").write('{"text": "stop"}\\n\\n')
    >>> [obj for _, obj in iter_jsonl(p)]
    [{'text': 'stop'}]
    """
    p = Path(path)
    with p.open(encoding="utf-8") as f:
        for n, line in enumerate(f, start=1):
            if not line.strip():
                continue
            where = f"{p}:{n}"
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise error(f"{where}: not valid JSON ({e.msg} at column {e.colno})") from None
            if not isinstance(obj, dict):
                raise error(f"{where}: expected a JSON object, got {type(obj).__name__}")
            yield where, obj
