"""Worker processes that end with their parent, even when it is killed with SIGKILL.

A pool worker outliving a killed ``nli transcribe`` or ``nli rl compare`` keeps writing into a folder
that a rerun is about to use, and keeps a core busy; :func:`die_with_parent` in a pool's initializer
prevents both.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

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
            libc.prctl(ctypes.c_int(pr_set_pdeathsig), ctypes.c_ulong(signal.SIGKILL), ctypes.c_ulong(0),
                       ctypes.c_ulong(0), ctypes.c_ulong(0))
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
