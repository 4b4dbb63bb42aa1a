"""Segmentation, frame alignment and sync-tone detection on synthetic inputs with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from corpus.align import NO_VIDEO, align_to_frames, frame_at
from corpus.speech.audio import SAMPLE_RATE
from corpus.speech.stt import Word
from corpus.sync import detect_sync_tone, sync_tone
from corpus.speech.vad import SileroVad, VadOptions, regions_from_probs, split_at_word_pauses

FRAME = 0.032


def _probs(spans, total_s):
    p = np.zeros(int(total_s / FRAME))
    for s, e in spans:
        p[int(s / FRAME) : int(e / FRAME)] = 0.9
    return p


def test_regions_respect_min_silence_min_speech_and_padding():
    p = _probs([(1.0, 2.0), (2.2, 3.0), (5.0, 5.1), (6.0, 7.0)], 8.0)
    opts = VadOptions(min_silence_ms=300, min_speech_ms=200, speech_pad_ms=50)
    r = regions_from_probs(p, opts, duration_s=8.0)
    # the 0.2 s pause is shorter than min_silence: merged; the 0.1 s blip is dropped
    assert len(r) == 2
    assert abs(r[0].start_s - (1.0 - 0.05)) < FRAME + 1e-6 and abs(r[0].end_s - (3.0 + 0.05)) < FRAME + 1e-6
    assert abs(r[1].start_s - 5.95) < FRAME + 1e-6
    # shorter min_silence splits the merged region
    r2 = regions_from_probs(p, VadOptions(min_silence_ms=100, min_speech_ms=200, speech_pad_ms=50), 8.0)
    assert len(r2) == 3
    # ordered, non-overlapping, inside the clip
    for a, b in zip(r2, r2[1:]):
        assert a.end_s <= b.start_s
    assert r2[0].start_s >= 0 and r2[-1].end_s <= 8.0


def test_padding_never_crosses_the_clip_or_the_neighbour():
    p = _probs([(0.0, 1.0), (1.4, 2.0)], 2.0)
    r = regions_from_probs(p, VadOptions(min_silence_ms=200, speech_pad_ms=500), duration_s=2.0)
    assert r[0].start_s == 0.0 and r[-1].end_s <= 2.0
    assert r[0].end_s <= r[1].start_s


def test_vad_options_are_validated():
    with pytest.raises(ValueError, match="threshold"):
        VadOptions(threshold=1.5)
    with pytest.raises(ValueError, match="min_silence_ms"):
        VadOptions(min_silence_ms=-1)


def _words(times):
    return [Word(f"w{i}", s, e, 0.9) for i, (s, e) in enumerate(times)]


def test_long_region_is_split_at_the_longest_word_pauses():
    ws = _words([(0, 0.4), (0.5, 0.9), (1.0, 1.4), (2.4, 2.8), (2.9, 3.3), (3.4, 3.8), (5.0, 5.4), (5.5, 6.0)])
    parts = split_at_word_pauses(ws, max_utterance_s=2.5, min_word_pause_ms=150)
    assert [len(p) for p in parts] == [3, 3, 2]  # cut at the 1.0 s and 1.2 s pauses
    assert split_at_word_pauses(ws, max_utterance_s=10, min_word_pause_ms=150) == [ws]
    # no pause long enough: stays whole
    assert split_at_word_pauses(ws, max_utterance_s=1, min_word_pause_ms=5000) == [ws]


def test_silero_finds_tts_speech_and_nothing_in_noise():
    from corpus_helpers import speech

    vad = SileroVad()
    rng = np.random.default_rng(0)
    noise = (0.003 * rng.normal(size=SAMPLE_RATE * 4)).astype(np.float32)
    assert vad.regions(noise) == []
    a = noise.copy()
    s = speech("You need to slow down.")
    a[SAMPLE_RATE : SAMPLE_RATE + s.size] += s
    r = vad.regions(a)
    assert len(r) == 1
    assert abs(r[0].start_s - 1.0) < 0.12 and abs(r[0].end_s - (1.0 + s.size / SAMPLE_RATE)) < 0.2


def test_align_to_frames_constant_and_variable_frame_rate():
    ft = np.arange(100) / 10.0
    span = align_to_frames(1.05, 2.34, ft, reaction_lag_s=0.5)
    assert (span.start_frame, span.end_frame, span.reaction_frame) == (10, 23, 5)
    # exactly on a frame time shows that frame
    assert frame_at(3.0, ft) == 30
    # before the first frame / after the last: clamped
    assert align_to_frames(0.1, 20.0, ft, reaction_lag_s=1.0).reaction_frame == 0
    assert align_to_frames(0.1, 20.0, ft).end_frame == 99
    # variable frame rate: a 1 s freeze between frames 2 and 3
    vfr = np.array([0.0, 0.1, 0.2, 1.2, 1.3])
    assert align_to_frames(0.9, 1.25, vfr, 0.0) == type(span)(2, 3, 2)
    assert align_to_frames(1.0, 2.0, None) == NO_VIDEO
    with pytest.raises(ValueError, match="before it starts"):
        align_to_frames(2.0, 1.0, ft)


@pytest.mark.parametrize("seed", range(6))
def test_sync_tone_onset_is_found_to_a_few_ms_among_speech_and_noise(seed):
    from corpus_helpers import speech

    rng = np.random.default_rng(seed)
    offset = float(rng.uniform(1.0, 4.0))
    n = SAMPLE_RATE * 7
    a = (0.01 * rng.normal(size=n)).astype(np.float32)
    s = speech("Take a right.")
    a[: s.size] += 0.5 * s  # speech before the tone (and noise) must not fool it
    a[int(5.5 * SAMPLE_RATE) : int(5.5 * SAMPLE_RATE) + s.size] += s
    i = int(round(offset * SAMPLE_RATE))
    tone = sync_tone(amplitude=float(rng.uniform(0.05, 0.6)))
    a[i : i + tone.size] += tone
    r = detect_sync_tone(a)
    assert r is not None and r.method == "sync_tone"
    assert abs(r.offset_s - offset) < 0.005


def test_no_sync_tone_in_speech_and_noise():
    from corpus_helpers import speech

    rng = np.random.default_rng(1)
    a = (0.01 * rng.normal(size=SAMPLE_RATE * 5)).astype(np.float32)
    for k, t in enumerate(("Take a right.", "You need to slow down.")):
        s = speech(t)
        a[SAMPLE_RATE * 2 * k : SAMPLE_RATE * 2 * k + s.size] += s
    assert detect_sync_tone(a) is None
