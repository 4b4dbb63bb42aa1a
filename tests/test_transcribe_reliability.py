"""``nli transcribe`` under real use: resume keyed on the input's content and the settings, Ctrl-C and
kill -9, bad numbers and paths, and manifests with one bad session (issue "Reliable under real use").

The CLI runs in this process (``CliRunner``, one worker: the models load once per test process) except
for the signal tests, which run ``nli transcribe`` as a real child process group."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from corpus.speech.audio import SAMPLE_RATE, write_wav
from corpus.session import write_manifest
from corpus_helpers import TEXTS, make_session

os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


def _run(args):
    from nli_coach.cli import app

    return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)


def _no_constant(name):
    raise ValueError(f"non-finite number {name} in JSON")


def strict_json(path: Path):
    """Parse a JSON file the way a strict reader (JavaScript, jq, Go) does: NaN/Infinity are errors."""
    return json.loads(Path(path).read_text(encoding="utf-8"), parse_constant=_no_constant)


def assert_all_json_strict(out: Path) -> int:
    """Every .json / .jsonl the pipeline wrote under ``out`` parses strictly; returns how many files."""
    n = 0
    for p in sorted(out.rglob("*.json")) + sorted(out.rglob("*.jsonl")):
        if p.suffix == ".jsonl":
            for line in p.read_text(encoding="utf-8").splitlines():
                json.loads(line, parse_constant=_no_constant)
        else:
            strict_json(p)
        n += 1
    return n


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Three small sessions (audio + video + gold) and two *different* recordings both named good.wav."""
    root = tmp_path_factory.mktemp("rec")
    entries = [
        make_session(
            root / f"s{i}",
            f"s{i}",
            offset_s=0.5 + 0.1 * i,
            seed=i,
            starts=(1.0, 3.6, 6.4)[: 3 - i % 2],
            texts=TEXTS[i % 2 :],
        )
        for i in range(3)
    ]
    (root / "a").mkdir()
    (root / "other").mkdir()
    shutil.copy(root / "s0" / "audio.wav", root / "a" / "good.wav")
    shutil.copy(root / "s1" / "audio.wav", root / "other" / "good.wav")
    return root, entries


# --------------------------------------------------------------------------- 1. resume by content + settings
@pytest.mark.integration
@pytest.mark.parametrize(
    "option,value,field",
    [
        ("--beam-size", "3", "beam_size"),
        ("--vad-threshold", "0.6", "vad.threshold"),
        ("--reaction-lag", "0.5", "reaction_lag_s"),
    ],
)
def test_changed_settings_are_refused_not_skipped(recordings, tmp_path, option, value, field):
    root, entries = recordings
    out = tmp_path / "ds"
    first = _run(["transcribe", root / "a" / "good.wav", "-o", out, "-j", "1"])
    assert first.exit_code == 0, first.output
    cfg_before = (out / "transcribe_config.json").read_bytes()
    stamp = (out / "sessions" / "good" / "session.json").stat().st_mtime_ns

    res = _run(["transcribe", root / "a" / "good.wav", "-o", out, "-j", "1", option, value])
    assert res.exit_code == 2, res.output
    assert "good" in res.output and field in res.output, res.output
    assert "--overwrite" in res.output and "new output folder" in res.output, res.output
    assert "skipped" not in res.output
    # nothing was touched, and the record still names the settings that made the data
    assert (out / "transcribe_config.json").read_bytes() == cfg_before
    assert (out / "sessions" / "good" / "session.json").stat().st_mtime_ns == stamp

    # the same settings again: skipped (a resume), exit 0
    again = _run(["transcribe", root / "a" / "good.wav", "-o", out, "-j", "1"])
    assert again.exit_code == 0 and "1 skipped" in again.output, again.output

    # --overwrite redoes it with the new settings, and the records say so
    redo = _run(["transcribe", root / "a" / "good.wav", "-o", out, "-j", "1", option, value, "--overwrite"])
    assert redo.exit_code == 0 and "1 done" in redo.output, redo.output
    cfg = strict_json(out / "transcribe_config.json")["config"]
    session_cfg = strict_json(out / "sessions" / "good" / "session.json")["fingerprint"]["settings"]
    for record in (cfg, session_cfg):
        v = record
        for k in field.split("."):
            v = v[k]
        assert v == type(v)(value), (field, record)


