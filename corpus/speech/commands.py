"""The taxonomy's command phrases scored against the audio by the recogniser itself (issue 20).

Free decoding (a beam over every English sentence) loses short commands to acoustic neighbours:
"stop" comes out as "Start." or "Dop.", "left" as "Let's". The recogniser still knows better: the
log-likelihood Whisper gives the words "stop" for the same audio, under forced decoding, is often
within a nat or two of the reading the beam chose. :class:`PhraseScorer` computes that likelihood
for any text, in one batched decoder call over a prefix trie:

    log p(text | audio) = sum_k log p(token_k | tokens_<k, audio) + log p(end | text, audio)

where ``end`` is the end of the utterance or a sentence mark. A text is scored in its capitalised
and lower-case forms; the likelier form after the first decoder step is kept.

The front end (:mod:`corpus.speech.frontend`) rescores every free reading with it and adds the
taxonomy's ``spoken`` phrases (``taxonomy.toml``, never a list in code), so the interpreter weighs
readings whose scores mean the same thing: "Marvin" scores far above every phrase and stays
``none``; a "stop" misread as "start" keeps its near score, and the taxonomy's acoustic safety
rules (``[safety]`` ``heard_near_nats``) act on it.

Cost: one decoder step per trie node, batched; phrases whose first token already scores far below
the best first token are pruned after the first step (``prune_nats``), except those of the
subtypes a safety rule watches, which are always scored.

>>> scorer = PhraseScorer(whisper_model, tokenizer)          # doctest: +SKIP
>>> scorer.score(encoded, ["stop", "start", "marvin"])       # doctest: +SKIP
{'stop': -1.4, 'start': -3.9, 'marvin': -15.6}
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from nli_taxonomy.config_base import ConfigBase

END_MARKS = (".", "!", "?", ",", "...")
"""Tokens that may end a spoken command besides end-of-text (their probabilities are summed)."""


def normalise(text: str) -> str:
    """The words of a reading, lower case, without punctuation: the key two readings share.

    >>> normalise("Go... GO!")
    'go go'
    """
    return " ".join(re.findall(r"[a-z0-9']+", text.lower()))


def canonical(key: str) -> str:
    """A phrase as Whisper writes an utterance: capitalised, with a full stop.

    >>> canonical("slow down")
    'Slow down.'
    """
    return key[:1].upper() + key[1:] + "."


@dataclass(frozen=True)
class ScorerOptions(ConfigBase):
    """How phrases are scored (all in nats, natural-log units of Whisper's probabilities)."""

    prune_nats: float = 6.0
    """After the first decoder step, a phrase whose first token scores this far below the best first
    token of any scored text is dropped (its whole score can only be lower)."""
    watched_prune_nats: float = 8.0
    """The same for the phrases a safety rule watches ("stop"): pruned only when far out of reach."""
    max_batch: int = 64
    """Trie nodes decoded in one call at most."""

    def validate(self) -> None:
        if not self.prune_nats > 0:
            raise ValueError(f"ScorerOptions.prune_nats must be > 0, got {self.prune_nats}")
        if self.max_batch < 1:
            raise ValueError(f"ScorerOptions.max_batch must be >= 1, got {self.max_batch}")


def _log_softmax(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    m = x.max()
    return x - (m + np.log(np.exp(x - m).sum()))


class PhraseScorer:
    """Forced-decoding log-likelihoods of texts under a CTranslate2 Whisper model, given its encoder output.

    Args:
        model: a ``ctranslate2.models.Whisper``.
        tokenizer: the faster-whisper ``Tokenizer`` of that model.
        options: :class:`ScorerOptions`.
    """

    def __init__(self, model, tokenizer, options: ScorerOptions | None = None) -> None:
        self.model = model
        self.tok = tokenizer
        self.options = options or ScorerOptions()
        self.start = list(tokenizer.sot_sequence) + [tokenizer.no_timestamps]
        ends = {tokenizer.eot}
        for mark in END_MARKS:
            ids = tokenizer.encode(mark)
            if len(ids) == 1:
                ends.add(ids[0])
        self.end_ids = np.array(sorted(ends))
        self._variants: dict[str, tuple[tuple[int, ...], ...]] = {}

    def variants(self, text: str) -> tuple[tuple[int, ...], ...]:
        """Token sequences of a text's spoken forms: " Stop" and " stop" (cached)."""
        key = normalise(text)
        if key not in self._variants:
            forms = {" " + key[:1].upper() + key[1:], " " + key}
            self._variants[key] = tuple(sorted(tuple(self.tok.encode(f)) for f in forms if f.strip()))
        return self._variants[key]

    def score(
        self,
        encoded: np.ndarray,
        texts: list[str],
        *,
        always: set[str] | frozenset[str] = frozenset(),
        prunable: set[str] | frozenset[str] | None = None,
    ) -> dict[str, float]:
        """``{normalised text: log p(text | audio)}`` for the texts that survive pruning.

        Args:
            encoded: the encoder output for one utterance, ``(1, frames, d_model)`` float32.
            texts: readings and phrases to score (duplicates after normalising count once).
            always: normalised texts never pruned (the phrases a safety rule watches).
            prunable: normalised texts that may be pruned (default: all but ``always``); the others
                (free readings) are always scored.
        """
        keys = list(dict.fromkeys(k for k in (normalise(t) for t in texts) if k))
        if not keys:
            return {}
        first = self._forced(encoded, [()])[0][0]  # p(first token | audio): prunes most phrases
        # one spoken form per text: the case whose first token is likelier (the other adds little)
        form = {k: max(self.variants(k), key=lambda v: first[v[0]]) for k in keys}
        best = max(first[v[0]] for v in form.values())
        o = self.options
        kept = [
            k
            for k in keys
            if (prunable is not None and k not in prunable)
            or first[form[k][0]] >= best - (o.watched_prune_nats if k in always else o.prune_nats)
        ]
        seqs = sorted({form[k] for k in kept})
        logp: dict[tuple[int, ...], float] = {}
        for i in range(0, len(seqs), o.max_batch):
            batch = seqs[i : i + o.max_batch]
            for v, steps in zip(batch, self._forced(encoded, batch)):
                lp = sum(float(steps[j][v[j]]) for j in range(len(v)))
                logp[v] = lp + float(np.logaddexp.reduce(steps[len(v)][self.end_ids]))
        return {k: logp[form[k]] for k in kept}

    def _forced(self, encoded: np.ndarray, seqs: list[tuple[int, ...]]) -> list[list[np.ndarray]]:
        """Per sequence, the next-token log distributions at each of its positions and one past its end.

        One batched decoder call: CTranslate2 forces the prompt's tokens after the start sequence and
        returns the logits of every forced step; each sequence is forced with an end-of-text token more,
        whose step holds the end distribution and ends the decoding there. (``max_length`` is
        generous: CTranslate2 counts it in a way that can cut the forced tokens short; the forced
        end-of-text stops every sequence anyway.)"""
        import ctranslate2

        n = len(seqs)
        feats = ctranslate2.StorageView.from_array(np.ascontiguousarray(np.repeat(encoded, n, axis=0)))
        longest = max(len(v) for v in seqs)
        res = self.model.generate(
            feats,
            [self.start + list(v) + [self.tok.eot] for v in seqs],
            beam_size=1,
            max_length=len(self.start) + 2 * longest + 8,
            return_logits_vocab=True,
            suppress_blank=False,
            suppress_tokens=[],
        )
        out = []
        for v, r in zip(seqs, res):
            steps = [_log_softmax(np.asarray(x, dtype=np.float64)) for x in r.logits[0][: len(v) + 1]]
            if len(steps) < len(v) + 1:  # cannot happen with max_length above; fail loudly, never mis-score
                raise RuntimeError(f"forced decoding returned {len(steps)} steps for {len(v)} tokens")
            out.append(steps)
        return out
