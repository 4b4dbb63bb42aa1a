"""Spoken coach tracks for tests, benchmarks and the demo: held-out utterances through TTS, with
silences between, and the gold time span of each.

The RL coach speaks only the corpus's TEST split (COMMON rules); so do these tracks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from corpus.speech.audio import SAMPLE_RATE


@dataclass(frozen=True)
class SpokenCommand:
    text: str
    label: str
    start_s: float
    """voiced start on the track clock"""
    end_s: float
    """voiced end (TTS silence trimmed)"""


def test_split_commands(
    n: int, *, min_words: int = 1, max_words: int = 7, actionable_only: bool = True, seed: int = 0
) -> list[tuple[str, str]]:
    """``n`` (text, label) pairs from the corpus test split, one label after another (round robin over
    the actionable subtypes, so a short track still covers actions and rewards)."""
    from corpus.instructions import load_instruction_records
    from nli_taxonomy import load_taxonomy

    tax = load_taxonomy()
    wanted = tax.actionable_ids() if actionable_only else tax.label_names
    recs = load_instruction_records()["test"]
    rng = np.random.default_rng(seed)
    by_label: dict[str, list[str]] = {lab: [] for lab in wanted}
    for r in recs:
        k = len(r.text.split())
        if r.label in by_label and min_words <= k <= max_words and len(r.labels) == 1:
            by_label[r.label].append(r.text)
    for lab in by_label:
        rng.shuffle(by_label[lab])
    out: list[tuple[str, str]] = []
    i = 0
    labels = [lab for lab in wanted if by_label[lab]]
    if not labels:
        raise ValueError("the corpus test split has no utterances of the wanted subtypes")
    while len(out) < n:
        lab = labels[i % len(labels)]
        pool = by_label[lab]
        out.append((pool[(i // len(labels)) % len(pool)], lab))
        i += 1
    return out


def synthesize_track(
    items: list[tuple[str, str]],
    *,
    gap_s: float = 1.5,
    lead_s: float = 0.5,
    voice: str = "espeak:en-us",
    rate_wpm: int = 160,
    min_s: float = 0.0,
    max_s: float = 99.0,
) -> tuple[np.ndarray, list[SpokenCommand]]:
    """TTS each ``(text, label)``, trim its silences, and join them with ``gap_s`` of silence.

    Utterances whose voiced length falls outside ``[min_s, max_s]`` are skipped.
    """
    from corpus.tts import synthesize, voiced_extent

    parts = [np.zeros(int(lead_s * SAMPLE_RATE), np.float32)]
    pos = lead_s
    spans: list[SpokenCommand] = []
    for text, label in items:
        a = synthesize(text, voice=voice, rate_wpm=rate_wpm)
        s, e = voiced_extent(a)
        a = a[int(s * SAMPLE_RATE) : int(e * SAMPLE_RATE)]
        d = a.size / SAMPLE_RATE
        if not min_s <= d <= max_s:
            continue
        spans.append(SpokenCommand(text, label, pos, pos + d))
        parts += [a, np.zeros(int(gap_s * SAMPLE_RATE), np.float32)]
        pos += d + gap_s
    return np.concatenate(parts).astype(np.float32), spans
