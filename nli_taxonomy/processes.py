"""Worker processes that end with their parent, even when it is killed with SIGKILL.

A pool worker outliving a killed ``nli transcribe`` or ``nli rl compare`` keeps writing into a folder
that a rerun is about to use, and keeps a core busy; :func:`die_with_parent` in a pool's initializer
prevents both. Processes we do not start ourselves (a private Ray instance's daemons and agents) get a
:class:`ProcessReaper` instead: a watchdog that kills them when their owner dies.
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import threading
import time
import uuid

PARENT_POLL_S = 0.5
"""How often a worker's watchdog checks that its parent is still alive."""


def die_with_parent(parent_pid: int, kernel_signal: bool = True) -> None:
    """End this process when ``parent_pid`` (its parent) ends, even by kill -9.

    Linux: ``prctl(PR_SET_PDEATHSIG, SIGKILL)`` (the kernel kills us with the parent). Everywhere, too: a
    daemon thread that exits when the parent pid changes (we were re-parented), every :data:`PARENT_POLL_S`.

    ``kernel_signal=False``: the watchdog only. Linux sends the parent-death signal when the *thread* that
    started the child ends, and ``multiprocessing.Pool`` starts replacement workers (``maxtasksperchild``)
    from a helper thread that ends at ``terminate()``: the signal would kill idle workers that hold the
    pool's queue lock, and ``terminate()`` would then wait for that lock forever.
    """
    if kernel_signal and sys.platform.startswith("linux"):
        try:
            import ctypes

            libc = ctypes.CDLL(None, use_errno=True)
            pr_set_pdeathsig = 1
            libc.prctl(
                ctypes.c_int(pr_set_pdeathsig),
                ctypes.c_ulong(signal.SIGKILL),
                ctypes.c_ulong(0),
                ctypes.c_ulong(0),
                ctypes.c_ulong(0),
            )
        except (OSError, AttributeError):  # no libc prctl: the watchdog still works
            pass
    if os.getppid() != parent_pid:  # the parent died before the request took effect
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(PARENT_POLL_S)
            if os.getppid() != parent_pid:
                os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


REAPER_ENV = "NLI_PROCESS_OWNER"
"""The marker a :class:`ProcessReaper` puts in the environment: every process started after it inherits it."""
REAP_FOR_S = 10.0
"""How long the watchdog keeps killing marked processes after the owner died (they may still be starting)."""


def marked_processes(marker: str, skip: frozenset[int] = frozenset()) -> list[int]:
    """Pids of this user's processes whose environment holds ``REAPER_ENV=marker`` (Linux /proc; [] elsewhere)."""
    needle = f"{REAPER_ENV}={marker}".encode()
    found = []
    try:
        names = os.listdir("/proc")
    except OSError:
        return []
    for d in names:
        if not d.isdigit() or int(d) in skip:
            continue
        try:
            with open(f"/proc/{d}/environ", "rb") as f:
                env = f.read().split(b"\0")
        except OSError:  # gone, or another user's
            continue
        if needle in env:
            found.append(int(d))
    return found


def _stat(pid: str) -> tuple[int, str] | None:
    """(parent pid, start time) of a process from ``/proc/PID/stat`` (None when it is gone)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return int(fields[1]), fields[19].decode()


def descendants(root: int) -> dict[int, str]:
    """``{pid: start time}`` of every living descendant of ``root`` (Linux /proc; {} elsewhere)."""
    try:
        names = [d for d in os.listdir("/proc") if d.isdigit()]
    except OSError:
        return {}
    info = {int(d): st for d in names if (st := _stat(d)) is not None}
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in info.items():
        children.setdefault(ppid, []).append(pid)
    out, todo = {}, [root]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in out:
                out[c] = info[c][1]
                todo.append(c)
    return out


def reap(marker: str, skip: frozenset[int], for_s: float = REAP_FOR_S, known: dict[int, str] | None = None) -> None:
    """SIGKILL every marked process, and every process in ``known`` that is still the same process (its
    start time), until none is left (1 s without one) or ``for_s`` is over."""
    end, quiet_since = time.monotonic() + for_s, None
    known = dict(known or {})
    while time.monotonic() < end:
        pids = marked_processes(marker, skip)
        for pid, started in list(known.items()):
            st = _stat(str(pid))
            if st is None or st[1] != started:
                known.pop(pid)  # gone (or its pid reused): never kill a stranger
            elif pid not in skip and pid not in pids:
                pids.append(pid)
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        if pids:
            quiet_since = None
        elif quiet_since is None:
            quiet_since = time.monotonic()
        elif time.monotonic() - quiet_since > 1.0:
            return
        time.sleep(0.1)


class ProcessReaper:
    """Everything this process starts from now on, and everything those start, ends with it, even after kill -9.

    For daemons that outlive their starter (a private Ray instance: Ray's DashboardAgent and RuntimeEnvAgent
    wait forever on the dead GCS when their raylet dies). A marker goes into ``os.environ``, so every process
    started afterwards inherits it, and a watchdog process (its own session, so Ctrl-C does not end it first)
    waits on a pipe from this one: at end of file, or when it is re-parented, this process is gone, and it
    kills every marked process. :meth:`close` (after a clean shutdown) ends the watchdog without killing
    anything and takes the marker out of the environment. Linux: the marker is read from ``/proc``;
    elsewhere the watchdog finds nothing to kill.
    """

    def __init__(self) -> None:
        self.marker = uuid.uuid4().hex
        self._previous = os.environ.get(REAPER_ENV)
        self._proc = subprocess.Popen(
            [sys.executable, os.path.abspath(__file__), str(os.getpid()), self.marker],  # by path: no package import
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
            env={k: v for k, v in os.environ.items() if k != REAPER_ENV},
        )
        os.environ[REAPER_ENV] = self.marker

    def close(self, timeout_s: float = 10.0) -> None:
        """The processes ended cleanly: stop the watchdog (it kills nothing) and drop the marker."""
        if self._previous is None:
            os.environ.pop(REAPER_ENV, None)
        else:
            os.environ[REAPER_ENV] = self._previous
        if self._proc.poll() is None:
            try:
                self._proc.stdin.write(b"done\n")
                self._proc.stdin.close()
                self._proc.wait(timeout_s)
            except (OSError, subprocess.TimeoutExpired):
                self._proc.kill()
                self._proc.wait()


def _watch(parent_pid: int, marker: str) -> None:
    """The watchdog of :class:`ProcessReaper`: wait for ``done`` (clean end) or for the parent to go, then reap.

    Besides the marked processes it reaps every descendant of the parent it saw while the parent lived: a
    daemon that a child started with an environment of its own (Ray's agents, now and then) carries no
    marker, but it was in the parent's process tree."""
    buf = b""
    known: dict[int, str] = {}
    while True:
        known.update(descendants(parent_pid))
        ready, _, _ = select.select([0], [], [], PARENT_POLL_S)
        if ready:
            chunk = os.read(0, 4096)
            if not chunk:
                break  # every writer is gone: the owner died
            buf += chunk
            if b"done\n" in buf:
                return
        elif os.getppid() != parent_pid:
            break
    reap(marker, frozenset({os.getpid(), parent_pid}), known=known)


if __name__ == "__main__":
    _watch(int(sys.argv[1]), sys.argv[2])
