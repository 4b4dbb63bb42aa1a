"""The CI gate in tests/conftest.py: with CI=true a skipped test fails the session and is listed with its reason.

Each case runs a real pytest in a subprocess on a tiny test file, next to a copy of the suite's own conftest.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

CONFTEST = Path(__file__).with_name("conftest.py")

TINY = """
import pytest

def test_passes():
    assert True

def test_skips():
    pytest.skip("no frobnicator on this machine")

@pytest.mark.skipif(True, reason="espeak-ng missing (pretend)")
def test_skipif():
    pass

@pytest.mark.xfail(reason="known bug", strict=True)
def test_xfail():
    assert False
"""

ALL_PASS = """
import pytest

def test_passes():
    assert True

@pytest.mark.xfail(reason="known bug", strict=True)
def test_xfail():
    assert False
"""

MODULE_SKIP = """
import pytest

nope = pytest.importorskip("no_such_module_nli_xyz")

def test_never_runs():
    assert nope
"""


def _run(tmp_path: Path, body: str, ci: str | None, *args: str) -> subprocess.CompletedProcess:
    shutil.copy(CONFTEST, tmp_path / "conftest.py")
    (tmp_path / "test_tiny.py").write_text(body)
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "PYTEST_ADDOPTS", "PYTEST_PLUGINS")}
    if ci is not None:
        env["CI"] = ci
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "--rootdir",
            str(tmp_path),
            str(tmp_path / "test_tiny.py"),
            *args,
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize("ci", ["true", "1", "TRUE"])
def test_under_ci_a_skip_fails_the_session_and_is_listed_with_its_reason(tmp_path, ci):
    r = _run(tmp_path, TINY, ci)
    out = r.stdout + r.stderr
    assert r.returncode == 1, out
    assert "1 passed" in out and "2 skipped" in out and "1 xfailed" in out, out
    assert "CI: 2 skipped test(s) fail this run" in out, out
    assert "SKIPPED test_tiny.py::test_skips: no frobnicator on this machine" in out, out
    assert "SKIPPED test_tiny.py::test_skipif: espeak-ng missing (pretend)" in out, out
    assert "test_xfail:" not in out.split("CI: 2 skipped")[1], "an xfail is not a skip"


@pytest.mark.parametrize("ci", [None, "", "0", "false", "no"])
def test_outside_ci_a_skip_is_only_reported(tmp_path, ci):
    r = _run(tmp_path, TINY, ci)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    assert "2 skipped" in out and "fail this run" not in out, out


def test_under_ci_a_module_skipped_at_collection_fails_too(tmp_path):
    r = _run(tmp_path, MODULE_SKIP, "true")
    out = r.stdout + r.stderr
    assert r.returncode == 1, out
    assert "SKIPPED test_tiny.py: could not import 'no_such_module_nli_xyz'" in out, out


def test_under_ci_no_skip_means_no_change(tmp_path):
    r = _run(tmp_path, ALL_PASS, "true")
    out = r.stdout + r.stderr
    assert r.returncode == 0 and "1 passed, 1 xfailed" in out and "fail this run" not in out, out


def test_under_ci_a_real_failure_keeps_its_exit_status(tmp_path):
    r = _run(tmp_path, TINY + "\ndef test_fails():\n    assert 1 == 2\n", "true")
    out = r.stdout + r.stderr
    assert r.returncode == 1 and "1 failed" in out and "CI: 2 skipped" in out, out
    r = _run(tmp_path, TINY, "true", "--collect-only")
    assert r.returncode == 0, r.stdout + r.stderr  # nothing ran, nothing skipped


def test_deselected_tests_are_not_skips(tmp_path):
    body = "import pytest\n\n@pytest.mark.slow\ndef test_slow():\n    pass\n\ndef test_fast():\n    pass\n"
    r = _run(tmp_path, body, "true", "-m", "not slow", "-W", "ignore::pytest.PytestUnknownMarkWarning")
    out = r.stdout + r.stderr
    assert r.returncode == 0 and "1 passed, 1 deselected" in out, out
