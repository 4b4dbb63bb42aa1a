"""Reading JSON Lines the same way everywhere: blank lines skipped, each row located as ``file:line``.

Every part reads user JSONL (corpus splits, utterance lists, training data, label imports); a bad
line must be named by file and line number, with the exception type of the part that asked. This is
the one JSONL reader; :func:`nli_taxonomy.atomic.atomic_write_jsonl` is its writer.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Iterator


def iter_jsonl(
    path: str | Path,
    error: type[Exception] = ValueError,
    *,
    bad_json: str = "not valid JSON",
    on_bad_line: Callable[[str, str], None] | None = None,
) -> Iterator[tuple[str, dict[str, Any]]]:
    """Yield ``("file:line", object)`` for each non-blank line; raise ``error`` naming the line.

    Args:
        error: the exception type raised for a bad line (the calling part's own).
        bad_json: how the message words a line that does not parse (a part's docs and tests quote it).
        on_bad_line: instead of raising, call ``on_bad_line(where, message)`` and go on (an import
            that reports every bad row at the end).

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
                problem = f"{bad_json} ({e.msg} at column {e.colno})"
            else:
                if isinstance(obj, dict):
                    yield where, obj
                    continue
                problem = f"expected a JSON object, got {type(obj).__name__}"
            if on_bad_line is None:
                raise error(f"{where}: {problem}")
            on_bad_line(where, problem)
