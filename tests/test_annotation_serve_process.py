"""`nli annotate DATASET` as a real server process: kill -9 it mid-session, restart, nothing acknowledged is lost."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request


from annotation.synthetic import make_fixture_dataset


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(dataset, port):
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    p = subprocess.Popen(
        [sys.executable, "-m", "nli_coach", "annotate", str(dataset), "--port", str(port), "--no-model"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        env=env,
    )
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/config", timeout=2) as r:
                if r.status == 200:
                    return p
        except (urllib.error.URLError, ConnectionError, OSError):
            if p.poll() is not None:
                raise AssertionError(p.stdout.read().decode())
            time.sleep(0.2)
    p.kill()
    raise AssertionError("server did not come up")


def _post(port, path, body):
    req = urllib.request.Request(
        f"http://127.0.0.1:{port}{path}", data=json.dumps(body).encode(), headers={"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def _get(port, path):
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=10) as r:
        return json.loads(r.read())


def test_kill_9_and_restart_resumes_each_annotator(tmp_path):
    ds = make_fixture_dataset(tmp_path / "d", n_sessions=1, per_session=8)
    port = _free_port()
    p = _start(ds, port)
    try:
        ids = [r["item_id"] for r in _get(port, "/api/queue?annotator=ana")["items"]]
        for i in ids[:5]:
            _post(port, f"/api/items/{i}/label", {"annotator": "ana", "labels": ["good"]})
        for i in ids[:2]:
            _post(port, f"/api/items/{i}/label", {"annotator": "ben", "labels": ["bad"]})
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=20)
    port = _free_port()
    p = _start(ds, port)
    try:
        qa = _get(port, "/api/queue?annotator=ana")
        qb = _get(port, "/api/queue?annotator=ben")
        assert qa["progress"]["labeled"] == 5 and qa["resume"] == ids[5]
        assert qb["progress"]["labeled"] == 2 and qb["resume"] == ids[2]
        item = _get(port, f"/api/items/{ids[0]}?annotator=ben")
        assert item["mine"]["labels"] == ["bad"] and item["n_other_annotators"] == 1
    finally:
        p.terminate()
        p.wait(timeout=20)


def test_public_bind_is_refused_before_anything_starts(tmp_path):
    ds = make_fixture_dataset(tmp_path / "d", n_sessions=1, per_session=2)
    r = subprocess.run(
        [sys.executable, "-m", "nli_coach", "annotate", str(ds), "--host", "0.0.0.0", "--no-model"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "--allow-remote" in r.stderr
    assert not (ds / "annotations").exists()  # refused before opening anything
