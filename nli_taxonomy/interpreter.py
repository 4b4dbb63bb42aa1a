"""The plug-in for agents: an utterance in, an :class:`~nli_taxonomy.instruction.Instruction` out.

>>> from nli_taxonomy.interpreter import Interpreter          # doctest: +SKIP
>>> it = Interpreter.from_pretrained()                        # the model shipped with nli-coach  # doctest: +SKIP
>>> it.interpret("take a left").command                       # doctest: +SKIP
ActionOverride(steer=-0.2, throttle_delta=None, brake=None, duration_s=1.0, kind='action')

Input that is not a usable utterance (empty, whitespace, binary, control characters, too long, not
English) gives a :class:`~nli_taxonomy.instruction.NoOp` whose reason says why; ``interpret`` never
raises on input. A prediction whose confidence is below the threshold, or whose top two subtypes
are too close, is also a no-op ("abstained: ..."), with the model's guess kept in ``subtype``.
Commands come from the taxonomy (:func:`~nli_taxonomy.instruction.command_for`), optionally with an
environment profile's overrides.
"""

from __future__ import annotations

import logging
import re
import unicodedata
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from nli_taxonomy.heard import Heard
from nli_taxonomy.instruction import ActionOverride, Command, Instruction, NoOp, command_for
from nli_taxonomy.model import InstructionClassifier, ModelLoadError
from nli_taxonomy.taxonomy import Taxonomy, load_taxonomy

log = logging.getLogger("nli_taxonomy")

DEFAULT_MAX_CHARS = 1000
"""Longer input is refused: a coach speaks sentences; a 10,000-character paste is not an instruction."""
_WORD = re.compile(r"[^\W\d_]+", re.UNICODE)
_WORD_KEY = re.compile(r"[a-z0-9']+")
"""The words of a reading, as the speech front end keys them (``corpus.speech.commands.normalise``)."""
MIN_READING_WEIGHT = 0.02
"""Readings of a :class:`Heard` weighing less than this are not classified (each costs an encoder call)."""


@dataclass(frozen=True)
class Screened:
    """Result of input screening: the cleaned text to classify, or the reason to refuse it."""

    text: str | None
    reason: str | None


def screen_input(raw: Any, max_chars: int = DEFAULT_MAX_CHARS, vocab: set[str] | None = None) -> Screened:
    """Clean an utterance or say why it cannot be one (the reasons become ``NoOp.reason``)."""
    if raw is None:
        return Screened(None, "empty input")
    if isinstance(raw, (bytes, bytearray, memoryview)):
        try:
            raw = bytes(raw).decode("utf-8")
        except UnicodeDecodeError:
            return Screened(None, "binary input (not UTF-8 text)")
    if not isinstance(raw, str):
        return Screened(None, f"not text (got {type(raw).__name__})")
    if "\x00" in raw:
        return Screened(None, "binary input (contains NUL characters)")
    if not raw.strip():
        return Screened(None, "empty input" if not raw else "whitespace-only input")
    control = sum(1 for c in raw if unicodedata.category(c) in ("Cc", "Cs", "Co") and c not in "\t\n\r")
    if control and control / len(raw) > 0.1:
        return Screened(
            None, f"binary or control-character input ({control} of {len(raw)} characters are control characters)"
        )
    if "\ufffd" in raw and raw.count("\ufffd") / len(raw) > 0.1:
        return Screened(None, "binary input (undecodable bytes)")
    if len(raw) > max_chars:
        return Screened(None, f"input too long ({len(raw)} characters > {max_chars}); a coach utterance is a sentence")
    text = "".join(c if unicodedata.category(c)[0] != "C" else " " for c in raw)
    text = " ".join(text.split())
    if not text:
        return Screened(None, "control-character input (no visible text)")
    words = _WORD.findall(text)
    if not words:
        return Screened(None, "no words in input")
    letters = [c for w in words for c in w]
    non_latin = sum(1 for c in letters if ord(c) > 0x24F)
    if non_latin / len(letters) > 0.5:
        return Screened(None, "non-English input (mostly non-Latin script)")
    if vocab is not None:
        long_words = [w.lower() for w in words if len(w) >= 3]
        if len(long_words) >= 3:
            known = sum(1 for w in long_words if w in vocab)
            if known / len(long_words) <= 0.5:  # English test utterances: >= 0.57 (min over the split)
                return Screened(None, f"non-English input (only {known} of {len(long_words)} words are English words)")
    return Screened(text, None)