@pytest.mark.integration
def test_a_different_recording_with_the_same_stem_is_refused(recordings, tmp_path):
    root, _ = recordings
    out = tmp_path / "ds"
    assert _run(["transcribe", root / "a" / "good.wav", "-o", out, "-j", "1"]).exit_code == 0
    rows_before = (out / "sessions" / "good" / "utterances.jsonl").read_bytes()

    res = _run(["transcribe", root / "other" / "good.wav", "-o", out, "-j", "1"])
    assert res.exit_code != 0, res.output
    assert "skipped" not in res.output.replace("0 skipped", "")
    assert "good" in res.output and "different" in res.output and "--overwrite" in res.output, res.output
    assert str(root / "a" / "good.wav") in res.output and str(root / "other" / "good.wav") in res.output, res.output
    assert (out / "sessions" / "good" / "utterances.jsonl").read_bytes() == rows_before  # not replaced
    failures = strict_json(out / "failures.json")
    assert [f["session_id"] for f in failures] == ["good"] and "sha256" in failures[0]["error"]

    # the same bytes under another name (or touched) are the same input: a resume
    shutil.copy(root / "a" / "good.wav", tmp_path / "good.wav")
    os.utime(tmp_path / "good.wav", ns=(1, 1))
    same = _run(["transcribe", tmp_path / "good.wav", "-o", out, "-j", "1"])
    assert same.exit_code == 0 and "1 skipped" in same.output, same.output

    # the recording replaced in place (same path, new bytes) is a different input too
    shutil.copy(root / "other" / "good.wav", tmp_path / "good.wav")
    changed = _run(["transcribe", tmp_path / "good.wav", "-o", out, "-j", "1"])
    assert changed.exit_code != 0 and "different" in changed.output, changed.output

    # --overwrite takes the new recording
    redo = _run(["transcribe", root / "other" / "good.wav", "-o", out, "-j", "1", "--overwrite"])
    assert redo.exit_code == 0, redo.output
    assert (out / "sessions" / "good" / "utterances.jsonl").read_bytes() != rows_before
    assert strict_json(out / "sessions" / "good" / "session.json")["session"]["audio_path"] == str(
        root / "other" / "good.wav"
    )


@pytest.mark.integration
def test_changed_manifest_metadata_is_refused(recordings, tmp_path):
    root, entries = recordings
    out = tmp_path / "ds"
    m = write_manifest(root / "one.json", [entries[0]])
    assert _run(["transcribe", m, "-o", out, "-j", "1"]).exit_code == 0
    m2 = write_manifest(root / "one-level.json", [dict(entries[0], training_level="autopilot")])
    res = _run(["transcribe", m2, "-o", out, "-j", "1"])
    assert res.exit_code != 0 and "training_level" in res.output and "s0" in res.output, res.output
    rows = [json.loads(x) for x in (out / "sessions" / "s0" / "utterances.jsonl").read_text().splitlines()]
    assert {r["training_level"] for r in rows} == {"trained"}


@pytest.mark.integration
def test_an_overwrite_stopped_halfway_records_which_session_has_which_settings(recordings, tmp_path):
    from corpus.pipeline import PipelineInterrupted, SettingsConflict, TranscribeConfig, run_pipeline
    from corpus.session import Manifest

    root, entries = recordings
    m = Manifest.load(write_manifest(root / "m-two.json", entries[:2]))
    out = tmp_path / "ds"
    run_pipeline(m, out, TranscribeConfig(workers=1))

    def stop_after_the_first(r):
        if r.status == "done":
            raise KeyboardInterrupt  # as if Ctrl-C came right after it

    with pytest.raises(PipelineInterrupted) as stopped:
        run_pipeline(m, out, TranscribeConfig(workers=1, beam_size=2), overwrite=True, on_result=stop_after_the_first)
    assert {r.session_id: r.status for r in stopped.value.results} == {"s0": "done", "s1": "not_run"}
    rec = strict_json(out / "transcribe_config.json")
    assert rec["partial"] is True and rec["output_settings"]["beam_size"] == 2
    assert rec["sessions_with_other_settings"] == {"s1": ["beam_size: 1 there, 2 now"]}  # the truth, per session
    assert strict_json(out / "summary.json")["partial"] is True
    for beam, other in ((1, "s0"), (2, "s1")):  # neither setting resumes the mixed folder silently
        with pytest.raises(SettingsConflict, match=rf"session\(s\) {other}:"):
            run_pipeline(m, out, TranscribeConfig(workers=1, beam_size=beam))
    run_pipeline(m, out, TranscribeConfig(workers=1, beam_size=2), overwrite=True)
    rec = strict_json(out / "transcribe_config.json")
    assert rec["partial"] is False and "sessions_with_other_settings" not in rec


