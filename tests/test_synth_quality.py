"""`nli corpus synth` (real highway-env video + TTS coach) and `nli corpus report` on its output."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    from typer.testing import CliRunner

    from nli_coach.cli import app

    out = tmp_path_factory.mktemp("synth")
    res = CliRunner().invoke(
        app,
        [
            "corpus",
            "synth",
            "--out",
            str(out),
            "--sessions",
            "1",
            "--duration",
            "14",
            "--seed",
            "3",
            "--level",
            "non_trained",
            "--voice",
            "espeaklib:en-us",
        ],
        catch_exceptions=False,
    )
    assert res.exit_code == 0, res.output
    return out


def test_synth_writes_video_audio_gold_from_the_test_split_only(synth_dir):
    from corpus.speech.audio import SAMPLE_RATE, load_audio
    from corpus.instructions import load_instruction_corpus
    from corpus.sync import detect_sync_tone
    from corpus.video import read_frame_times

    m = json.loads((synth_dir / "manifest.json").read_text())
    (entry,) = m["sessions"]
    assert entry["training_level"] == "non_trained" and entry["offset_s"] is None
    gold = json.loads((synth_dir / entry["gold"]).read_text())
    frames = read_frame_times(synth_dir / entry["video"])
    assert len(frames) == gold["n_frames"] == 140 and np.allclose(np.diff(frames), 0.1)
    audio = load_audio(synth_dir / entry["audio"])
    tone = detect_sync_tone(audio)
    assert tone is not None and abs(tone.offset_s - gold["offset_s"]) < 0.005
    utts = gold["utterances"]
    assert len(utts) >= 3
    test = load_instruction_corpus()["test"]
    names = test.features["label"].names
    test_by_text = {}
    for r in test:
        test_by_text.setdefault(r["text"], set()).add(names[r["label"]])
    prev_end = 0.0
    for u in utts:
        assert u["label"] in test_by_text[u["text"]]  # held-out text with its own label
        assert prev_end <= u["event_s"] < u["start_s"] < u["end_s"] <= 14.0
        assert 0.35 <= u["start_s"] - u["event_s"] <= 1.6  # a human-like reaction delay
        assert u["start_frame"] == int(np.floor(u["start_s"] * 10 + 1e-9))
        prev_end = u["end_s"]
        # the speech is really in the audio where the gold says
        i = int((gold["offset_s"] + u["start_s"]) * SAMPLE_RATE)
        j = int((gold["offset_s"] + u["end_s"]) * SAMPLE_RATE)
        assert np.sqrt(np.mean(audio[i:j] ** 2)) > 3 * np.sqrt(np.mean(audio[: int(0.4 * SAMPLE_RATE)] ** 2))
    cfg = json.loads((synth_dir / "synth_config.json").read_text())
    assert cfg["seed"] == 3 and cfg["voices_used"] == ["espeaklib:en-us"]


def test_same_seed_same_session(tmp_path):
    from corpus.synth import SynthConfig, synth_sessions

    cfg = SynthConfig(sessions=1, duration_s=6, seed=5, levels=("mid_trained",), voices=("espeaklib:en-us",))
    a = json.loads((synth_sessions(cfg, tmp_path / "a").parent / "synth-00-mid_trained" / "gold.json").read_text())
    b = json.loads((synth_sessions(cfg, tmp_path / "b").parent / "synth-00-mid_trained" / "gold.json").read_text())
    assert a == b


def test_synth_config_is_validated():
    from corpus.synth import SynthConfig

    with pytest.raises(ValueError, match="levels"):
        SynthConfig(levels=("expert",))
    with pytest.raises(ValueError, match="duration_s"):
        SynthConfig(duration_s=1)


@pytest.mark.integration
def test_report_on_transcribed_synthetic_session(synth_dir, tmp_path):
    from corpus.pipeline import TranscribeConfig, run_pipeline
    from corpus.quality import write_report
    from corpus.session import Manifest

    ds = tmp_path / "ds"
    results = run_pipeline(Manifest.load(synth_dir / "manifest.json"), ds, TranscribeConfig(workers=1))
    assert [r.status for r in results] == ["done"]
    report = write_report(ds, synth_dir, tmp_path / "report", classify=False)
    m = json.loads((tmp_path / "report" / "metrics.json").read_text())
    assert m["segmentation_recall"] >= 0.75 and m["segmentation_precision"] >= 0.75
    assert m["boundary_median_ms"] < 150 and m["sync_error_ms_max"] < 5
    assert m["frame_error_known_offset_mean"] <= 1.0
    assert m["wer"] is not None and m["wer"] < 0.5
    text = report.read_text()
    assert "| WER (all text) |" in text and "boundary_error.png" in text
    for png in ("boundary_error.png", "wer_by_session.png", "timeline.png"):
        assert (tmp_path / "report" / png).stat().st_size > 1000


def test_match_utterances_is_one_to_one_by_overlap():
    from corpus.quality import match_utterances

    gold = [{"start_s": 1.0, "end_s": 2.0}, {"start_s": 3.0, "end_s": 4.0}]
    pred = [{"start_s": 1.1, "end_s": 2.1}, {"start_s": 1.9, "end_s": 3.2}, {"start_s": 3.0, "end_s": 3.9}]
    assert match_utterances(pred, gold) == [(0, 0), (2, 1)]


def test_classification_section_compares_gold_and_asr_text(monkeypatch):
    """The end-to-end accuracy arithmetic, with a stand-in interpreter (the real one is tested by its owner)."""
    import types

    import nli_taxonomy.interpreter as interp_mod

    from corpus.quality import _classification

    class Fake:
        @classmethod
        def from_pretrained(cls):
            return cls()

        def interpret_batch(self, texts):
            return [types.SimpleNamespace(subtype="turn_left" if "left" in t else "stop") for t in texts]

    monkeypatch.setattr(interp_mod, "Interpreter", Fake)
    pairs = [("turn left", "turn left", "turn_left"), ("go left", "go lift", "turn_left"), ("stop", "stop", "stop")]
    missed = [("left now", "turn_left")]
    c = _classification(pairs, missed)
    assert c["accuracy_gold_text"] == 1.0 and c["accuracy_gold_text_matched"] == 1.0
    assert abs(c["accuracy_asr_text_matched"] - 2 / 3) < 1e-9
    assert abs(c["accuracy_end_to_end"] - 2 / 4) < 1e-9  # the missed utterance counts as wrong
    assert abs(c["stt_cost_points"] - 100 / 3) < 1e-6
