"""nli_taxonomy.processes.ProcessReaper: what its owner started ends with it after kill -9 (the private Ray
instance of `nli transcribe --ray local` relies on it; tests/test_transcribe_ray.py checks that end to end), and a
clean close kills nothing."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the reaper reads /proc")

OWNER = """
import subprocess, sys, time
from nli_taxonomy.processes import ProcessReaper
r = ProcessReaper()
# its own session and process group: only the marker ties it to the owner
env = None if sys.argv[1] != "bare" else {"PATH": "/usr/bin:/bin"}  # "bare": a child with an environment of its own
child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], start_new_session=True, env=env)
if sys.argv[1] == "close":
    r.close()
print(child.pid, r._proc.pid, flush=True)
time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _owner(mode: str):
    p = subprocess.Popen([sys.executable, "-c", OWNER, mode], stdout=subprocess.PIPE, text=True, start_new_session=True)
    child, watchdog = (int(x) for x in p.stdout.readline().split())
    return p, child, watchdog


def _wait_gone(pids, seconds: float) -> list[int]:
    end = time.monotonic() + seconds
    while time.monotonic() < end and any(_alive(x) for x in pids):
        time.sleep(0.1)
    return [x for x in pids if _alive(x)]


def _owner_dies_and_takes_along(mode: str, check=lambda child: None) -> None:
    """kill -9 of an owner started in ``mode``: its child and the watchdog are gone within 8 s."""
    p, child, watchdog = _owner(mode)
    try:
        assert _alive(child) and _alive(watchdog)
        check(child)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        assert _wait_gone([child, watchdog], 8) == []
    finally:
        for pid in (p.pid, child, watchdog):
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


def test_what_the_owner_started_dies_with_it_after_kill_9():
    _owner_dies_and_takes_along("keep")


def test_a_child_without_the_marker_dies_with_the_owner_too():
    """Ray sometimes starts its agents with an environment of their own (no marker): the watchdog also reaps
    the owner's descendants it saw (the cause of a flaky kill -9 test in a full-suite run)."""

    def unmarked(child: int) -> None:
        with open(f"/proc/{child}/environ", "rb") as f:
            assert b"NLI_PROCESS_OWNER" not in f.read()
        time.sleep(1.0)  # the watchdog's next look at the process tree

    _owner_dies_and_takes_along("bare", unmarked)


def test_a_clean_close_kills_nothing():
    p, child, watchdog = _owner("close")
    try:
        assert _wait_gone([watchdog], 5) == []  # the watchdog ended with the close
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        time.sleep(1.5)
        assert _alive(child)  # closed: the owner's death no longer takes it along
    finally:
        for pid in (p.pid, child, watchdog):
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