# --------------------------------------------------------------------------- 3. numbers and paths
@pytest.mark.parametrize(
    "option,value",
    [
        ("--offset", "inf"),
        ("--offset", "nan"),
        ("--offset", "-inf"),
        ("--reaction-lag", "nan"),
        ("--reaction-lag", "inf"),
        ("--vad-threshold", "nan"),
        ("--max-utterance-s", "inf"),
        ("--max-utterance-s", "nan"),
    ],
)
def test_non_finite_numbers_are_usage_errors_naming_the_option(tmp_path, option, value):
    a = write_wav(tmp_path / "a.wav", np.zeros(SAMPLE_RATE, np.float32))
    res = _run(["transcribe", a, "-o", tmp_path / "o", option, value])
    assert res.exit_code == 2, res.output
    assert option in res.output and "finite" in res.output, res.output
    assert not (tmp_path / "o").exists()  # refused before anything is written


def test_config_refuses_non_finite_numbers():
    from corpus.pipeline import TranscribeConfig
    from corpus.speech.vad import VadOptions

    for kw in (
        {"offset_s": math.inf},
        {"offset_s": math.nan},
        {"reaction_lag_s": math.nan},
        {"sync_search_s": math.inf},
        {"beam_size": 0},
    ):
        with pytest.raises(ValueError, match=next(iter(kw))):
            TranscribeConfig(**kw)
    for kw in ({"max_utterance_s": math.nan}, {"max_utterance_s": math.inf}, {"threshold": math.nan}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            VadOptions(**kw)


def test_out_that_is_a_file_or_unwritable_is_a_clear_error(tmp_path):
    a = write_wav(tmp_path / "a.wav", np.zeros(SAMPLE_RATE, np.float32))
    f = tmp_path / "afile"
    f.write_text("x")
    for out in (f, f / "sub"):
        res = _run(["transcribe", a, "-o", out])
        assert res.exit_code == 2, res.output
        assert "--out" in res.output and str(f) in res.output and "Traceback" not in res.output, res.output
    if os.geteuid() == 0:  # root writes anywhere a permission bit allows: use a file system that refuses
        locked = Path("/sys/nli-transcribe-test-out")
    else:
        (tmp_path / "ro").mkdir(mode=0o500)
        locked = tmp_path / "ro" / "out"
    res = _run(["transcribe", a, "-o", locked])
    assert res.exit_code == 2, res.output
    assert "--out" in res.output and str(locked) in res.output and "Traceback" not in res.output, res.output


def test_manifest_offset_nan_is_a_named_field_error(tmp_path):
    write_wav(tmp_path / "a.wav", np.zeros(SAMPLE_RATE, np.float32))
    (tmp_path / "m.json").write_text(
        '{"version": 1, "sessions": [{"session_id": "s", "audio": "a.wav", "offset_s": NaN}]}'
    )
    from corpus.session import Manifest, SessionError

    with pytest.raises(SessionError, match=r"m.json: session 's': field 'offset_s': .*finite"):
        Manifest.load(tmp_path / "m.json")


@pytest.mark.integration
def test_every_json_the_pipeline_writes_is_strict_json(recordings, tmp_path):
    root, entries = recordings
    out = tmp_path / "ds"
    m = write_manifest(root / "m-strict.json", entries[:2])
    res = _run(["transcribe", m, "-o", out, "-j", "1", "--offset", "1e300"])  # absurd but finite
    assert res.exit_code in (0, 1), res.output
    assert assert_all_json_strict(out) >= 4


def test_a_second_run_on_the_same_folder_is_refused_while_one_writes_it(tmp_path):
    fcntl = pytest.importorskip("fcntl")
    a = write_wav(tmp_path / "a.wav", np.zeros(SAMPLE_RATE, np.float32))
    out = tmp_path / "o"
    out.mkdir()
    with open(out / ".transcribe.lock", "a+") as f:  # what a running nli transcribe holds
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.write("4242")
        f.flush()
        res = _run(["transcribe", a, "-o", out])
    assert res.exit_code == 2 and "another nli transcribe (pid 4242)" in res.output, res.output
    assert not (out / "summary.json").exists()


def test_ray_without_ray_installed_is_a_usage_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if it were not installed
    a = write_wav(tmp_path / "a.wav", np.zeros(SAMPLE_RATE, np.float32))
    res = _run(["transcribe", a, "-o", tmp_path / "o", "--ray", "local"])
    assert res.exit_code == 2 and "--ray needs Ray" in res.output, res.output
    assert not (tmp_path / "o" / "summary.json").exists() and not (tmp_path / "o" / "transcribe_config.json").exists()


# --------------------------------------------------------------------------- 4. manifests
@pytest.mark.integration
def test_one_bad_field_fails_only_its_session(recordings, tmp_path):
    root, entries = recordings
    bad = dict(entries[1], session_id="bad-level", training_level="expert")
    m = write_manifest(root / "m-badfield.json", [entries[0], bad])
    out = tmp_path / "ds"
    res = _run(["transcribe", m, "-o", out, "-j", "1"])
    assert res.exit_code == 1, res.output  # like a missing file: the others are done, exit 1 at the end
    assert "FAILED bad-level" in res.output
    failures = strict_json(out / "failures.json")
    assert [f["session_id"] for f in failures] == ["bad-level"]
    assert "m-badfield.json" in failures[0]["error"] and "field 'training_level'" in failures[0]["error"]
    assert "'expert' is not one of" in failures[0]["error"]
    assert strict_json(out / "summary.json")["done"] == 1
    assert (out / "sessions" / "s0" / "session.json").exists()


@pytest.mark.parametrize(
    "doc,needle",
    [({"version": 99}, "version"), ({"version": 1, "sesions": []}, "sesions"), ({"version": "1"}, "version")],
)
def test_unknown_manifest_keys_and_versions_are_usage_errors(tmp_path, doc, needle):
    write_wav(tmp_path / "a.wav", np.zeros(SAMPLE_RATE, np.float32))
    (tmp_path / "m.json").write_text(json.dumps({**doc, "sessions": [{"session_id": "s", "audio": "a.wav"}]}))
    res = _run(["transcribe", tmp_path / "m.json", "-o", tmp_path / "o"])
    assert res.exit_code == 2, res.output
    assert "m.json" in res.output and needle in res.output and "supported" in res.output, res.output


# --------------------------------------------------------------------------- 2. Ctrl-C and kill -9
from conftest import child_pids as _children, pid_alive as _alive, reap as _reap  # noqa: E402


def _wait(cond, timeout: float, what: str, proc=None):
    deadline = time.monotonic() + timeout
    while not cond():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(
                f"the process ended (rc {proc.returncode}) before {what}: {proc.stderr.read() if proc.stderr else ''}"
            )
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def six_sessions(tmp_path_factory):
    root = tmp_path_factory.mktemp("six")
    entries = [make_session(root / f"s{i}", f"s{i}", offset_s=0.5 + 0.05 * i, seed=i) for i in range(6)]
    return write_manifest(root / "manifest.json", entries)


def _transcribe_proc(manifest: Path, out: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "nli_coach.cli", "transcribe", str(manifest), "-o", str(out), "-j", "2"]
    env = dict(os.environ, HF_DATASETS_OFFLINE="1", HF_HUB_OFFLINE="1", PYTHONUNBUFFERED="1")
    return subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True
    )


