"""The session -> utterance-dataset job end to end on real audio/video (bundled Whisper tiny.en), plus its
pure steps. Bad sessions fail by name, the rest go on, finished sessions are skipped on re-runs."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from corpus.speech.audio import SAMPLE_RATE, write_wav
from corpus.pipeline import pack_regions, region_utterances
from corpus.schema import UTTERANCE_COLUMNS
from corpus.session import write_manifest
from corpus.speech.stt import Word
from corpus.speech.vad import SpeechRegion, VadOptions
from corpus_helpers import TEXTS, make_session, write_video

os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def test_pack_regions_fills_windows_and_cuts_monologues():
    regs = [SpeechRegion(i * 10.0, i * 10.0 + 8.0) for i in range(5)]
    wins = pack_regions(regs, 60.0, pad_s=0.1, window_s=28.0, gap_s=0.3)
    assert [len(w) for w in wins] == [3, 2]
    assert sum(b - a for _, a, b in wins[0]) + 0.3 * 2 <= 28.0
    long = pack_regions([SpeechRegion(0.0, 70.0)], 70.0, pad_s=0.0, window_s=28.0)
    assert [round(w[0][2] - w[0][1], 3) for w in long] == [28.0, 28.0, 14.0]


def test_region_utterances_keep_vad_bounds_unless_split():
    r = SpeechRegion(1.0, 12.0)
    ws = [Word("a", 1.05, 1.5, 0.9), Word("b", 1.6, 2.0, 0.9), Word("c", 8.0, 8.5, 0.9), Word("d", 8.6, 11.9, 0.9)]
    utts = region_utterances(r, ws, VadOptions(max_utterance_s=6.0, speech_pad_ms=30))
    assert len(utts) == 2
    assert utts[0][0] == 1.0 and abs(utts[0][1] - 2.03) < 1e-9
    assert abs(utts[1][0] - 7.97) < 1e-9 and utts[1][1] == 12.0
    assert region_utterances(r, [], VadOptions()) == []


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """One good session, one audio-only session, and four broken ones."""
    root = tmp_path_factory.mktemp("sessions")
    entries = [make_session(root / "s1", "s1", offset_s=0.8)]
    a2 = root / "s2"
    make_session(a2, "s2", offset_s=0.5, starts=(0.7, 3.2), texts=TEXTS[1:], seed=1)
    entries.append({"session_id": "audio-only", "audio": "s2/audio.wav", "training_level": "autopilot"})
    (root / "corrupt.wav").write_bytes(b"RIFF" + bytes(range(256)) * 20)
    write_wav(root / "silent.wav", np.zeros(SAMPLE_RATE * 3, np.float32))
    import av

    with av.open(str(root / "noframes.mp4"), "w") as out:  # a video stream with no frames
        st = out.add_stream("mpeg4", rate=10)
        st.width, st.height = 32, 32
        out.start_encoding()
    entries += [
        {"session_id": "corrupt", "audio": "corrupt.wav"},
        {"session_id": "silent", "audio": "silent.wav"},
        {"session_id": "noframes", "audio": "s1/audio.wav", "video": "noframes.mp4"},
        {"session_id": "missing", "audio": "gone.wav"},
    ]
    return root, write_manifest(root / "manifest.json", entries)


def _run(args):
    from nli_coach.cli import app

    return CliRunner().invoke(app, args, catch_exceptions=False)


@pytest.mark.integration
def test_transcribe_batch_end_to_end(batch, tmp_path):
    root, manifest = batch
    out = tmp_path / "ds"
    res = _run(["transcribe", str(manifest), "-o", str(out), "-j", "2"])
    assert res.exit_code == 1, res.output  # some sessions failed ...
    failures = {f["session_id"]: f["error"] for f in json.loads((out / "failures.json").read_text())}
    assert set(failures) == {"corrupt", "silent", "noframes", "missing"}
    assert "corrupt.wav: not a readable" in failures["corrupt"]
    assert "silent" in failures["silent"] and "NoSpeechError" in failures["silent"]
    assert "noframes.mp4" in failures["noframes"] and (
        "no frames" in failures["noframes"] or "no video stream" in failures["noframes"]
    )
    assert "field 'audio'" in failures["missing"] and "gone.wav" in failures["missing"]
    # ... and the good ones are done
    from datasets import load_from_disk

    ds = load_from_disk(str(out))
    assert list(ds.column_names) == list(UTTERANCE_COLUMNS)
    rows = [r for r in ds if r["session_id"] == "s1"]
    gold = json.loads((root / "s1" / "gold.json").read_text())
    info = json.loads((out / "sessions" / "s1" / "session.json").read_text())
    assert info["sync"]["method"] == "sync_tone" and abs(info["sync"]["offset_s"] - 0.8) < 0.005
    assert len(rows) == len(gold["utterances"])
    import jiwer

    from corpus.quality import normalize_text

    wer = jiwer.wer(normalize_text(" ".join(TEXTS)), normalize_text(" ".join(r["text"] for r in rows)))
    assert wer <= 0.25, [r["text"] for r in rows]
    last_end = 0.0
    for r, g in zip(rows, gold["utterances"]):
        # ordered, inside the clip, words inside their utterance
        assert last_end <= r["start_s"] < r["end_s"] <= 9.0
        last_end = r["end_s"]
        assert abs(r["start_s"] - g["start_s"]) < 0.15 and abs(r["end_s"] - g["end_s"]) < 0.25
        ws = r["words"]
        assert all(r["start_s"] <= w["start_s"] <= w["end_s"] <= r["end_s"] for w in ws), (r, ws)
        assert all(a["start_s"] <= b["start_s"] for a, b in zip(ws, ws[1:]))
        assert 0 <= r["start_frame"] <= r["end_frame"] < 90 and r["reaction_frame"] <= r["start_frame"]
        assert abs(r["start_frame"] - g["start_frame"]) <= 1
        assert (out / r["audio_path"]).exists() and (out / r["thumbnail_path"]).exists()
        assert r["labels"] == [] and r["label"] == "" and r["stt_engine"] == "faster-whisper"
    srt = (out / "sessions" / "s1" / "s1.srt").read_text()
    assert srt.startswith("1\n00:00:0") and rows[0]["text"] in srt
    assert (out / "sessions" / "s1" / "s1.vtt").read_text().startswith("WEBVTT")
    audio_only = [r for r in ds if r["session_id"] == "audio-only"]
    assert len(audio_only) == 2 and all(r["start_frame"] == -1 and r["thumbnail_path"] == "" for r in audio_only)
    import pandas as pd

    assert len(pd.read_parquet(out / "utterances.parquet")) == len(ds)
    assert json.loads((out / "transcribe_config.json").read_text())["config"]["stt_engine"] == "faster-whisper"
    # what made each session is recorded: the input's bytes and the settings that change the output
    import hashlib

    fp = info["fingerprint"]
    assert fp["inputs"]["audio"]["sha256"] == hashlib.sha256((root / "s1" / "audio.wav").read_bytes()).hexdigest()
    assert fp["inputs"]["video"]["path"] == str((root / "s1" / "video.mp4").resolve())
    assert (
        fp["settings"]["beam_size"] == 1
        and "workers" not in fp["settings"]
        and fp["entry"]["training_level"] == "trained"
    )
    first = json.loads((out / "summary.json").read_text())
    assert first["partial"] is False and first["not_run"] == 0 and first["done"] == 2

    # second run: finished sessions are skipped (untouched), failures reported again
    stamp = (out / "sessions" / "s1" / "session.json").stat().st_mtime_ns
    res2 = _run(["transcribe", str(manifest), "-o", str(out), "-j", "1"])
    assert res2.exit_code == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["skipped"] == 2 and summary["done"] == 0
    assert (out / "sessions" / "s1" / "session.json").stat().st_mtime_ns == stamp
    assert len(load_from_disk(str(out))) == len(ds)  # nothing already written is lost

    # fix one broken session: only it is processed on the next run
    shutil.copy(root / "s1" / "audio.wav", root / "corrupt.wav")
    res3 = _run(["transcribe", str(manifest), "-o", str(out), "-j", "1"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["done"] == 1 and summary["skipped"] == 2 and res3.exit_code == 1
    assert not [p for p in (out / "sessions").iterdir() if p.name.startswith(".")]  # no temp folders left


def test_manifest_structure_error_exits_2(tmp_path):
    (tmp_path / "m.json").write_text("[]")
    res = _run(["transcribe", str(tmp_path / "m.json"), "-o", str(tmp_path / "o")])
    assert res.exit_code == 2 and "expected {'sessions'" in res.output


def test_vosk_without_model_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.delenv("NLI_VOSK_MODEL", raising=False)
    a = write_wav(tmp_path / "a.wav", np.zeros(1600, np.float32))
    res = _run(["transcribe", str(a), "-o", str(tmp_path / "o"), "--stt", "vosk"])
    assert res.exit_code == 2 and "NLI_VOSK_MODEL" in res.output
    res = _run(
        ["transcribe", str(a), "-o", str(tmp_path / "o"), "--stt", "vosk", "--stt-model", str(tmp_path / "nope")]
    )
    assert res.exit_code == 2 and "not found" in res.output


def test_unreadable_video_is_a_named_error(tmp_path):
    from corpus.video import VideoError, read_frame_times

    (tmp_path / "v.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(500))
    with pytest.raises(VideoError, match="v.mp4"):
        read_frame_times(tmp_path / "v.mp4")
    v = write_video(tmp_path / "ok.mp4", 12, fps=10)
    t = read_frame_times(v)
    assert len(t) == 12 and np.allclose(np.diff(t), 0.1)


def test_variable_frame_rate_timestamps_and_thumbnails(tmp_path):
    import fractions

    import av
    from PIL import Image

    from corpus.video import read_frame_times, save_frames

    pts_ms = [0, 100, 200, 1200, 1300, 1350]  # a 1 s freeze, then a burst
    p = tmp_path / "vfr.mkv"
    with av.open(str(p), "w") as out:
        st = out.add_stream("mpeg4", rate=10)
        st.width, st.height, st.pix_fmt = 32, 32, "yuv420p"
        st.time_base = fractions.Fraction(1, 1000)
        st.codec_context.time_base = fractions.Fraction(1, 1000)
        for k, t in enumerate(pts_ms):
            f = av.VideoFrame.from_ndarray(np.full((32, 32, 3), 40 * k, np.uint8), format="rgb24")
            f.pts = t
            f.time_base = fractions.Fraction(1, 1000)
            for pk in st.encode(f):
                out.mux(pk)
        for pk in st.encode():
            out.mux(pk)
    t = read_frame_times(p)
    assert np.allclose(t, np.array(pts_ms) / 1000.0, atol=0.002)
    paths = save_frames(p, [3, 0, 99], [tmp_path / "a.jpg", tmp_path / "b.png", tmp_path / "c.jpg"])
    assert len(paths) == 3
    lum = [np.asarray(Image.open(tmp_path / n).convert("L")).mean() for n in ("a.jpg", "b.png", "c.jpg")]
    assert abs(lum[0] - 120) < 15 and lum[1] < 15 and abs(lum[2] - 200) < 15  # 99 -> clamped to the last frame


def test_offset_precedence_cli_then_manifest_then_sync_tone(tmp_path):
    from pathlib import Path

    from corpus.pipeline import TranscribeConfig, resolve_offset
    from corpus.session import Session
    from corpus.sync import sync_tone

    audio = np.zeros(SAMPLE_RATE * 3, np.float32)
    t = sync_tone()
    audio[SAMPLE_RATE : SAMPLE_RATE + t.size] = t
    s = Session("s", Path("a.wav"), Path("v.mp4"))
    assert resolve_offset(s, audio, True, TranscribeConfig()).method == "sync_tone"
    r = resolve_offset(Session("s", Path("a.wav"), Path("v.mp4"), offset_s=0.2), audio, True, TranscribeConfig())
    assert (r.method, r.offset_s) == ("manifest", 0.2) and r.tone_end_s is not None  # the beep is still muted
    r = resolve_offset(s, audio, True, TranscribeConfig(offset_s=-0.5))
    assert (r.method, r.offset_s) == ("cli", -0.5)
    r = resolve_offset(s, np.zeros(SAMPLE_RATE, np.float32), True, TranscribeConfig())
    assert (r.method, r.offset_s) == ("assumed", 0.0)
    assert (
        resolve_offset(Session("s", Path("a.wav")), np.zeros(100, np.float32), False, TranscribeConfig()).method
        == "audio_only"
    )


def test_all_sessions_bad_still_leaves_a_loadable_empty_dataset(tmp_path):
    from datasets import load_from_disk

    (tmp_path / "x.wav").write_bytes(b"junk")
    res = _run(["transcribe", str(tmp_path / "x.wav"), "-o", str(tmp_path / "o")])
    assert res.exit_code == 1 and "FAILED x" in res.output
    assert "x.wav: not a readable" in json.loads((tmp_path / "o" / "failures.json").read_text())[0]["error"]
    assert load_from_disk(str(tmp_path / "o")).num_rows == 0
