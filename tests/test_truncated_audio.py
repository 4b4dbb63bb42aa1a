"""Issue 21 item 9: a truncated recording's error says what a user of ``nli`` can do, not an API argument."""

from __future__ import annotations

import shlex
import shutil
import subprocess

import numpy as np
import pytest
from typer.testing import CliRunner

from corpus.speech.audio import AudioError, load_audio, write_wav
from nli_coach.cli import app


def _truncated(tmp_path):
    good = write_wav(tmp_path / "good.wav", (0.1 * np.sin(np.arange(32000) / 5.0)).astype(np.float32))
    bad = tmp_path / "trunc.wav"
    bad.write_bytes(good.read_bytes()[:30000])
    return bad


def test_transcribing_a_truncated_wav_says_how_to_repair_it(tmp_path):
    bad = _truncated(tmp_path)
    r = CliRunner().invoke(app, ["transcribe", str(bad), "-o", str(tmp_path / "out"), "-j", "1"])
    assert r.exit_code == 1, r.output
    flat = " ".join(r.output.split())
    assert "truncated WAV" in flat and "sox --ignore-length" in flat, r.output
    assert "pass allow_truncated=True" not in flat  # no nli flag takes it


@pytest.mark.skipif(shutil.which("sox") is None, reason="sox (a Debian package the tests install) is missing")
def test_the_repair_the_error_suggests_works(tmp_path):
    bad = _truncated(tmp_path)
    with pytest.raises(AudioError) as e:
        load_audio(bad)
    cmd = str(e.value).split("`")[1]  # the first command the message gives
    assert cmd.startswith("sox --ignore-length ")
    subprocess.run(shlex.split(cmd), check=True, capture_output=True)
    fixed = tmp_path / "trunc-fixed.wav"
    assert len(load_audio(fixed)) == len(load_audio(bad, allow_truncated=True))