class Interpreter:
    """Turn coach utterances into commands for an agent.

    Build it with :meth:`from_pretrained`. ``threshold``/``margin`` default to the values chosen on
    the validation split when the model was trained (saved in its ``config.json``).
    """

    def __init__(
        self,
        classifier: InstructionClassifier,
        taxonomy: Taxonomy,
        threshold: float | None = None,
        margin: float | None = None,
        max_chars: int = DEFAULT_MAX_CHARS,
    ) -> None:
        if list(classifier.label_names) != taxonomy.label_names:
            raise ModelLoadError(
                f"the model's labels {classifier.label_names} differ from the taxonomy's {taxonomy.label_names} "
                f"({taxonomy.source}); retrain the model with `nli train` for this taxonomy"
            )
        cfg = classifier.config
        if cfg.taxonomy_version != taxonomy.version or cfg.taxonomy_name != taxonomy.name:
            log.warning(
                "model was trained on taxonomy %s %s, using %s %s (same labels)",
                cfg.taxonomy_name,
                cfg.taxonomy_version,
                taxonomy.name,
                taxonomy.version,
            )
        self.classifier = classifier
        self.taxonomy = taxonomy
        self.threshold = float(cfg.threshold if threshold is None else threshold)
        self.margin = float(cfg.margin if margin is None else margin)
        for name, v in (("threshold", self.threshold), ("margin", self.margin)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
        self.max_chars = max_chars
        self._vocab = _whole_word_vocab(classifier.encoder_dir)
        self._commands = {s: command_for(taxonomy, s) for s in taxonomy.label_names}

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path | None = None,
        *,
        taxonomy: Taxonomy | None = None,
        profile: str | None = None,
        threshold: float | None = None,
        margin: float | None = None,
        backend: str = "auto",
        quantize: bool = False,
        num_threads: int = 0,
        max_chars: int = DEFAULT_MAX_CHARS,
    ) -> "Interpreter":
        """Load a model directory (``None``: the default shipped in ``nli_taxonomy/models/default``).

        Args:
            path: model directory written by ``nli train`` / ``save_pretrained``.
            taxonomy: the taxonomy whose commands to emit (default: the shipped ``taxonomy.toml``).
            profile: an environment profile of the taxonomy (e.g. ``"racetrack"``) whose overrides apply.
            threshold: abstain below this top-1 probability (default: the model's, chosen on validation).
            margin: abstain when top-1 minus top-2 is below this (default: the model's).
            backend: ``auto`` (ONNX Runtime when available), ``onnx`` or ``torch``.
            quantize: with ONNX, use the int8 encoder (about 2x faster, ~0.5 point less accurate).
            num_threads: inference threads (0 = one per core).
            max_chars: longer input is refused with a no-op.

        Raises:
            ModelLoadError: the model directory is missing or corrupt (the message names the file).
        """
        tax = taxonomy or load_taxonomy()
        if profile:
            tax = tax.for_environment(profile)
        clf = InstructionClassifier.from_pretrained(path, backend=backend, quantize=quantize, num_threads=num_threads)
        return cls(clf, tax, threshold=threshold, margin=margin, max_chars=max_chars)

    # --- the API ----------------------------------------------------------------------------------
    def interpret(self, text: Any) -> Instruction:
        """One utterance -> one :class:`Instruction` (never raises on bad input)."""
        return self.interpret_batch([text])[0]

    def interpret_batch(self, texts: Sequence[Any], batch_size: int = 64) -> list[Instruction]:
        """Many utterances at once (faster per utterance); results in input order."""
        screened = [screen_input(t, self.max_chars, self._vocab) for t in texts]
        parts = [_parts(s.text) if s.text is not None else ("", []) for s in screened]
        # first pass: every utterance, and the clauses of its sequence (always used: they give `then`)
        to_score = [s.text for s in screened if s.text is not None]
        to_score += [c for kind, cl in parts if kind == "sequence" for c in cl]
        probs = self._probs(to_score, batch_size)
        out: list[Instruction | None] = []
        pending: list[tuple[int, str, Instruction, list[str]]] = []
        k, later = 0, len([s for s in screened if s.text is not None])
        for raw, s, (kind, cl) in zip(texts, screened, parts):
            if s.text is None:
                out.append(Instruction(_as_text(raw), None, None, 0.0, NoOp(reason=s.reason or "rejected")))
                continue
            ins = self._instruction(_as_text(raw), probs[k][0], probs[k][1])
            k += 1
            if kind == "sequence":
                ins = self._with_parts(kind, ins, probs[later : later + len(cl)], cl)
                later += len(cl)
            elif cl and _parts_can_change(kind, ins):
                pending.append((len(out), kind, ins, cl))
            out.append(ins)
        # second pass, only where the parts can change the reading (the whole is no command)
        more = self._probs([c for *_, cl in pending for c in cl], batch_size)
        j = 0
        for i, kind, ins, cl in pending:
            out[i] = self._with_parts(kind, ins, more[j : j + len(cl)], cl)
            j += len(cl)
        return out  # type: ignore[return-value]

    __call__ = interpret

    def interpret_heard(self, heard: Heard, batch_size: int = 64) -> Instruction:
        """What a speech recogniser heard -> one :class:`Instruction`, weighing all its readings.

        Each hypothesis is classified, and the class probabilities are averaged with the
        recogniser's weights (:meth:`Heard.weights`), so an utterance heard as "stop" or "start"
        splits its probability between the two and the safety rules see the doubt. The
        instruction's ``text`` is the best reading; a compound is split from that reading.
        """
        if not heard.hypotheses or not any(h.text.strip() for h in heard.hypotheses):
            return Instruction("", None, None, 0.0, NoOp(reason="heard nothing"), heard=heard)
        if len(heard.hypotheses) == 1:
            ins = self.interpret(heard.text)
            if heard.phrases_scored and ins.subtype is not None:  # the acoustic rules still read the phrases
                ins = self._heard_rules(
                    ins,
                    heard,
                    [(ins.subtype, heard.hypotheses[0].logprob)],
                    heard.hypotheses[0].logprob,
                    np.array([ins.scores[n] for n in self.taxonomy.label_names]),
                )
            return replace(ins, heard=heard)
        screened = [screen_input(h.text, self.max_chars, self._vocab) for h in heard.hypotheses]
        weights = heard.weights()
        lps = np.array([h.logprob for h in heard.hypotheses], dtype=np.float64)
        lps = np.where(np.isfinite(lps), lps, -np.inf)
        best_lp = float(lps.max()) if np.isfinite(lps).any() else 0.0
        near = self._heard_reach()  # readings this close to the best are classified whatever their weight
        weights = np.where(weights >= MIN_READING_WEIGHT, weights, 0.0)  # the n-best's long tail costs
        weights /= weights.sum()  # encoder time and says nothing
        ok = [i for i, sc in enumerate(screened) if sc.text is not None and weights[i] > 0]
        look = [
            i for i, sc in enumerate(screened) if sc.text is not None and (weights[i] > 0 or lps[i] >= best_lp - near)
        ]
        none = self.taxonomy.label_names.index("none") if "none" in self.taxonomy.label_names else None
        fused = np.zeros(len(self.taxonomy.label_names))
        multi = np.zeros(len(self.taxonomy.label_names))
        scored = dict(zip(look, self._probs([screened[i].text for i in look], batch_size)))
        for i in ok:
            p, m = scored[i]
            fused += weights[i] * p
            multi += weights[i] * m
        rejected = float(sum(weights[i] for i in range(len(screened)) if screened[i].text is None))
        if rejected and none is not None:  # a reading that is no utterance at all counts as "none"
            fused[none] += rejected
        if rejected >= 1.0 or not ok:
            return Instruction(heard.text, None, None, 0.0, NoOp(reason=screened[0].reason or "rejected"), heard=heard)
        ins = self._instruction(heard.text, fused / fused.sum(), multi)
        best = screened[0].text
        if best is not None:
            kind, cl = _parts(best)
            if cl and (kind == "sequence" or _parts_can_change(kind, ins)):
                ins = self._with_parts(kind, ins, self._probs(cl, batch_size), cl)
        names = self.taxonomy.label_names
        readings = [(names[int(np.argmax(scored[i][0]))], float(lps[i])) for i in look]
        return replace(self._heard_rules(ins, heard, readings, best_lp, fused / fused.sum()), heard=heard)

    def _heard_reach(self) -> float:
        """How far below the best reading the acoustic safety rules look (nats)."""
        return max([r.heard_near_nats for r in self.taxonomy.safety.values() if r.heard_near_nats is not None] + [0.0])

    def _heard_rules(
        self, ins: Instruction, heard: Heard, readings: list[tuple[str, float]], best_lp: float, probs: np.ndarray
    ) -> Instruction:
        """The taxonomy's acoustic safety rules (issue 20) on the readings' own log-likelihoods.

        ``readings``: (the subtype each reading is classified as, its log-likelihood). A reading of a
        watched subtype ("stop") within ``heard_near_nats`` of the best reading makes the command at
        least ``heard_at_least`` (slow down), never a no-op; a subtype with ``heard_support_nats`` (speed
        up) acts only when one of its spoken phrases scores within that margin of the best reading.
        """
        rules = self.taxonomy.safety
        names = self.taxonomy.label_names
        for sid, rule in rules.items():
            if rule.heard_near_nats is None or ins.subtype in (sid, rule.heard_at_least) and not ins.is_noop:
                continue
            near = [lp for sub, lp in readings if sub == sid and lp >= best_lp - rule.heard_near_nats]
            if near and rule.heard_at_least in names:
                forced = rule.heard_at_least
                conf = float(probs[names.index(sid)] + probs[names.index(forced)])
                return replace(
                    ins,
                    type=self.taxonomy.type_of(forced),
                    subtype=forced,
                    confidence=conf,
                    command=self._commands[forced],
                    labels=(forced,),
                    then=(),
                )
        rule = rules.get(ins.subtype or "")
        if rule is not None and rule.heard_support_nats is not None and not ins.is_noop and heard.phrases_scored:
            own = {" ".join(_WORD_KEY.findall(p)) for p in self.taxonomy.subtype(ins.subtype).spoken}
            support = max(
                (h.logprob for h in heard.hypotheses if " ".join(_WORD_KEY.findall(h.text.lower())) in own),
                default=-np.inf,
            )
            if support < best_lp - rule.heard_support_nats:
                why = (
                    f"abstained (safety rule): doubtful {ins.subtype}: none of its spoken phrases is within "
                    f"{rule.heard_support_nats:g} nats of what was heard"
                )
                if rule.fallback in names and self.taxonomy.subtype(rule.fallback).actionable:
                    fb = rule.fallback
                    return replace(
                        ins,
                        type=self.taxonomy.type_of(fb),
                        subtype=fb,
                        command=self._commands[fb],
                        labels=(fb,),
                        then=(),
                    )
                return replace(ins, command=NoOp(reason=why), then=())
        return ins

    # --- decisions --------------------------------------------------------------------------------
    def _probs(self, texts: list[str], batch_size: int) -> list[tuple[np.ndarray, np.ndarray]]:
        if not texts:
            return []
        scores = self.classifier.predict_scores(texts, batch_size)
        return [(scores.probs[i], scores.multi[i]) for i in range(len(texts))]

    def decide(self, probs: np.ndarray) -> tuple[str, float, Command]:
        """The subtype to act on, its probability, and the command: the taxonomy's safety rules, then
        the model's threshold and margin.

        A doubtful subtype (below its rule's ``min_confidence``, or with too much probability on the
        subtypes it ``opposes``) becomes its ``fallback``: a doubtful stop is read as slow down, with
        the two probabilities pooled; a doubtful speed-up is a no-op.
        """
        names = self.taxonomy.label_names
        probs = np.asarray(probs, dtype=np.float64)
        if probs.shape != (len(names),) or not np.all(np.isfinite(probs)):
            return names[-1], 0.0, NoOp(reason="abstained: the model's scores are not finite numbers")
        order = np.argsort(-probs)
        subtype = names[int(order[0])]
        merged = {subtype}
        conf = float(probs[order[0]])
        notes: list[str] = []
        rules = self.taxonomy.safety
        while subtype in rules:
            rule = rules[subtype]
            opposing = float(sum(probs[names.index(o)] for o in rule.opposes))
            if conf >= rule.min_confidence and opposing <= rule.max_opposing:
                break
            why = (
                f"{subtype} {conf:.2f} < {rule.min_confidence:.2f}"
                if conf < rule.min_confidence
                else f"{subtype} opposed by {'/'.join(rule.opposes)} {opposing:.2f} > {rule.max_opposing:.2f}"
            )
            if rule.fallback not in names or not self.taxonomy.subtype(rule.fallback).actionable:
                return subtype, conf, NoOp(reason=f"abstained (safety rule): doubtful {why}")
            notes.append(f"doubtful {why}, read as {rule.fallback}")
            subtype = rule.fallback
            merged.add(subtype)
            conf = float(sum(probs[names.index(m)] for m in merged))
        rest = [float(probs[i]) for i in order if names[int(i)] not in merged]
        gap = conf - (rest[0] if rest else 0.0)
        safety = "".join(f"; {n}" for n in notes)  # a fallback taken on the way says so in the reason
        if conf < self.threshold:
            return (
                subtype,
                conf,
                NoOp(
                    reason=f"abstained: confidence {conf:.2f} < threshold {self.threshold:.2f} "
                    f"(best guess {subtype}){safety}"
                ),
            )
        if gap < self.margin:
            second = next(names[int(i)] for i in order if names[int(i)] not in merged)
            return (
                subtype,
                conf,
                NoOp(
                    reason=f"abstained: {subtype} vs {second} too close ({gap:.2f} < margin {self.margin:.2f}){safety}"
                ),
            )
        command = self._commands[subtype]
        if notes and isinstance(command, NoOp):
            command = NoOp(reason=f"{command.reason}{safety}")
        return subtype, conf, command

    def _instruction(self, text: str, probs: np.ndarray, multi: np.ndarray) -> Instruction:
        names = self.taxonomy.label_names
        subtype, conf, command = self.decide(probs)
        labels = [n for n, s in zip(names, multi) if s >= self.classifier.config.multilabel_threshold]
        if subtype not in labels:
            labels.insert(0, subtype)
        if subtype == "none" or not labels:
            labels = [subtype]
        elif "none" in labels:
            labels.remove("none")
        scores = {n: float(p) for n, p in zip(names, probs)}
        return Instruction(text, self.taxonomy.type_of(subtype), subtype, conf, command, tuple(labels), scores)

    def _with_parts(
        self, kind: str, ins: Instruction, parts: list[tuple[np.ndarray, np.ndarray]], texts: list[str]
    ) -> Instruction:
        if kind == "sequence":
            return self._with_sequence(ins, parts)
        if kind == "correction":
            return self._with_correction(ins, parts)
        return self._with_request(ins, parts, [len(t.split()) for t in texts])

    def _with_request(
        self, ins: Instruction, parts: list[tuple[np.ndarray, np.ndarray]], sentence_words: list[int]
    ) -> Instruction:
        """A scene and a request ("that's my brother, pull up next to him"; "there's a parking bay, stop in it").

        The whole often reads as the scene (``describe``, ``none``), a no-op, though a passenger asked for an
        action. When the whole reads as ``describe`` or ``none`` (not an explanation, ``causal``, which names the
        actions it is about, nor an abstained command or a reward), the most confident sentence that decides an
        action, through the same safety rules, is the instruction; the whole's ``describe`` is kept beside it.
        Measured by leaving phrasing families out (``benchmarks/bench_external_text.py --families``): without
        the word and speed-up limits, sentence fragments ("counting down, three, two, one"; "heads up, merging
        traffic") became commands."""
        if ins.subtype not in (
            "describe",
            "none",
        ):  # an explanation (causal) is left alone: it names actions it is about
            return ins
        best = None
        for (probs, multi), words in zip(parts, sentence_words):
            subtype, conf, cmd = self.decide(probs)
            # a fragment of one or two words ("right", "go on", "three") is no request; and a sentence is never
            # read as a speed-up: accelerating on a guess is the costly error
            if words < 3 or subtype == "speed_up" or not isinstance(cmd, ActionOverride):
                continue
            if best is None or conf > best[0]:
                best = (conf, probs, multi)
        if best is None:
            return ins
        ask = self._instruction(ins.text, best[1], best[2])
        return _part_reading(ask, ins)

    def _with_correction(self, ins: Instruction, parts: list[tuple[np.ndarray, np.ndarray]]) -> Instruction:
        """A remark and its correction ("nice, but a bit slower"): the correction is the command.

        The whole often reads as its remark (praise), a no-op for the car, though the coach asked for an action.
        When the whole is no action, the remark is none either, and the correction decides an action (through
        the same safety rules), the correction is the instruction; the remark's label is kept beside it."""
        if isinstance(ins.command, ActionOverride):
            return ins
        remark, _, remark_cmd = self.decide(parts[0][0])
        if isinstance(remark_cmd, ActionOverride):
            return ins
        fix = self._instruction(ins.text, parts[1][0], parts[1][1])
        if not isinstance(fix.command, ActionOverride):
            return ins
        return _part_reading(fix, ins, remark)

    def _with_sequence(self, ins: Instruction, clauses: list[tuple[np.ndarray, np.ndarray]]) -> Instruction:
        """A compound's clauses (scores of each, in order), each decided like an utterance.

        Every step is kept: when the first clause is an action, it is the instruction's subtype and command
        (labelling rules 10 and 14: the first, immediate command), whatever the whole utterance reads as. The
        whole often leans to its last step ("turn left at the lights and then stop behind the van" reads as
        stop), which would lose the first one. The whole utterance decides only when its first clause is no
        action ("good, then turn left"). Later clauses add only confident actions, and only after an action
        (a reward or a no-op first makes it no sequence to carry out)."""
        if isinstance(self.decide(clauses[0][0])[2], ActionOverride):
            ins = _part_reading(self._instruction(ins.text, clauses[0][0], clauses[0][1]), ins)
        if not isinstance(ins.command, ActionOverride):
            return ins
        then = []
        for p, _m in clauses[1:]:
            _, _, cmd = self.decide(p)
            if isinstance(cmd, ActionOverride):
                then.append(cmd)
        if not then:
            return ins
        if then[0] == ins.command:  # "slow down and then slow down more": one command, held
            then = then[1:]
        return replace(ins, then=tuple(then))


