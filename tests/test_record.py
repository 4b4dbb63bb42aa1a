"""`nli record`: no input device -> clear error and exit 1; with a (fake) PortAudio input, a session
whose offset is the lead-in actually captured before the first frame."""

from __future__ import annotations

import json
import threading
import time
import types

import numpy as np
import pytest
from typer.testing import CliRunner

from corpus_helpers import write_video


def _fake_sd(devices, block=800):
    class Stream:
        latency = 0.02

        def __init__(self, device, channels, samplerate, dtype, callback):
            self.cb, self.rate, self.stop = callback, samplerate, threading.Event()

        def __enter__(self):
            def run():
                k = 0
                while not self.stop.is_set():
                    self.cb(np.full((block, 1), 0.01 * (k % 7), np.float32), block, None, None)
                    k += 1
                    time.sleep(block / self.rate)

            self.t = threading.Thread(target=run, daemon=True)
            self.t.start()
            return self

        def __exit__(self, *a):
            self.stop.set()
            self.t.join()

    sd = types.SimpleNamespace(
        query_devices=lambda: devices,
        InputStream=Stream,
        PortAudioError=RuntimeError,
        default=types.SimpleNamespace(device=[0, 0]),
    )
    return sd


def test_no_input_device_is_a_clear_error_and_exit_1(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(
        sys.modules, "sounddevice", _fake_sd([{"name": "HDMI out", "max_input_channels": 0, "max_output_channels": 2}])
    )
    from nli_coach.cli import app

    v = write_video(tmp_path / "v.mp4", 5)
    res = CliRunner().invoke(app, ["record", str(v), "-o", str(tmp_path / "rec"), "--no-window"])
    assert res.exit_code == 1
    assert "no audio input device found" in res.output


def test_record_writes_a_session_with_a_known_offset(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(
        sys.modules,
        "sounddevice",
        _fake_sd([{"name": "fake mic", "max_input_channels": 1, "default_samplerate": 16000}]),
    )
    from corpus.speech.audio import load_audio
    from corpus.record import record_session
    from corpus.session import Manifest

    v = write_video(tmp_path / "v.mp4", 8, fps=10)
    path = record_session(
        v, tmp_path / "rec", session_id="p01-test", participant_id="p01", training_level="trained", show=False
    )
    doc = json.loads(path.read_text())
    assert 0.25 <= doc["offset_s"] <= 0.6  # 0.3 s lead-in + 0.02 s latency, give or take scheduling
    (s,) = Manifest.load(path).sessions  # nli transcribe accepts it as is
    assert s.offset_s == doc["offset_s"] and s.video_path == v.resolve() and s.training_level == "trained"
    assert len(load_audio(s.audio_path)) / 16000 >= 0.8 + 0.3


def test_unknown_device_lists_the_inputs(monkeypatch):
    import sys

    monkeypatch.setitem(
        sys.modules,
        "sounddevice",
        _fake_sd([{"name": "USB mic", "max_input_channels": 1, "default_samplerate": 48000}]),
    )
    from corpus.record import RecordError, find_input_device

    with pytest.raises(RecordError, match="0: USB mic"):
        find_input_device("Blue Yeti")
    assert find_input_device("usb")[0] == 0


def test_record_refuses_a_foreign_folder_and_an_existing_session(tmp_path, monkeypatch):
    """`nli record -o` writes only into a new, empty or nli-coach folder (an older recordings folder counts), and never
    records over a session that exists; each refusal happens before the device opens and leaves the files alone."""
    import sys

    monkeypatch.setitem(
        sys.modules,
        "sounddevice",
        _fake_sd([{"name": "fake mic", "max_input_channels": 1, "default_samplerate": 16000}]),
    )
    from corpus.record import RecordError, record_session
    from nli_coach.cli import app
    from nli_taxonomy.outdir import MARKER

    v = write_video(tmp_path / "v.mp4", 5, fps=10)
    home = tmp_path / "home"
    home.mkdir()
    (home / "notes.txt").write_text("mine")
    res = CliRunner().invoke(app, ["record", str(v), "-o", str(home), "--no-window"])
    assert res.exit_code == 2 and "not written by nli-coach" in res.output and "notes.txt" in res.output
    assert sorted(p.name for p in home.iterdir()) == ["notes.txt"]

    rec = tmp_path / "rec"
    record_session(v, rec, session_id="s1", show=False)
    assert (rec / MARKER).is_file()
    before = (rec / "s1" / "audio.wav").read_bytes()
    with pytest.raises(RecordError, match="exists already"):
        record_session(v, rec, session_id="s1", show=False)
    assert (rec / "s1" / "audio.wav").read_bytes() == before

    (rec / MARKER).unlink()  # a recordings folder from before the marker: still nli-coach's
    record_session(v, rec, session_id="s2", show=False)
    assert (rec / "s2" / "session.json").is_file() and (rec / MARKER).is_file()
