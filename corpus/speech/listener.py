"""The speech listener: audio source -> endpointer -> speech-to-text -> interpreter -> a queue.

:class:`LiveListener` runs in a background thread and puts each interpreted utterance on a queue (anything
with ``put``: ``nli live`` gives it :class:`rl_eval.commands.InstructionQueue`) as a
:class:`~nli_taxonomy.timed.TimedInstruction`, stamped at every stage (``speech_start``, ``speech_end``,
``utterance_closed``, ``transcript_ready``, ``classified``). It knows nothing of what consumes the
instructions (the RL env wrapper stamps ``applied`` and the step it landed on); ``rl_eval.live`` wires it
to the instruction queue and the live log.

Failures never stop the consumer: a source that cannot open or dies mid-run, a transcriber that
raises on one utterance, an interpreter error: each is recorded in ``failures`` (and logged), the
listener moves on or ends.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from corpus.speech.endpointing import EndpointerOptions, StreamingEndpointer, Utterance
from corpus.speech.sources import AudioSource, SourceEnded, SourceError
from nli_taxonomy.heard import Heard
from nli_taxonomy.instruction import Instruction
from nli_taxonomy.timed import TimedInstruction

log = logging.getLogger("corpus.speech.listener")


class Interprets(Protocol):
    """The interpreter (:class:`nli_taxonomy.interpreter.Interpreter`; ``interpret_heard`` is used when it has one)."""

    def interpret(self, text: str) -> Instruction: ...


class Puts(Protocol):
    """Where the listener's instructions go (``nli live``: ``rl_eval.commands.InstructionQueue``); ``put`` may be
    called from the listener's thread."""

    def put(self, item: TimedInstruction) -> None: ...


class ListenerLog(Protocol):
    """What the listener tells a log (``rl_eval.live.loop.LiveLog``): notes and heard-but-not-sent instructions."""

    def note(self, msg: str) -> None: ...

    def not_applied(self, item: TimedInstruction, why: str) -> None: ...


def describe_command(ins: Instruction) -> str:
    """One line for what an instruction does (``turn_left: steer=-0.2 for 1s``, ``no-op (describe)``)."""
    cmd = ins.command
    kind = getattr(cmd, "kind", "noop")
    if kind == "action":
        parts = [
            f"steer={cmd.steer:g}" if cmd.steer is not None else "",
            f"throttle{cmd.throttle_delta:+g}" if cmd.throttle_delta is not None else "",
            f"brake={cmd.brake:g}" if cmd.brake is not None else "",
        ]
        return f"{ins.subtype}: " + " ".join(p for p in parts if p) + f" for {cmd.duration_s:g}s"
    if kind == "reward":
        return f"{ins.subtype}: r_h={cmd.reward:+g}"
    return f"no-op ({getattr(cmd, 'reason', '')})"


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
            this many seconds (``None``: stop listening; whatever consumes the queue goes on either way).
    """

    def __init__(
        self,
        source: AudioSource,
        transcriber,
        interpreter: Interprets,
        queue: Puts,
        *,
        endpointer: StreamingEndpointer | None = None,
        live_log: ListenerLog | None = None,
        reconnect_s: float | None = None,
    ) -> None:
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
        stamps = {
            "speech_start": utt.t_speech_start,
            "speech_end": utt.t_speech_end,
            "utterance_closed": max(time.monotonic(), utt.t_closed),
        }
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
                self._fail(
                    f"speech-to-text failed on utterance #{utt.index} ({utt.start_s:.2f}-{utt.end_s:.2f} s): "
                    f"{e.__class__.__name__}: {e}"
                )
                return
            stamps["transcript_ready"] = stamps["stt_end"] = time.monotonic()
        text = heard.text.strip()
        if not text:
            self.stats.empty += 1
            if self.live_log:
                self.live_log.note(f"(utterance #{utt.index} {utt.start_s:.2f}-{utt.end_s:.2f} s: no words)")
            return
        try:
            ins = (
                self.interpreter.interpret_heard(heard)
                if hasattr(self.interpreter, "interpret_heard")
                else self.interpreter.interpret(text)
            )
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