_THEN = re.compile(
    r"(?:\s*[,;.!]\s*|\s+)(?:and\s+)?(?:then|followed by)(?:\s*,)?\s+"
    r"|(?:\s*[,;.!]\s*(?:and\s+)?|\s+and\s+)(?:after that|afterwards)(?:\s*,)?\s+"
    r"|(?:\s*,\s*|\s+)and once you(?:'re| are) [^,]+,\s*",
    re.IGNORECASE,
)
"""Sequence words between two commands. "after that" only after a pause or "and" ("turn right after
that truck" is one command); "and once you're past X," is a step, a bare "once ..." a condition."""


_CONDITION = re.compile(r"\b(?:if|when|whenever|unless|once|as soon as|until)\b[^,.;!?]*$", re.IGNORECASE)


_CORRECTION = re.compile(
    r"^(?P<first>[^,;.!?]{1,40}?)(?:\s*[,;.!]\s*|\s+)(?:and\s+)?(?:but|now|just)\s+(?P<rest>.*[^\W\d_].*)$",
    re.IGNORECASE,
)
"""A short remark, then "but" / "now" / "just" and the rest: "nice, but a bit slower", "good, now speed up"."""


def split_correction(text: str) -> list[str]:
    """Split a remark followed by a correction ("nice, but a bit slower") into its two parts, else ``[]``.

    >>> split_correction("Nice, but a bit slower.")
    ['Nice', 'a bit slower.']
    >>> split_correction("Good job")
    []
    """
    m = _CORRECTION.match(text.strip())
    if not m or not re.search(r"[^\W\d_]", m.group("first")):
        return []
    return [m.group("first").strip(), m.group("rest").strip()]