def _finished(out: Path) -> list[str]:
    d = out / "sessions"
    return sorted(p.name for p in d.iterdir() if (p / "session.json").exists()) if d.is_dir() else []


@pytest.mark.integration
def test_ctrl_c_stops_promptly_and_leaves_a_resumable_folder(six_sessions, tmp_path):
    out = tmp_path / "ds"
    proc = _transcribe_proc(six_sessions, out)
    workers: list[int] = []
    try:
        _wait(lambda: len(_finished(out)) >= 1, 180, "the first finished session", proc)
        workers = _children(proc.pid)
        assert workers, "no worker processes"
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does: the whole foreground group
        _, err = proc.communicate(timeout=60)
        stopped_s = time.monotonic() - t0
    finally:
        _reap(proc, workers)
    assert proc.returncode == 130, err
    assert stopped_s < 20, f"took {stopped_s:.1f} s to stop"
    done = _finished(out)
    assert 1 <= len(done) < 6, done  # queued sessions were cancelled, not run
    assert "interrupted" in err and "resume" in err and "run the same command again" in err, err
    assert "Traceback" not in err and "leaked" not in err, err  # the workers were stopped, quietly
    summary = strict_json(out / "summary.json")
    assert summary["partial"] is True and summary["done"] == len(done)
    assert sorted(r["session_id"] for r in summary["results"] if r["status"] == "done") == done
    assert strict_json(out / "transcribe_config.json")["partial"] is True
    import pandas as pd

    assert sorted(set(pd.read_parquet(out / "utterances.parquet")["session_id"])) == done
    assert not [p for p in (out / "sessions").iterdir() if p.name.startswith(".")]  # no half sessions
    _wait(lambda: not any(_alive(w) for w in workers), 5, "the workers to exit")

    # the same command resumes: only the rest is done
    again = _transcribe_proc(six_sessions, out)
    try:
        _, err2 = again.communicate(timeout=300)
    finally:
        _reap(again, [])
    assert again.returncode == 0, err2
    summary = strict_json(out / "summary.json")
    assert summary["partial"] is False and summary["skipped"] == len(done) and summary["done"] == 6 - len(done)
    assert sorted(set(pd.read_parquet(out / "utterances.parquet")["session_id"])) == [f"s{i}" for i in range(6)]


