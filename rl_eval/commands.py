"""Instructions on their way to a running agent: the queue between the sources and the env wrapper.

Sources (the simulated coach, ``nli live``'s speech path, keyboard shortcuts) ``put`` a
:class:`TimedInstruction` into an :class:`InstructionQueue`; :class:`rl_eval.wrappers.InstructionWrapper`
``drain``s it once per step, so every instruction is applied exactly once, in arrival order, and
stamped with the step it landed on. :func:`load_interpreter` gives every source the same plug-in.
"""

from __future__ import annotations

import queue

from nli_taxonomy.timed import TimedInstruction  # defined a floor down (no RL in it); importable from here as before

__all__ = ["InstructionQueue", "TimedInstruction", "load_interpreter"]


class InstructionQueue:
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


def load_interpreter(model: str | None = None, *, taxonomy=None, profile: str | None = None, num_threads: int = 1):
    """The plug-in classifier every source uses (:meth:`nli_taxonomy.interpreter.Interpreter.from_pretrained`).

    ``model=None`` is the shipped default; ``profile`` an environment profile of the taxonomy
    (``"racetrack"``): an unknown one is an error that lists the known profiles, never ignored.
    One thread: the env, the listener and the learner share the cores.
    """
    from nli_taxonomy.interpreter import Interpreter

    return Interpreter.from_pretrained(model, taxonomy=taxonomy, profile=profile, num_threads=num_threads)