_BREAK = re.compile(r"\s*[,;:.!?]+\s+|\s+-+\s+")


def split_sentences(text: str) -> list[str]:
    """The comma- and sentence-separated parts of an utterance (2 to 4 of them, each with a word), else ``[]``.

    >>> split_sentences("That's my brother, pull up next to him.")
    ["That's my brother", 'pull up next to him.']
    """
    parts = [p.strip() for p in _BREAK.split(text.strip())]
    parts = [p for p in parts if re.search(r"[^\W\d_]{2}", p)]
    return parts if 2 <= len(parts) <= 4 else []


def _part_reading(part: Instruction, whole: Instruction, *also: str) -> Instruction:
    """A part's reading as the utterance's: its command, with ``also`` and the whole's labels kept beside its own
    (never ``none``), and the whole's hearing."""
    extra = tuple(x for x in (*also, *whole.labels) if x not in part.labels and x != "none")
    return replace(part, labels=part.labels + tuple(dict.fromkeys(extra)), heard=whole.heard)


def _parts_can_change(kind: str, ins: Instruction) -> bool:
    """Whether a correction's or a request's parts can change the whole's reading (so are worth scoring)."""
    if isinstance(ins.command, ActionOverride):
        return False
    return kind == "correction" or ins.subtype in ("describe", "none")


