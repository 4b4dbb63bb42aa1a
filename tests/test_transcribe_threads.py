"""``nli transcribe`` gives the same rows whatever the thread settings (issue 21, item 3).

numpy's OpenBLAS computes Whisper's mel features with other last bits on 2 threads than on 1, and the
n-best readings, their log probabilities, the word probabilities and a word boundary follow; Ray workers
run with ``OMP_NUM_THREADS=1``, so ``--ray`` used to give other rows than a local run. The pipeline pins
BLAS to one thread where the features are made (``corpus.speech.threads.one_blas_thread``); CTranslate2
(``--cpu-threads``) and ONNX Runtime (Silero VAD, one thread set in the code) give the same bits at 1 and 2.

Each run is a fresh ``nli transcribe`` process (thread variables are read once, at library load), on one
synthetic session, with ``OMP_NUM_THREADS`` / ``OPENBLAS_NUM_THREADS`` / ``MKL_NUM_THREADS`` unset, 1 and
2, and ``--cpu-threads`` 1 and 2. The rows must be the same bytes; only ``session.json``'s timings and the
folder's summary / config (which record the seconds and ``cpu_threads``) may differ. So that the test cannot
pass because this session happens not to be sensitive, a control runs the same session with the pin taken
out (in that process only): its rows at 1 and 2 BLAS threads must differ. Ray against local:
``tests/test_transcribe_ray.py``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from corpus.session import write_manifest
from corpus_helpers import make_session

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[1]
BLAS_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
# the control: the pin taken out before any speech module binds it (stt.py, short_window.py import the name)
UNPINNED = "import contextlib, corpus.speech.threads as t\nt.one_blas_thread = contextlib.nullcontext\n"
REPORT_BLAS = (
    "import atexit, json\n"
    "from threadpoolctl import threadpool_info\n"
    "atexit.register(lambda: print('BLAS_THREADS', json.dumps(sorted({i['num_threads'] for i in "
    "threadpool_info() if i['user_api'] == 'blas'}))))\n"
)


@pytest.fixture(scope="module")
def manifest(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("threads-session")
    return write_manifest(root / "manifest.json", [make_session(root / "s0", "s0", offset_s=0.8)])


def transcribe(manifest: Path, out: Path, blas: int | None, cpu_threads: int, pinned: bool = True) -> dict[str, bytes]:
    """Run ``nli transcribe`` in a fresh process with the BLAS thread variables at ``blas`` (``None``: unset);
    return what it wrote that must not depend on threads: ``{path: bytes}``."""
    env = {k: v for k, v in os.environ.items() if k not in BLAS_VARS}
    env.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    if blas is not None:
        env.update(dict.fromkeys(BLAS_VARS, str(blas)))
    argv = ["nli", "transcribe", str(manifest), "-o", str(out), "-j", "1", "--cpu-threads", str(cpu_threads)]
    code = (
        REPORT_BLAS + ("" if pinned else UNPINNED) + f"import sys\nsys.argv = {argv!r}\n"
        "from nli_coach.cli import main\nmain()\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=str(ROOT), capture_output=True, text=True, timeout=300, check=False
    )
    assert res.returncode == 0, f"blas={blas} cpu_threads={cpu_threads}: {res.stderr[-3000:]}"
    files: dict[str, bytes] = {}
    for p in sorted((out / "sessions").rglob("*")):
        if p.is_file():
            files[p.relative_to(out).as_posix()] = p.read_bytes()
    record = json.loads(files.pop("sessions/s0/session.json"))
    record.pop("timings_s")  # seconds: the only field that may differ
    files["sessions/s0/session.json minus timings_s"] = json.dumps(record, sort_keys=True).encode()
    files["utterances.parquet"] = (out / "utterances.parquet").read_bytes()
    for p in sorted(out.glob("data-*.arrow")):
        files[p.name] = p.read_bytes()
    blas_line = [ln for ln in res.stdout.splitlines() if ln.startswith("BLAS_THREADS ")]
    files["(BLAS threads at exit)"] = blas_line[-1].encode() if blas_line else b"?"
    return files


def differing(a: dict[str, bytes], b: dict[str, bytes]) -> list[str]:
    return sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k) and not k.startswith("("))


def run_all(manifest: Path, tmp: Path, settings: list[tuple[int | None, int, bool]]) -> list[dict[str, bytes]]:
    with ThreadPoolExecutor(2) as ex:  # two processes at a time: the scheduling varies too
        jobs = [ex.submit(transcribe, manifest, tmp / f"b{b}-c{c}-p{int(p)}", b, c, p) for b, c, p in settings]
        return [j.result() for j in jobs]


def test_the_rows_are_the_same_bytes_at_every_thread_count(manifest, tmp_path):
    settings = [(blas, cpu, True) for blas in (None, 1, 2) for cpu in (1, 2)]
    runs = run_all(manifest, tmp_path, settings)
    ref = runs[0]
    rows = [json.loads(line) for line in ref["sessions/s0/utterances.jsonl"].decode().splitlines()]
    assert len(rows) == 3 and all(r["text"] and r["hypotheses"] for r in rows), rows
    for (blas, cpu, _), files in zip(settings[1:], runs[1:]):
        diff = differing(ref, files)
        assert not diff, (
            f"OMP/OPENBLAS/MKL_NUM_THREADS={blas} --cpu-threads {cpu} wrote other bytes than with "
            f"them unset and --cpu-threads 1: {diff}"
        )


def test_without_the_blas_pin_the_same_session_gives_other_rows(manifest, tmp_path):
    """The control: the session above is sensitive to BLAS threads, so the test above cannot pass by luck."""
    one, two = run_all(manifest, tmp_path, [(1, 1, False), (2, 1, False)])
    assert two["(BLAS threads at exit)"] == b"BLAS_THREADS [2]", (
        f"BLAS did not run on 2 threads ({two['(BLAS threads at exit)']!r}; os.cpu_count()={os.cpu_count()}): "
        "this machine cannot show the thread dependence the other test guards against"
    )
    diff = differing(one, two)
    assert "sessions/s0/utterances.jsonl" in diff, (
        "without one_blas_thread the rows at 1 and 2 BLAS threads are the same bytes: this session no longer "
        "shows the thread dependence, so test_the_rows_are_the_same_bytes_at_every_thread_count cannot tell a "
        "pinned pipeline from an unpinned one; choose a session (or a check) that does"
    )
