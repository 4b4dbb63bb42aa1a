"""What a speech recogniser heard in one utterance, in the form the interpreter weighs (issue 12).

A recogniser is not sure of what it heard: "stop" said quickly can come out as "start" or "stuff".
Rather than hand the classifier one string, the speech front end (:mod:`corpus.speech.frontend`) hands it
the recogniser's n-best readings with their log probabilities, and
:meth:`nli_taxonomy.interpreter.Interpreter.interpret_heard` classifies every reading and averages
the class probabilities, weighted by how likely the recogniser found each reading. A clip the
recogniser is unsure of then gives a spread-out distribution, which the abstention and the
taxonomy's safety rules act on, instead of a confident wrong command.

This module sits below the speech code: it imports nothing but numpy.

>>> h = Heard((Hypothesis("Stop.", -1.0), Hypothesis("Start.", -2.5)))
>>> h.text
'Stop.'
>>> [round(float(w), 3) for w in h.weights()]
[0.818, 0.182]
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Hypothesis:
    """One reading of an utterance: its text and the recogniser's total log probability (natural log)."""

    text: str
    logprob: float = 0.0
    source: str = field(default="", compare=False)
    """Where the reading came from: ``free`` (the recogniser's own decoding), ``phrase`` (a taxonomy
    phrase the front end scored against the audio), ``""`` (unknown)."""

    def to_dict(self) -> dict:
        return {"text": self.text, "logprob": round(float(self.logprob), 4)}


@dataclass(frozen=True)
class Heard:
    """A recogniser's readings of one utterance, best first, and its no-speech probability.

    ``engine`` names the recogniser (and its options) that produced them, for the record.
    """

    hypotheses: tuple[Hypothesis, ...] = ()
    no_speech_prob: float = 0.0
    engine: str = ""
    phrases_scored: bool = False
    """The front end scored the taxonomy's ``spoken`` phrases against this audio (issue 20): the
    phrases absent from ``hypotheses`` were pruned as far from it, so an acoustic safety rule may
    read their absence as "the audio does not sound like them"."""
    temperature: float = field(default=1.0, compare=False)
    """Softens (> 1) or sharpens (< 1) the weights: ``softmax(logprob / temperature)``."""

    @classmethod
    def from_text(cls, text: str, engine: str = "text") -> "Heard":
        """A single certain reading (typed text, or a recogniser that gives no alternatives)."""
        return cls((Hypothesis(text, 0.0),), 0.0, engine)

    @property
    def text(self) -> str:
        """The best reading ('' when nothing was heard)."""
        return self.hypotheses[0].text if self.hypotheses else ""

    def weights(self) -> np.ndarray:
        """Posterior weight of each reading within the n-best: ``softmax(logprob / temperature)``."""
        if not self.hypotheses:
            return np.zeros(0)
        lp = np.array([h.logprob for h in self.hypotheses], dtype=np.float64) / max(self.temperature, 1e-6)
        lp = np.where(np.isfinite(lp), lp, -np.inf)  # a NaN score says nothing for its reading
        if not np.isfinite(lp).any():
            return np.full(lp.size, 1.0 / lp.size)  # no usable scores: the readings weigh the same
        w = np.exp(lp - lp.max())
        return w / w.sum()

    def to_dict(self) -> dict:
        return {
            "hypotheses": [h.to_dict() for h in self.hypotheses],
            "no_speech_prob": round(float(self.no_speech_prob), 4),
            "engine": self.engine,
            "phrases_scored": self.phrases_scored,
        }
