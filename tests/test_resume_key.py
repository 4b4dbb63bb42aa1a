"""Issue 21 item 10: the resume key of ``nli transcribe`` holds the video's path and a custom model's bytes,
so a moved video or a retrained ``--stt-model`` never resumes into rows made from the old ones."""

from __future__ import annotations

import os
import shutil

import pytest
from typer.testing import CliRunner

from corpus.session import write_manifest
from corpus_helpers import TEXTS, make_session

os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _run(args):
    from nli_coach.cli import app

    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    root = tmp_path_factory.mktemp("rec")
    entry = make_session(root / "s0", "s0", offset_s=0.5, seed=0, starts=(1.0, 3.6), texts=TEXTS[:2])
    return root, entry


@pytest.mark.integration
def test_the_same_video_at_another_path_is_not_resumed_into_the_old_rows(session, tmp_path):
    root, entry = session
    first = write_manifest(root / "m1.json", [entry])
    out = tmp_path / "out"
    r = _run(["transcribe", first, "-o", out, "-j", "1"])
    assert r.exit_code == 0, r.output
    (root / "moved").mkdir(exist_ok=True)
    shutil.copy(root / entry["video"], root / "moved" / "video.mp4")  # the same bytes, another file
    second = write_manifest(root / "m2.json", [{**entry, "video": "moved/video.mp4"}])
    r = _run(["transcribe", second, "-o", out, "-j", "1"])
    assert r.exit_code == 1, r.output
    flat = " ".join(r.output.split())
    assert "its video is" in flat and "moved/video.mp4" in flat, r.output


@pytest.mark.integration
def test_a_retrained_model_in_the_same_folder_is_another_setting(session, tmp_path):
    from corpus.speech.stt import default_whisper_model

    root, entry = session
    model = tmp_path / "my-model"
    model.mkdir()
    for f in os.listdir(default_whisper_model()):
        src = os.path.join(default_whisper_model(), f)
        if f == "config.json":
            shutil.copy(src, model / f)
        else:
            os.symlink(src, model / f)
    manifest = write_manifest(root / "m3.json", [entry])
    out = tmp_path / "out"
    args = ["transcribe", manifest, "-o", out, "-j", "1", "--stt-model", model]
    assert _run(args).exit_code == 0
    r = _run(args)
    assert r.exit_code == 0 and "1 skipped" in r.output, r.output  # unchanged: resumed
    (model / "config.json").write_text((model / "config.json").read_text() + "\n")  # "retrained": other bytes
    r = _run(args)
    assert r.exit_code == 2, r.output
    assert "stt_model_sha256" in r.output and "Use --overwrite" in r.output, r.output
