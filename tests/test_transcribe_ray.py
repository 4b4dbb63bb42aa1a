"""``nli transcribe --ray``: sessions as tasks on a local two-CPU Ray instance give the same rows, byte for
byte, as the local run; a worker killed mid-job is retried; a session whose every attempt dies is reported
failed, not lost."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

ray = pytest.importorskip("ray")

from corpus.cluster import FAULT_ENV, RAY_MAX_RETRIES, RaySessions  # noqa: E402
from corpus.pipeline import TranscribeConfig, run_pipeline  # noqa: E402
from corpus.session import Manifest, write_manifest  # noqa: E402
from corpus_helpers import TEXTS, make_session  # noqa: E402

pytestmark = pytest.mark.integration
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")


@pytest.fixture(scope="module")
def manifest(tmp_path_factory):
    """Two sessions with video and sync tone, one audio-only."""
    root = tmp_path_factory.mktemp("ray-sessions")
    entries = [
        make_session(root / "s0", "s0", offset_s=0.8),
        make_session(root / "s1", "s1", offset_s=0.5, starts=(0.7, 3.2), texts=TEXTS[1:], seed=1),
    ]
    make_session(root / "s2", "s2", offset_s=0.6, starts=(1.5, 5.0), texts=TEXTS[:2], seed=2)
    entries.append({"session_id": "s2", "audio": "s2/audio.wav", "training_level": "autopilot"})
    return write_manifest(root / "manifest.json", entries)


@pytest.fixture(scope="module")
def faults(tmp_path_factory):
    return tmp_path_factory.mktemp("faults")


@pytest.fixture(scope="module")
def ray_local(faults):
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {FAULT_ENV: str(faults), "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}},
    )
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_run(manifest, tmp_path_factory):
    out = tmp_path_factory.mktemp("local") / "ds"
    results = run_pipeline(Manifest.load(manifest), out, TranscribeConfig(workers=1))
    assert [r.status for r in results] == ["done"] * 3, results
    return out


def _files(out, sid):
    root = out / "sessions" / sid
    return {
        p.relative_to(root).as_posix(): p.read_bytes()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != "session.json"
    }


def test_ray_gives_the_local_rows_byte_for_byte_and_survives_a_killed_worker(
    ray_local, manifest, local_run, faults, tmp_path
):
    (faults / "s1").write_text("1")  # s1's first attempt kills its worker process mid-job
    out = tmp_path / "ds"
    from nli_coach.cli import app

    res = CliRunner().invoke(
        app, ["transcribe", str(manifest), "-o", str(out), "--ray", "local"], catch_exceptions=False
    )
    assert res.exit_code == 0, res.output
    assert (faults / "s1").read_text() == "0"  # it did die once, and the retry finished it
    summary = json.loads((out / "summary.json").read_text())
    assert summary["done"] == 3 and summary["failed"] == 0 and summary["partial"] is False
    for sid in ("s0", "s1", "s2"):
        assert _files(out, sid) == _files(local_run, sid), sid  # rows (jsonl), SRT/VTT, WAV slices, thumbnails
        a = json.loads((out / "sessions" / sid / "session.json").read_text())
        b = json.loads((local_run / "sessions" / sid / "session.json").read_text())
        assert a["fingerprint"] == b["fingerprint"] and a["session"] == b["session"]
    import pandas as pd

    pd.testing.assert_frame_equal(
        pd.read_parquet(out / "utterances.parquet"), pd.read_parquet(local_run / "utterances.parquet")
    )
    assert len(pd.read_parquet(out / "utterances.parquet")) == 7
    # the folder is the same resumable folder: a local re-run skips all three, a Ray re-run too
    again = run_pipeline(Manifest.load(manifest), out, TranscribeConfig(workers=1))
    assert [r.status for r in again] == ["skipped"] * 3
    again = run_pipeline(Manifest.load(manifest), out, TranscribeConfig(), runner=RaySessions("local"))
    assert [r.status for r in again] == ["skipped"] * 3


def test_a_session_whose_every_attempt_dies_is_reported_not_lost(ray_local, manifest, faults, tmp_path):
    (faults / "s0").write_text("99")  # every attempt dies
    out = tmp_path / "ds"
    try:
        results = run_pipeline(Manifest.load(manifest), out, TranscribeConfig(), runner=RaySessions("local"))
    finally:
        left = int((faults / "s0").read_text())
        (faults / "s0").write_text("0")
    by = {r.session_id: r for r in results}
    assert 99 - left == RAY_MAX_RETRIES + 1  # tried, retried, then given up
    assert by["s0"].status == "failed" and f"{RAY_MAX_RETRIES + 1} attempts" in by["s0"].error, by["s0"]
    assert by["s1"].status == "done" and by["s2"].status == "done"
    assert [f["session_id"] for f in json.loads((out / "failures.json").read_text())] == ["s0"]
    assert not (out / "sessions" / "s0").exists()
    # and the next run does it (the fault is gone)
    again = run_pipeline(Manifest.load(manifest), out, TranscribeConfig(), runner=RaySessions("local"))
    assert sorted((r.session_id, r.status) for r in again) == [("s0", "done"), ("s1", "skipped"), ("s2", "skipped")]


def _procs() -> dict[int, tuple[int, str, str, str]]:
    """``{pid: (ppid, start time, state, command line)}`` of every process /proc shows."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                stat = f.read()
            with open(f"/proc/{d}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        rest = stat[stat.rindex(")") + 2 :].split()
        out[int(d)] = (int(rest[1]), rest[19], rest[0], cmd)
    return out


