"""The live loop: audio source -> endpointer -> speech-to-text -> interpreter -> instruction queue.

:class:`LiveListener` runs in a background thread next to a training loop or an env episode, and
puts each interpreted utterance on a :class:`~rl_eval.commands.InstructionQueue`, stamped at every
stage (``speech_start``, ``speech_end``, ``utterance_closed``, ``transcript_ready``,
``classified``); the env wrapper (:class:`rl_eval.wrappers.InstructionWrapper`) stamps
``applied`` and the step it landed on. :class:`KeyboardShortcuts` is the fallback source for the
same commands, keys generated from the taxonomy file.

Failures never stop the training: a source that cannot open or dies mid-run, a transcriber that
raises on one utterance, an interpreter error: each is recorded in ``failures`` (and logged), the
listener moves on or ends, the agent keeps stepping.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Protocol, TextIO

import numpy as np

from nli_taxonomy.heard import Heard
from nli_taxonomy.instruction import Instruction, command_for
from nli_taxonomy.keymap import Keymap
from rl_eval.commands import InstructionQueue, TimedInstruction
from corpus.speech.endpointing import EndpointerOptions, StreamingEndpointer, Utterance
from rl_eval.live.latency import stage_ms
from corpus.speech.sources import AudioSource, SourceEnded, SourceError

log = logging.getLogger("rl_eval.live")


class Interprets(Protocol):
    def interpret(self, text: str) -> Instruction: ...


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


def describe_command(ins: Instruction) -> str:
    cmd = ins.command
    kind = getattr(cmd, "kind", "noop")
    if kind == "action":
        parts = [f"steer={cmd.steer:g}" if cmd.steer is not None else "",
                 f"throttle{cmd.throttle_delta:+g}" if cmd.throttle_delta is not None else "",
                 f"brake={cmd.brake:g}" if cmd.brake is not None else ""]
        return f"{ins.subtype}: " + " ".join(p for p in parts if p) + f" for {cmd.duration_s:g}s"
    if kind == "reward":
        return f"{ins.subtype}: r_h={cmd.reward:+g}"
    return f"no-op ({getattr(cmd, 'reason', '')})"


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
        self._emit(f"[{item.stamps.get('applied', time.monotonic()) - self.t0:7.2f}s] step {item.applied_step:>6} "
                   f"{item.source:8s} {item.instruction.text!r} -> {describe_command(item.instruction)} | {timing}"
                   + (f" = total {st['total']:.0f} ms" if "total" in st else ""))

    def not_applied(self, item: TimedInstruction, why: str) -> None:
        row = instruction_row(item)
        row["not_applied"] = why
        with self._lock:
            self.rows.append(row)
        if self.on_not_applied is not None:
            self.on_not_applied(row)
        self._emit(f"[{time.monotonic() - self.t0:7.2f}s] {'':11s} {item.source:8s} {item.instruction.text!r} -> "
                   f"{why}")

    def note(self, msg: str) -> None:
        self._emit(f"[{time.monotonic() - self.t0:7.2f}s] {msg}")


@dataclass
class ListenerStats:
    utterances: int = 0
    """closed by the endpointer"""
    empty: int = 0
    """speech-to-text gave no words (noise, breath, no-speech)"""
    noop: int = 0
    """interpreted but not actionable (describe, causal, none, abstained)"""
    sent: int = 0
    """put on the queue"""
    audio_s: float = 0.0
    speculative_hits: int = 0
    """final utterances whose transcript was ready from the tentative pass"""
    speculative_misses: int = 0
    """tentative passes wasted because the speech went on"""
    failures: list[str] = field(default_factory=list)


class LiveListener:
    """Listen on ``source`` in a background thread and put instructions on ``queue``.

    Args:
        source: an :class:`~corpus.speech.sources.AudioSource`.
        transcriber: a ``corpus.speech.stt.Transcriber`` (default engine: the short-window Whisper).
        interpreter: anything with ``interpret(text) -> Instruction``.
        queue: where instructions go.
        endpointer: a :class:`StreamingEndpointer` (default options: 250 ms trailing silence).
        live_log: where lines go (``None``: nowhere).
        reconnect_s: when the source fails mid-run (a microphone unplugged), try to reopen it every
            this many seconds (``None``: stop listening; the training goes on either way).
    """

    def __init__(self, source: AudioSource, transcriber, interpreter: Interprets, queue: InstructionQueue, *,
                 endpointer: StreamingEndpointer | None = None, live_log: LiveLog | None = None,
                 reconnect_s: float | None = None) -> None:
        self.reconnect_s = reconnect_s
        self.reconnects = 0
        self.source = source
        self.transcriber = transcriber
        self.interpreter = interpreter
        self.queue = queue
        self.endpointer = endpointer or StreamingEndpointer(EndpointerOptions())
        self.live_log = live_log
        self.stats = ListenerStats()
        self.state = "idle"
        self.sent: list[TimedInstruction] = []
        self._spec: tuple | None = None  # (key, segments, t_ready) of the last tentative utterance
        # a streaming engine (reset/accept/final, e.g. Vosk) decodes while the coach talks
        self._streaming_engine = all(hasattr(transcriber, m) for m in ("reset", "accept", "final"))
        self._streaming = False
        self._ring: list[np.ndarray] = []  # the last ~0.3 s, fed to a streaming engine at speech start
        self.partials: list[str] = []
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def failures(self) -> list[str]:
        return self.stats.failures

    def _fail(self, msg: str) -> None:
        self.stats.failures.append(msg)
        log.error("%s", msg)
        if self.live_log:
            self.live_log.note(f"FAILURE: {msg}")

    def start(self) -> "LiveListener":
        self._thread = threading.Thread(target=self._run, name="nli-live-listener", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the source ended or failed; ``True`` if it did within ``timeout_s``."""
        return self._done.wait(timeout_s)

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        try:
            try:
                self.source.open()
            except SourceError as e:
                self.state = "failed"
                self._fail(f"audio source: {e}")
                return
            self.state = "listening"
            while not self._stop.is_set():
                try:
                    chunk = self.source.read(timeout_s=0.2)
                except SourceEnded:
                    for utt in self.endpointer.flush(time.monotonic()):
                        self._handle(utt)
                    self.state = "ended"
                    return
                except SourceError as e:
                    self.state = "failed"
                    self._fail(f"audio source lost mid-run: {e}; speech input stopped, training continues")
                    if self.reconnect_s is None or not self._reconnect():
                        return
                    continue
                except Exception as e:  # a buggy source must not take the training down with it
                    self.state = "failed"
                    self._fail(f"audio source raised {e.__class__.__name__}: {e}; speech input stopped")
                    return
                if chunk is None:
                    continue
                self.stats.audio_s += chunk.samples.size / 16000.0
                if self._streaming_engine:
                    self._stream_feed(chunk.samples)
                for utt in self.endpointer.feed(chunk.samples, chunk.t_end):
                    self._handle(utt)
                if self._streaming_engine and not self._streaming and self.endpointer.in_speech:
                    self._stream_start()
            self.state = "stopped"
        finally:
            try:
                self.source.close()
            except Exception as e:
                self._fail(f"closing the audio source: {e}")
            self._done.set()

    def _reconnect(self) -> bool:
        """Reopen the source until it works or the listener is stopped; drops the half-heard utterance."""
        self.state = "reconnecting"
        while not self._stop.wait(self.reconnect_s):
            try:
                self.source.close()
                self.source.open()
            except SourceError as e:
                log.debug("reconnect failed: %s", e)
                continue
            self.endpointer.reset()
            self._streaming = False
            self._spec = None
            self.reconnects += 1
            self.state = "listening"
            if self.live_log:
                self.live_log.note(f"audio source {self.source.name} reopened; listening again")
            return True
        return False

    # ------------------------------------------------------------------ streaming engines
    def _stream_feed(self, samples: np.ndarray) -> None:
        self._ring.append(samples)
        while sum(x.size for x in self._ring) > int(0.3 * 16000) + samples.size:
            self._ring.pop(0)
        if self._streaming:
            self._partial(self.transcriber.accept(samples))

    def _stream_start(self) -> None:
        self.transcriber.reset()
        self._streaming = True
        for x in self._ring:  # the pre-roll, this chunk included
            self._partial(self.transcriber.accept(x))

    def _partial(self, text: str | None) -> None:
        if text:
            self.partials.append(text)
            if self.live_log:
                self.live_log.note(f"... {text}")

    def _transcribe(self, utt: Utterance) -> Heard:
        """What the engine heard: all its readings when it gives them (the command front end's
        ``hear``), else its one transcript."""
        if self._streaming_engine and self._streaming:
            self._streaming = False
            segments = self.transcriber.final()
        elif hasattr(self.transcriber, "hear"):
            return self.transcriber.hear(utt.audio)
        else:
            segments = self.transcriber.transcribe(utt.audio)
        text = " ".join(s.text.strip() for s in segments if s.text.strip()).strip()
        return Heard.from_text(text, getattr(self.transcriber, "engine", "")) if text else Heard()

    def _handle(self, utt: Utterance) -> None:
        if not utt.final and self._streaming_engine:
            return  # a streaming engine is already decoding; its final pass is cheap
        if not utt.final:  # speculative pass while the endpointer waits for the rest of the silence
            if self._spec is not None:
                self.stats.speculative_misses += 1
            t_start = time.monotonic()
            try:
                self._spec = (utt.key, self._transcribe(utt), time.monotonic(), t_start)
            except Exception:  # the final pass will try again and report
                self._spec = None
            return
        self.stats.utterances += 1
        stamps = {"speech_start": utt.t_speech_start, "speech_end": utt.t_speech_end,
                  "utterance_closed": max(time.monotonic(), utt.t_closed)}
        spec, self._spec = self._spec, None
        if spec is not None and spec[0] == utt.key:  # same audio: the transcript is already there
            heard = spec[1]
            stamps["stt_start"], stamps["stt_end"] = spec[3], spec[2]
            stamps["transcript_ready"] = max(spec[2], stamps["utterance_closed"])
            self.stats.speculative_hits += 1
        else:
            if spec is not None:
                self.stats.speculative_misses += 1
            stamps["stt_start"] = time.monotonic()
            try:
                heard = self._transcribe(utt)
            except Exception as e:
                self._fail(f"speech-to-text failed on utterance #{utt.index} ({utt.start_s:.2f}-{utt.end_s:.2f} s): "
                           f"{e.__class__.__name__}: {e}")
                return
            stamps["transcript_ready"] = stamps["stt_end"] = time.monotonic()
        text = heard.text.strip()
        if not text:
            self.stats.empty += 1
            if self.live_log:
                self.live_log.note(f"(utterance #{utt.index} {utt.start_s:.2f}-{utt.end_s:.2f} s: no words)")
            return
        try:
            ins = (self.interpreter.interpret_heard(heard) if hasattr(self.interpreter, "interpret_heard")
                   else self.interpreter.interpret(text))
        except Exception as e:
            self._fail(f"interpreter failed on {text!r}: {e.__class__.__name__}: {e}")
            return
        stamps["classified"] = time.monotonic()
        item = TimedInstruction(ins, stamps=stamps, source="voice")
        if ins.is_noop:
            self.stats.noop += 1
            if self.live_log:
                self.live_log.not_applied(item, describe_command(ins))
            return
        self.stats.sent += 1
        self.sent.append(item)
        self.queue.put(item)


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

    def __init__(self, taxonomy, queue: InstructionQueue, *, stream: TextIO | None = None,
                 live_log: LiveLog | None = None, on_key: Callable[[str], None] | None = None) -> None:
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
        sid = self.keys[key]
        return Instruction(text=f"[key {key}]", type=self.taxonomy.type_of(sid), subtype=sid, confidence=1.0,
                           command=command_for(self.taxonomy, sid), labels=(sid,))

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
