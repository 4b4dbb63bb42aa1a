"""The taxonomy's command phrases scored against real audio by Whisper itself (issue 20).

Real people (Speech Commands v0.01, Warden 2017, CC BY 4.0; ``shared/realspeech``) and the bundled
``tiny.en``: the forced-decoding scores must rank the word said above the other phrases, leave
non-command words far above every phrase, not depend on what else is in the batch, and order the
front end's readings.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from corpus.speech.audio import load_audio
from corpus.speech.commands import normalise

ROOT = Path(__file__).resolve().parents[1]
CLIPS = Path(os.environ.get("NLI_REALSPEECH", ROOT.parent / "shared" / "realspeech")) / "clips"


@pytest.fixture(scope="module")
def front_end():
    from corpus.speech.frontend import load_front_end

    if not CLIPS.is_dir():
        pytest.fail(f"{CLIPS}: the real-speech clips are missing (expected shared/realspeech beside the repo)")
    return load_front_end(cpu_threads=1)


def _encoded(fe, audio):
    fe.hear(audio)  # leaves the encoder output of the phrase window behind
    return fe._encoded_np


def test_normalise_is_the_key_readings_share():
    assert normalise("Stop!") == normalise(" stop.") == "stop"
    assert normalise("Go... GO!") == "go go" and normalise("...") == ""


@pytest.mark.integration
@pytest.mark.parametrize(
    "clip, word",
    [
        ("stop_988e2f9a_nohash_0.wav", "stop"),
        ("left_439c84f4_nohash_1.wav", "left"),
        ("go_563aa4e6_nohash_2.wav", "go"),
        ("right_b87bdb22_nohash_1.wav", "right"),
    ],
)
def test_the_word_said_scores_highest_of_all_phrases(front_end, clip, word):
    enc = _encoded(front_end, load_audio(CLIPS / clip))
    scores = front_end._scorer.score(enc, list(front_end.phrases), prunable=frozenset())
    assert max(scores, key=scores.get) == word, sorted(scores.items(), key=lambda kv: -kv[1])[:4]


@pytest.mark.integration
def test_a_non_command_word_scores_far_above_every_phrase(front_end):
    heard = front_end.hear(load_audio(CLIPS / "marvin_bf8d5617_nohash_0.wav"))
    best, phrases = heard.hypotheses[0], [h for h in heard.hypotheses if h.source == "phrase"]
    assert normalise(best.text) == "marvin" and best.source == "free"
    assert all(h.logprob < best.logprob - 5.0 for h in phrases)


@pytest.mark.integration
def test_scores_do_not_depend_on_the_rest_of_the_batch(front_end):
    enc = _encoded(front_end, load_audio(CLIPS / "stop_988e2f9a_nohash_0.wav"))
    alone = front_end._scorer.score(enc, ["stop"], prunable=frozenset())["stop"]
    batch = front_end._scorer.score(enc, ["marvin", "take a left", "stop", "go"], prunable=frozenset())["stop"]
    assert alone == pytest.approx(batch, abs=1e-3)
    assert alone <= 0.0 and np.isfinite(alone)


@pytest.mark.integration
def test_readings_are_ordered_by_the_recognisers_own_score(front_end):
    for clip in ("stop_988e2f9a_nohash_0.wav", "no_439c84f4_nohash_1.wav", "five_563aa4e6_nohash_2.wav"):
        heard = front_end.hear(load_audio(CLIPS / clip))
        lps = [h.logprob for h in heard.hypotheses]
        assert lps == sorted(lps, reverse=True) and heard.text == heard.hypotheses[0].text
        assert len({normalise(h.text) for h in heard.hypotheses}) == len(heard.hypotheses)  # merged by words


def test_front_end_key_names_the_phrases():
    from dataclasses import replace

    from corpus.speech.frontend import front_end_key
    from nli_taxonomy.taxonomy import load_taxonomy

    tax = load_taxonomy()
    fewer = replace(
        tax,
        types=tuple(replace(t, subtypes=tuple(replace(s, spoken=s.spoken[:1]) for s in t.subtypes)) for t in tax.types),
    )
    assert front_end_key(taxonomy=tax) != front_end_key(taxonomy=fewer)
    assert front_end_key(taxonomy=tax) == front_end_key()


@pytest.mark.integration
def test_a_failed_scoring_keeps_what_free_decoding_heard(front_end, monkeypatch):
    def broken(*a, **k):
        raise RuntimeError("forced decoding returned 2 steps for 3 tokens")

    monkeypatch.setattr(front_end._scorer, "score", broken)
    heard = front_end.hear(load_audio(CLIPS / "stop_988e2f9a_nohash_0.wav"))
    assert heard.hypotheses and not heard.phrases_scored
    assert all(h.source == "free" for h in heard.hypotheses) and normalise(heard.text) == "stop"
