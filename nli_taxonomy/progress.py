"""Progress on the terminal for long work, whoever reads it.

On a terminal: a rich progress bar (done/total, elapsed, time left, what it is on). Piped into a log or
another program (``make demo`` tees every step's output): a plain line at least every
:data:`HEARTBEAT_S` seconds, saying what it is doing, how far it is and the time left, so a silent
minute never looks like a hang.

>>> with Progress("sentence vectors", total=len(texts), unit="utt") as p:
...     for t in texts:
...         encode(t)
...         p.advance()
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from typing import IO, Any, TypeVar

HEARTBEAT_S = 10.0
"""the longest a long command stays silent when its output is not a terminal"""

T = TypeVar("T")


def fmt_seconds(s: float) -> str:
    """``42s``, ``3m05s``, ``1h02m``: a duration as a person reads it."""
    if not math.isfinite(s):
        return "?"
    s = max(0, int(round(s)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def is_terminal(file: IO[str] | None) -> bool:
    try:
        return bool(file is not None and file.isatty())
    except (AttributeError, ValueError):  # a closed or a fake stream
        return False


class Progress:
    """Counts work done out of ``total`` (``None``: unknown), shown on ``file`` (default stderr).

    ``bar``: a rich bar (default: when ``file`` is a terminal), else plain lines: one on start, one
    whenever ``every_s`` seconds passed since the last (on :meth:`advance`, or from a heartbeat
    thread while one item takes long), and one at the end. ``enabled=False`` shows nothing.
    Thread-safe: workers may call :meth:`advance` side by side.
    """

    def __init__(
        self,
        desc: str,
        total: int | None = None,
        unit: str = "item",
        *,
        file: IO[str] | None = None,
        every_s: float = HEARTBEAT_S,
        enabled: bool = True,
        bar: bool | None = None,
    ) -> None:
        self.desc, self.total, self.unit = desc, total, unit
        self.file = file if file is not None else sys.stderr
        self.every_s, self.enabled = every_s, enabled
        self.bar = is_terminal(self.file) if bar is None else bar
        self.done, self.note = 0, ""
        self._lock = threading.Lock()
        self._t0 = self._last = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._rich: Any = None
        self._task: Any = None

    # -- plain lines --------------------------------------------------------------------------
    def status(self) -> str:
        elapsed = time.monotonic() - self._t0
        if self.total:
            left = (self.total - self.done) * elapsed / self.done if self.done else math.inf
            head = f"{self.done}/{self.total} {self.unit} ({100 * self.done / self.total:.0f}%), {fmt_seconds(elapsed)} elapsed, eta {fmt_seconds(left)}"
        else:
            head = f"{self.done} {self.unit}, {fmt_seconds(elapsed)} elapsed"
        return f"{self.desc}: {head}" + (f"  ({self.note})" if self.note else "")

    def _print(self, text: str) -> None:
        print(text, file=self.file, flush=True)

    def _beat(self) -> None:
        while not self._stop.wait(min(1.0, self.every_s)):
            with self._lock:
                if time.monotonic() - self._last >= self.every_s:
                    self._last = time.monotonic()
                    self._print(self.status())

    # -- the API ------------------------------------------------------------------------------
    def __enter__(self) -> Progress:
        if not self.enabled:
            return self
        self._t0 = self._last = time.monotonic()
        if self.bar:
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress as RichProgress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._rich = RichProgress(
                TextColumn("[bold]{task.fields[desc]}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TimeRemainingColumn(),
                TextColumn("{task.description}"),
                console=Console(file=self.file),
                transient=True,
            )
            self._rich.start()
            self._task = self._rich.add_task("", total=self.total, desc=self.desc)
        else:
            self._print(f"{self.desc}: {self.total if self.total is not None else '?'} {self.unit} to do")
            self._thread = threading.Thread(target=self._beat, name="nli-progress", daemon=True)
            self._thread.start()
        return self

    def advance(self, n: int = 1, note: str | None = None) -> None:
        if not self.enabled:
            return
        with self._lock:
            self.done += n
            if note is not None:
                self.note = note
            if self._rich is not None:
                self._rich.update(self._task, advance=n, description=self.note)
            elif time.monotonic() - self._last >= self.every_s:
                self._last = time.monotonic()
                self._print(self.status())

    def write(self, text: str) -> None:
        """A message of its own (a failure, a finished part), above the bar or as a line."""
        if self._rich is not None:
            self._rich.console.print(text, markup=False, highlight=False)
        else:
            with self._lock:
                self._print(text)

    def __exit__(self, *exc: object) -> None:
        if not self.enabled:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._rich is not None:
            self._rich.stop()
        end = "done" if exc[0] is None else "stopped"
        total = f"/{self.total}" if self.total is not None else ""
        self._print(f"{self.desc}: {end}, {self.done}{total} {self.unit} in {fmt_seconds(time.monotonic() - self._t0)}")


def track(items: Iterable[T], desc: str, total: int | None = None, unit: str = "item", **kw: Any) -> Iterator[T]:
    """``items``, counted on a :class:`Progress` as they are used."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with Progress(desc, total, unit, **kw) as p:
        for x in items:
            yield x
            p.advance()
