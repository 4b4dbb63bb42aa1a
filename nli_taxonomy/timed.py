"""An instruction on its way from a source to whatever applies it, with the timestamps of its path.

Every instruction source (the simulated coach, the speech listener of :mod:`corpus.speech.listener`,
keyboard shortcuts) hands over a :class:`TimedInstruction`; the consumer (the RL env wrapper,
:class:`rl_eval.wrappers.InstructionWrapper`) stamps where it landed. Nothing here knows what consumes it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from nli_taxonomy.instruction import Instruction


@dataclass
class TimedInstruction:
    """An instruction plus the timestamps of its path through the system (``time.monotonic`` s).

    ``stamps`` keys used by the live path: ``speech_start``, ``speech_end``, ``transcript_ready``,
    ``classified``, ``applied``. ``applied_step`` is the consumer's step it landed on (the env
    wrapper's env step, counted over all episodes).
    """

    instruction: Instruction
    stamps: dict[str, float] = field(default_factory=dict)
    source: str = "unknown"
    applied_step: int | None = None

    def stamp(self, name: str, t: float | None = None) -> None:
        self.stamps[name] = time.monotonic() if t is None else t
