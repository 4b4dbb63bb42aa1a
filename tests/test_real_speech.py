"""Real human recordings through the shared command front end (issue 12).

The clips are real people from Speech Commands v0.01 (Warden 2017, CC BY 4.0), in the project's
``shared/realspeech`` folder (``NLI_REALSPEECH`` overrides where it is). They are the data that
counts: these tests fail, not skip, when the folder is missing.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from corpus.speech.audio import SAMPLE_RATE, load_audio

ROOT = Path(__file__).resolve().parents[1]
CLIPS = Path(os.environ.get("NLI_REALSPEECH", ROOT.parent / "shared" / "realspeech"))

# clips whose words are said clearly (checked by ear against the benchmark's table)
CASES = {
    "clips/stop_97f4c236_nohash_2.wav": "stop",
    "clips/left_2f813234_nohash_1.wav": "turn_left",
    "clips/yes_439c84f4_nohash_1.wav": "good",
    "clips/marvin_dabf67d9_nohash_0.wav": None,
    "clips/zero_97f4c236_nohash_2.wav": None,
    "clips/bird_988e2f9a_nohash_0.wav": None,
}


@pytest.fixture(scope="module")
def clips_dir() -> Path:
    if not (CLIPS / "manifest.jsonl").is_file():
        pytest.fail(
            f"{CLIPS}: the real-speech clips are missing (expected shared/realspeech beside the repo, "
            "or set NLI_REALSPEECH)"
        )
    return CLIPS


@pytest.fixture(scope="module")
def interpreter():
    from nli_taxonomy.interpreter import Interpreter

    return Interpreter.from_pretrained(num_threads=1)


@pytest.fixture(scope="module")
def front_end():
    from corpus.speech.frontend import load_front_end

    return load_front_end(cpu_threads=1)


def _gap(s: float) -> np.ndarray:
    return np.zeros(int(s * SAMPLE_RATE), np.float32)


def test_endpointer_finds_every_word_after_digital_silence(clips_dir):
    """Silero's state must not go stale over frames under the floor: before the fix, half of the
    words after a muted stretch were never heard."""
    from corpus.speech.endpointing import StreamingEndpointer

    rows = [json.loads(x) for x in (clips_dir / "manifest.jsonl").read_text().splitlines() if x.strip()][::5]
    parts, spans, t = [_gap(1.2)], [], 1.2
    for r in rows:
        a = load_audio(clips_dir / r["file"])
        parts += [a, _gap(1.2)]
        spans.append((t, t + a.size / SAMPLE_RATE))
        t += a.size / SAMPLE_RATE + 1.2
    audio = np.concatenate(parts)
    ep = StreamingEndpointer()
    utts = [u for i in range(0, audio.size, 1600) for u in ep.feed(audio[i : i + 1600], i / SAMPLE_RATE) if u.final]
    found = sum(any(u.start_s < b + 0.3 and u.end_s > a - 0.3 for u in utts) for a, b in spans)
    assert found >= len(spans) - 1, f"only {found} of {len(spans)} words were endpointed"


@pytest.mark.integration
def test_real_clips_give_their_command_or_none(clips_dir, interpreter, front_end):
    for rel, want in CASES.items():
        ins = interpreter.interpret_heard(front_end.hear(load_audio(clips_dir / rel)))
        got = None if ins.is_noop else ins.subtype
        assert got == want, f"{rel}: heard {ins.text!r} -> {got} ({getattr(ins.command, 'reason', '')})"
        assert ins.heard is not None and ins.heard.hypotheses


@pytest.mark.integration
def test_transcribe_and_live_paths_agree_on_real_clips(clips_dir, interpreter, tmp_path):
    """The same clip gives the same answer through `nli transcribe` and through `nli live`."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_real_speech as bench

    clips = [c for c in bench.load_clips(clips_dir) if str(c.file.relative_to(clips_dir)) in CASES]
    assert len(clips) == len(CASES)
    via_transcribe = bench.transcribe_path(clips, interpreter, tmp_path / "dataset")
    via_live, _ = bench.live_path(clips, interpreter)
    for c, a, b in zip(clips, via_transcribe, via_live):
        assert a.commands == b.commands == ([c.expected] if c.expected else []), (c.word, a, b)
    rows = [
        json.loads(x)
        for f in sorted((tmp_path / "dataset" / "sessions").glob("*/utterances.jsonl"))
        for x in f.read_text().splitlines()
    ]
    assert rows and all(r["hypotheses"] and r["phrases_scored"] and r["text_source"] == "timing pass" for r in rows)
    for r in rows:  # the readings ordered by the recogniser's own score (issue 20)
        lps = [h["logprob"] for h in r["hypotheses"]]
        assert lps == sorted(lps, reverse=True), r["hypotheses"]


@pytest.mark.integration
def test_uncertain_real_speech_never_accelerates(clips_dir, interpreter, front_end):
    """Every command-word clip through the front end: a stop is never applied as a speed-up."""
    for f in sorted((clips_dir / "clips").glob("stop_*.wav")) + sorted((clips_dir / "clips").glob("no_*.wav")):
        ins = interpreter.interpret_heard(front_end.hear(load_audio(f)))
        assert ins.subtype != "speed_up" or ins.is_noop, (f.name, ins)
        assert getattr(ins.command, "throttle_delta", None) is None or ins.command.throttle_delta <= 0