@pytest.mark.integration
def test_workers_die_with_a_killed_parent(six_sessions, tmp_path):
    out = tmp_path / "ds"
    proc = _transcribe_proc(six_sessions, out)
    workers: list[int] = []
    try:
        _wait(lambda: len(_children(proc.pid)) >= 2, 120, "two worker processes", proc)
        _wait(lambda: len(_finished(out)) >= 1, 180, "the first finished session", proc)
        workers = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        t0 = time.monotonic()
        _wait(lambda: not any(_alive(w) for w in workers), 5, f"workers {workers} to die with their parent")
        gone_s = time.monotonic() - t0
    finally:
        _reap(proc, workers)
    assert gone_s < 5
    # a rerun after the kill finds a consistent folder and finishes the job
    again = _transcribe_proc(six_sessions, out)
    try:
        _, err = again.communicate(timeout=300)
    finally:
        _reap(again, [])
    assert again.returncode == 0, err
    assert _finished(out) == [f"s{i}" for i in range(6)]
    assert not [p for p in (out / "sessions").iterdir() if p.name.startswith(".")]


def test_an_interrupted_run_counts_a_session_its_worker_installed_before_the_stop(tmp_path):
    """The race behind a once-flaky Ctrl-C test: a worker installs its session, the stop reaches the parent before
    the result does; the summary must still call that session done, as the folder does."""
    import json
    from types import SimpleNamespace

    from corpus.pipeline import _installed_unreported

    for sid, n in (("a", 3), ("b", 5)):
        (tmp_path / "sessions" / sid).mkdir(parents=True)
        info = {"n_utterances": n, "audio_s": 2.0, "timings_s": {"total": 1.5}, "fingerprint": {"run": sid}}
        (tmp_path / "sessions" / sid / "session.json").write_text(json.dumps(info))
    todo = [SimpleNamespace(session_id=s) for s in ("a", "b", "c")]
    before = {"b": json.loads((tmp_path / "sessions" / "b" / "session.json").read_text())}  # b was there already
    late = _installed_unreported(tmp_path, todo, seen=set(), before=before)
    assert [(r.session_id, r.status, r.n_utterances) for r in late] == [("a", "done", 3)]
    assert _installed_unreported(tmp_path, todo, seen={"a"}, before=before) == []