def _descendants(root: int, procs) -> dict[int, tuple[int, str, str, str]]:
    found, todo = {}, [root]
    while todo:
        parent = todo.pop()
        for pid, info in procs.items():
            if info[0] == parent and pid not in found:
                found[pid] = info
                todo.append(pid)
    return found


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_transcribe_leaves_no_process_of_its_private_ray_instance(manifest, tmp_path):
    """kill -9 of `nli transcribe --ray local`: every process of its private Ray instance ends within seconds
    (Ray's DashboardAgent and RuntimeEnvAgent used to outlive it by more than a minute)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}  # never join the suite's own instance
    env.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    nli = Path(sys.executable).with_name("nli")
    p = subprocess.Popen(
        [str(nli), "transcribe", str(manifest), "-o", str(tmp_path / "ds"), "--ray", "local"],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    seen: dict[int, tuple[int, str, str, str]] = {}
    try:
        deadline = time.monotonic() + 45
        while time.monotonic() < deadline and p.poll() is None:
            seen.update(_descendants(p.pid, _procs()))
            names = " ".join(info[3] for info in seen.values())
            if "ray::DashboardAgent" in names and "ray::RuntimeEnvAgent" in names:
                break
            time.sleep(0.1)
        assert p.poll() is None, (
            f"nli transcribe ended before its Ray agents were seen: {p.stderr.read().decode()[-2000:]}"
        )
        assert "ray::DashboardAgent" in " ".join(i[3] for i in seen.values()), seen
        seen.update(_descendants(p.pid, _procs()))
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        deadline = time.monotonic() + 15
        while True:
            now = _procs()
            alive = {
                pid: info[3]
                for pid, info in seen.items()
                if pid in now and now[pid][1] == info[1] and now[pid][2] != "Z"
            }
            if not alive or time.monotonic() > deadline:
                break
            time.sleep(0.25)
        assert not alive, f"still running 15 s after kill -9 of nli transcribe: {alive}"
    finally:
        if p.poll() is None:
            p.kill()
        now = _procs()
        for pid, info in seen.items():  # whatever the failure left behind (only this test's processes)
            if pid in now and now[pid][1] == info[1]:
                try:
                    os.kill(pid, signal.SIGKILL)
                except OSError:
                    pass
