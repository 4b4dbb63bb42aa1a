"""Fixtures shared by several test files, and the CI gate on skipped tests.

Under CI (the environment variable ``CI`` set to a true value: ``CI=true``, as CI services set it), a
skipped test fails the session: every dependency the suite uses is installed by ``make install`` (the
Python packages, dev extras included, and the Debian packages), so a skip there means a broken install,
and a green run that quietly skipped the integration tests would hide it. The skipped tests and their
reasons are listed at the end of the run. Deselected tests (``-m "not integration"``) and xfails are not
skips. Outside CI a skip is reported as usual and does not change the exit status.
"""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import pytest


def ci_enabled(environ=None) -> bool:
    """``CI`` set to a true value (``true``, ``1``, ``yes``...; not empty, ``0``, ``false``, ``no``, ``off``)."""
    v = (os.environ if environ is None else environ).get("CI", "")
    return v.strip().lower() not in ("", "0", "false", "no", "off")


class SkipGate:
    """Collects every skip (of a test, or of a whole module at collection) and fails the session under CI."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.skips: list[tuple[str, str]] = []

    @staticmethod
    def _reason(report) -> str:
        lr = report.longrepr
        if isinstance(lr, tuple) and len(lr) == 3:  # (path, lineno, "Skipped: why")
            msg = str(lr[2])
            return msg[len("Skipped: ") :] if msg.startswith("Skipped: ") else msg
        return str(lr)

    def _record(self, report) -> None:
        if report.skipped and not hasattr(report, "wasxfail"):
            where = report.nodeid or str(getattr(report, "fspath", "?"))
            self.skips.append((where, self._reason(report)))

    def pytest_runtest_logreport(self, report) -> None:
        self._record(report)

    def pytest_collectreport(self, report) -> None:
        self._record(report)

    @pytest.hookimpl(trylast=True)
    def pytest_sessionfinish(self, session, exitstatus) -> None:
        if (
            self.enabled
            and self.skips
            and session.exitstatus in (pytest.ExitCode.OK, pytest.ExitCode.NO_TESTS_COLLECTED)
        ):
            session.exitstatus = pytest.ExitCode.TESTS_FAILED

    def pytest_terminal_summary(self, terminalreporter) -> None:
        if not (self.enabled and self.skips):
            return
        tr = terminalreporter
        tr.section(f"CI: {len(self.skips)} skipped test(s) fail this run", sep="=", red=True, bold=True)
        tr.line("CI is set: every dependency is installed by `make install`, so a skip means a broken install.")
        for nodeid, reason in self.skips:
            tr.line(f"SKIPPED {nodeid}: {reason}", red=True)


def pytest_configure(config) -> None:
    config.pluginmanager.register(SkipGate(ci_enabled()), "nli-ci-skip-gate")


# --------------------------------------------------------------------------- installed tools and entry points
@pytest.fixture(scope="session")
def espeak_ng() -> str:
    """The Debian espeak-ng binary (the default TTS voice, ``espeak:``). `make sysdeps` installs it, so a
    machine without it is a broken install: the test fails, it does not skip."""
    import shutil

    path = shutil.which("espeak-ng")
    if path is None:
        pytest.fail(
            "the Debian package espeak-ng is not installed (no espeak-ng on PATH): run `make sysdeps` "
            "(apt-get install espeak-ng)",
            pytrace=False,
        )
    return path


REPO = Path(__file__).resolve().parents[1]


def nli_console_script() -> tuple[str, str]:
    """``(module, function)`` of the ``nli`` console script as pyproject.toml declares it (what `make install`
    installs): the tests follow the root CLI wherever it lives (``nli_coach.cli`` today)."""
    import tomllib

    spec = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["project"]["scripts"]["nli"]
    module, _, func = spec.partition(":")
    return module.strip(), func.strip()


def nli_cli_app():
    """The Typer app behind the ``nli`` console script (the ``app`` of the script's module)."""
    from importlib import import_module

    return import_module(nli_console_script()[0]).app


@pytest.fixture(scope="session")
def nli_app():
    """The ``nli`` Typer app (see :func:`nli_cli_app`)."""
    return nli_cli_app()


@pytest.fixture(scope="session")
def model_dir(tmp_path_factory):
    """A classifier on a 2-layer BERT, overfit to the taxonomy's own examples (seconds to train)."""
    import torch

    from nli_taxonomy import load_taxonomy
    from nli_taxonomy.tiny import fixture_examples, make_tiny_bert, tiny_training_args
    from nli_taxonomy.training import train_classifier

    mp = pytest.MonkeyPatch()
    mp.setenv("NLI_COACH_CACHE", str(tmp_path_factory.mktemp("onnx-cache")))
    torch.set_num_threads(1)
    tax = load_taxonomy()
    enc = make_tiny_bert(tmp_path_factory.mktemp("bert"))
    ex = fixture_examples(tax)
    args = tiny_training_args(enc)
    clf, _ = train_classifier(ex, ex, tax, args, on_epoch=lambda e: None, progress=False)
    yield clf.save_pretrained(tmp_path_factory.mktemp("m") / "model")
    mp.undo()


@pytest.fixture(scope="module")
def interp(model_dir):
    """The tiny model's interpreter with threshold and margin off: only the safety rules stand between a
    probability vector and its command."""
    from nli_taxonomy.interpreter import Interpreter

    return Interpreter.from_pretrained(model_dir, threshold=0.0, margin=0.0)


# --------------------------------------------------------------------------- servers and browsers for tests
CHROMIUM = __import__("shutil").which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = __import__("shutil").which("chromedriver") or "/usr/bin/chromedriver"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on (now)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServedApp:
    """An ASGI app served by a real uvicorn in a thread on 127.0.0.1 (a real HTTP parser, real sockets)."""

    def __init__(self, app, port: int | None = None) -> None:
        import threading
        import time

        import uvicorn

        self.port = port or free_port()
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.time() + 30
        while not self.server.started and time.time() < deadline:
            time.sleep(0.05)
        assert self.server.started, "uvicorn did not start"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=10)


def start_chromium(tmp_path, *extra_flags: str):
    """A real headless Chromium (Debian's chromium + chromium-driver: `make sysdeps`); the caller quits it."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if not os.path.exists(p)]
    if missing:  # `make sysdeps` installs both: a machine without them is a broken install, not a skip
        pytest.fail(
            f"Debian chromium / chromium-driver missing ({', '.join(missing)}): run `make sysdeps` "
            "(apt-get install chromium chromium-driver)",
            pytrace=False,
        )
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for flag in (
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--disable-dev-shm-usage",
        "--window-size=1280,900",
        f"--user-data-dir={tmp_path / 'profile'}",
        *extra_flags,
    ):
        opts.add_argument(flag)
    d = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    d.set_script_timeout(30)
    return d


def wait_for(cond, timeout: float = 20.0, what: str = "condition"):
    """Poll ``cond`` until it returns something true; fail naming ``what`` after ``timeout`` seconds."""
    import time

    deadline = time.time() + timeout
    while time.time() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


# ---- processes (kill -9 tests) ----
def child_pids(pid: int) -> list[int]:
    """The live child processes of ``pid`` (from /proc; zombies do not count)."""
    kids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            kids.append(int(d.name))
    return kids


def pid_alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2 :].split()[0] != "Z"


def reap(proc: subprocess.Popen, pids: list[int]) -> None:
    """Test cleanup: end what this test started, by pid."""
    for pid in [proc.pid, *pids]:
        if pid_alive(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    proc.wait(timeout=10)
