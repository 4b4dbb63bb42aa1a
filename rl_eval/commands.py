"""A thread-safe channel that carries interpreted instructions into a running environment/agent.

Producers (the simulated coach, ``nli live``'s speech path, keyboard shortcuts) ``put`` a
:class:`TimedInstruction`; the environment wrapper ``drain``s it once per step, so every
instruction is applied exactly once, in arrival order, and stamped with the step it landed on.
"""

from __future__ import annotations

import queue
import time
from dataclasses import dataclass, field

from nli_taxonomy.instruction import Instruction


@dataclass
class TimedInstruction:
    """An instruction plus the timestamps of its path through the system (``time.monotonic`` s).

    ``stamps`` keys used by the live path: ``speech_start``, ``speech_end``, ``transcript_ready``,
    ``classified``, ``applied``. ``applied_step`` is the env step it landed on.
    """

    instruction: Instruction
    stamps: dict[str, float] = field(default_factory=dict)
    source: str = "unknown"
    applied_step: int | None = None

    def stamp(self, name: str, t: float | None = None) -> None:
        self.stamps[name] = time.monotonic() if t is None else t


class CommandChannel:
    """FIFO of :class:`TimedInstruction`; safe to ``put`` from any thread."""

    def __init__(self, maxsize: int = 0) -> None:
        self._q: "queue.Queue[TimedInstruction]" = queue.Queue(maxsize=maxsize)

    def put(self, item: TimedInstruction) -> None:
        self._q.put(item)

    def drain(self) -> list[TimedInstruction]:
        """Everything queued so far, oldest first; never blocks."""
        out = []
        while True:
            try:
                out.append(self._q.get_nowait())
            except queue.Empty:
                return out