@pytest.mark.integration
def test_real_speech_benchmark_writes_its_report(clips_dir, tmp_path):
    sub = tmp_path / "clips"
    (sub / "clips").mkdir(parents=True)
    lines = []
    for rel in list(CASES)[1:5]:  # left, yes, marvin, zero
        (sub / rel).write_bytes((clips_dir / rel).read_bytes())
        lines.append(json.dumps({"file": rel, "word": Path(rel).name.split("_")[0]}))
    (sub / "manifest.jsonl").write_text("\n".join(lines) + "\n")
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_real_speech as bench

    assert (
        bench.main(
            [
                "--clips",
                str(sub),
                "--out",
                str(tmp_path / "out"),
                "--paths",
                "live",
                "--half",
                "all",
                "--synthetic-voices",
                "espeak:en-us",
                "--snr",
                "10",
            ]
        )
        == 0
    )
    res = json.loads((tmp_path / "out" / "real_speech.json").read_text())
    live = res["paths"]["live"]
    assert (live["command_n"], live["command_right"], live["noncommand_n"], live["false_triggers"]) == (2, 2, 2, 0)
    assert "CC BY 4.0" in (tmp_path / "out" / "real_speech.md").read_text()
    assert res["synthetic"]["live"]["command_n"] == 2  # the same words in a TTS voice
    noisy = res["conditions"]["10 dB SNR"]["live"]  # the same clips in car noise, every figure again
    assert noisy["command_n"] == 2 and noisy["endpointing"]["words"] == 4
    assert "10 dB SNR, live" in (tmp_path / "out" / "real_speech.md").read_text()


def test_the_speaker_split_is_disjoint_and_covers_the_folder(clips_dir):
    """Tune on one half, report the other (issue 20): no speaker in both, every clip in one."""
    import tomllib

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_real_speech as bench

    split = tomllib.loads(bench.SPLIT.read_text())
    assert not set(split["tune"]) & set(split["check"])
    clips = bench.load_clips(clips_dir)
    tune, check = bench.select_half(clips, "tune"), bench.select_half(clips, "check")
    assert len(tune) + len(check) == len(clips)
    assert {bench.speaker_of(c.file) for c in tune}.isdisjoint(bench.speaker_of(c.file) for c in check)
    for half in (tune, check):  # each half holds every driving command word
        assert {c.word for c in half} >= {"left", "right", "go", "stop"}


def test_car_noise_is_seeded_and_at_the_asked_snr(clips_dir):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_real_speech as bench

    clips = bench.load_clips(clips_dir)[:3]
    a = bench.with_noise(clips, 10.0, 0, [clips[0].load()])
    b = bench.with_noise(clips, 10.0, 0, [clips[0].load()])
    assert all(np.array_equal(x.audio, y.audio) for x, y in zip(a, b))
    for c, noisy in zip(clips, a):
        clean = c.load()
        noise = noisy.audio - clean
        snr = 20 * np.log10(bench.speech_rms(clean) / np.sqrt(np.mean(noise.astype(np.float64) ** 2)))
        assert abs(snr - 10.0) < 1.0, snr


def test_endpointer_can_drop_a_murmur_at_the_noise_level(clips_dir):
    """EndpointerOptions.min_snr_db (issue 20, off by default): a word said over the cabin noise is
    kept, the same word murmured at the noise level is dropped; with the option off both are heard."""
    from corpus.speech.endpointing import EndpointerOptions, StreamingEndpointer

    word = load_audio(clips_dir / "clips" / "stop_988e2f9a_nohash_0.wav")
    rng = np.random.default_rng(0)
    noise_rms = 0.01
    frames = word[: word.size // 512 * 512].reshape(-1, 512)
    level = np.percentile(np.sqrt((frames.astype(np.float64) ** 2).mean(axis=1)), 90)  # the word's loud frames
    loud = word / level * noise_rms * 10 ** (15 / 20)
    quiet = word / level * noise_rms * 10 ** (-3 / 20)
    track = np.concatenate(
        [
            np.zeros(int(3.0 * SAMPLE_RATE)),
            loud,
            np.zeros(int(1.5 * SAMPLE_RATE)),
            quiet,
            np.zeros(int(1.5 * SAMPLE_RATE)),
        ]
    ).astype(np.float32)
    track += (rng.standard_normal(track.size) * noise_rms).astype(np.float32)

    def utterances(opts):
        ep = StreamingEndpointer(opts)
        got = [u for i in range(0, track.size, 1600) for u in ep.feed(track[i : i + 1600], i / SAMPLE_RATE) if u.final]
        return got + [u for u in ep.flush(track.size / SAMPLE_RATE)], ep

    quiet_at = 3.0 + word.size / SAMPLE_RATE + 1.5
    gated, ep = utterances(EndpointerOptions(min_snr_db=6.0))
    assert any(3.0 <= u.start_s < quiet_at for u in gated), [(u.start_s, u.end_s) for u in gated]
    assert not any(u.start_s >= quiet_at - 0.2 for u in gated) and ep.dropped_quiet >= 1
    assert EndpointerOptions().min_snr_db is None
    with pytest.raises(ValueError, match="min_snr_db"):
        EndpointerOptions(min_snr_db=-3.0)
