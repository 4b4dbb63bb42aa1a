"""The live loop's wiring: the speech listener and the keyboard onto the instruction queue, and the live log.

The listener itself (audio source -> endpointer -> speech-to-text -> interpreter) is
:class:`corpus.speech.listener.LiveListener`, which knows nothing of RL; here it puts each interpreted
utterance on a :class:`~rl_eval.commands.InstructionQueue`, stamped at every stage (``speech_start``,
``speech_end``, ``utterance_closed``, ``transcript_ready``, ``classified``); the env wrapper
(:class:`rl_eval.wrappers.InstructionWrapper`) stamps ``applied`` and the step it landed on.
:class:`LiveLog` is the live log (one line per instruction with its stage timings);
:class:`KeyboardShortcuts` is the fallback source for the same commands, keys generated from the taxonomy
file. ``LiveListener``, ``ListenerStats``, ``Interprets`` and ``describe_command`` are importable from here
as before.

Failures never stop the training: the listener records each in ``failures`` (and logs it) and moves on
or ends, the agent keeps stepping.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import Callable, TextIO

from corpus.speech.listener import Interprets, ListenerStats, LiveListener, describe_command
from nli_taxonomy.instruction import Instruction
from nli_taxonomy.keymap import Keymap
from rl_eval.commands import InstructionQueue, TimedInstruction
from rl_eval.live.latency import stage_ms

__all__ = [
    "Interprets",
    "KeyboardShortcuts",
    "ListenerStats",
    "LiveListener",
    "LiveLog",
    "describe_command",
    "instruction_row",
    "keymap",
]


def instruction_row(item: TimedInstruction, *, heard_index: int | None = None) -> dict:
    """One line of the live log as a JSON-ready dict."""
    ins = item.instruction
    cmd = ins.command
    return {
        "index": heard_index,
        "text": ins.text,
        "subtype": ins.subtype,
        "type": ins.type,
        "confidence": round(float(ins.confidence), 4),
        "command": getattr(cmd, "kind", "noop"),
        "command_detail": {k: v for k, v in cmd.__dict__.items() if k != "kind"},
        "then": [c.__dict__ for c in ins.then],
        "hypotheses": [h.to_dict() for h in ins.heard.hypotheses] if ins.heard is not None else [],
        "source": item.source,
        "applied_step": item.applied_step,
        "stages_ms": {k: round(v, 2) for k, v in stage_ms(item.stamps).items()},
        "stamps": dict(item.stamps),
    }


class LiveLog:
    """The live log: one line per instruction (with its stage timings) and the rows for the report."""

    def __init__(self, stream: TextIO | None | str = "stderr", t0: float | None = None) -> None:
        self.stream = stream
        """where lines go: a text stream, None (silent) or "stderr" (whatever sys.stderr is when a line is written)"""
        self.t0 = time.monotonic() if t0 is None else t0
        self.rows: list[dict] = []
        self.on_not_applied: Callable[[dict], None] | None = None
        """called with each heard-but-not-applied row (the demo's overlay shows those too)"""
        self._lock = threading.Lock()

    def _emit(self, line: str) -> None:
        if self.stream is not None:
            print(line, file=sys.stderr if self.stream == "stderr" else self.stream, flush=True)

    def applied(self, item: TimedInstruction) -> None:
        row = instruction_row(item)
        st = row["stages_ms"]
        timing = " ".join(f"{k} {st[k]:.0f}" for k in ("endpoint", "stt", "classify", "apply") if k in st)
        if "stt_compute" in st:
            timing += f" (stt compute {st['stt_compute']:.0f})"
        with self._lock:
            self.rows.append(row)
        self._emit(
            f"[{item.stamps.get('applied', time.monotonic()) - self.t0:7.2f}s] step {item.applied_step:>6} "
            f"{item.source:8s} {item.instruction.text!r} -> {describe_command(item.instruction)} | {timing}"
            + (f" = total {st['total']:.0f} ms" if "total" in st else "")
        )

    def not_applied(self, item: TimedInstruction, why: str) -> None:
        row = instruction_row(item)
        row["not_applied"] = why
        with self._lock:
            self.rows.append(row)
        if self.on_not_applied is not None:
            self.on_not_applied(row)
        self._emit(f"[{time.monotonic() - self.t0:7.2f}s] {'':11s} {item.source:8s} {item.instruction.text!r} -> {why}")

    def note(self, msg: str) -> None:
        self._emit(f"[{time.monotonic() - self.t0:7.2f}s] {msg}")


# --------------------------------------------------------------------------- keyboard fallback
def keymap(taxonomy) -> dict[str, str]:
    """``{key: subtype_id}`` for the actionable subtypes: the taxonomy's one keymap
    (:class:`nli_taxonomy.keymap.Keymap`), so a key sends what it labels in the annotation app."""
    actionable = set(taxonomy.actionable_ids())
    return {k: sid for k, sid in Keymap.of(taxonomy).subtype_of().items() if sid in actionable}


class KeyboardShortcuts:
    """Fallback source: type a key (then Enter) to send that subtype's command.

    Reads lines from ``stream`` (default stdin) in a daemon thread; every known key in a line is one
    instruction, stamped as applied-on-arrival (no speech stages). The help key (``?``) prints the keys.
    """

    def __init__(
        self,
        taxonomy,
        queue: InstructionQueue,
        *,
        stream: TextIO | None = None,
        live_log: LiveLog | None = None,
        on_key: Callable[[str], None] | None = None,
    ) -> None:
        self.taxonomy = taxonomy
        self.queue = queue
        self.stream = stream if stream is not None else sys.stdin
        self.keys = keymap(taxonomy)
        self.help_key = Keymap.of(taxonomy).command_key("help")
        self.live_log = live_log
        self.sent: list[TimedInstruction] = []
        self._thread: threading.Thread | None = None

    def help(self) -> str:
        return "keys: " + "  ".join(f"{k}={sid}" for k, sid in self.keys.items())

    def instruction(self, key: str) -> Instruction:
        return Instruction.certain(self.taxonomy, self.keys[key], f"[key {key}]")

    def press(self, key: str) -> TimedInstruction | None:
        if key not in self.keys:
            return None
        t = time.monotonic()
        stamps = {k: t for k in ("speech_start", "speech_end", "utterance_closed", "transcript_ready", "classified")}
        item = TimedInstruction(self.instruction(key), stamps=stamps, source="keyboard")
        self.sent.append(item)
        self.queue.put(item)
        return item

    def start(self) -> "KeyboardShortcuts":
        self._thread = threading.Thread(target=self._run, name="nli-live-keys", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        for line in self.stream:
            for ch in line.strip().lower():
                if ch == self.help_key and self.live_log:
                    self.live_log.note(self.help())
                self.press(ch)