def _parts(text: str) -> tuple[str, list[str]]:
    """The parts the interpreter scores besides the whole: a sequence's clauses, a remark and its correction, or
    the sentences of a scene-and-request ("there's a parking bay, stop in it")."""
    clauses = split_clauses(text)
    if len(clauses) > 1:
        return "sequence", clauses
    correction = split_correction(text)
    if correction:
        return "correction", correction
    sentences = split_sentences(text)
    return ("request", sentences) if sentences else ("", [])


def split_clauses(text: str) -> list[str]:
    """Split a compound instruction at its sequence words ("then", "after that", "followed by").

    >>> split_clauses("Go straight and then take a right.")
    ['Go straight', 'take a right.']
    >>> split_clauses("Turn left. Then speed up.")
    ['Turn left', 'speed up.']
    >>> split_clauses("Then what?")
    ['Then what?']
    """
    parts: list[str] = []
    for p in (p.strip() for p in _THEN.split(text)):
        if parts and _CONDITION.search(parts[-1]):  # "if it's clear then speed up": a condition, not a step
            parts[-1] = f"{parts[-1]} then {p}"
        elif p:
            parts.append(p)
    parts = [p for p in parts if re.search(r"[^\W\d_]", p)]
    return parts if len(parts) > 1 else [text]


def _as_text(raw: Any) -> str:
    if isinstance(raw, str):
        return raw
    if isinstance(raw, (bytes, bytearray, memoryview)):
        return bytes(raw).decode("utf-8", errors="replace")
    return "" if raw is None else repr(raw)


def _whole_word_vocab(encoder_dir: Path) -> set[str] | None:
    """Whole-word entries of the encoder's WordPiece vocabulary: a cheap "is this English?" signal."""
    vocab_file = encoder_dir / "vocab.txt"
    if not vocab_file.is_file():
        return None
    words = {w for w in vocab_file.read_text(encoding="utf-8").split("\n") if w.isalpha() and w.isascii()}
    return words if len(words) > 5000 else None  # a tiny test vocabulary says nothing about English
