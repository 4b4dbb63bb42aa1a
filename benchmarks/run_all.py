"""Run the benchmarks in ``benchmarks/`` one after another (``make bench``), each with its default arguments.

    .venv/bin/python benchmarks/run_all.py                 # every bench_*.py, in name order
    .venv/bin/python benchmarks/run_all.py --list          # what would run
    .venv/bin/python benchmarks/run_all.py --only classifier --only live

Each benchmark runs in its own process from the repository root (so its default ``--out`` lands where
its docstring says), its output passing straight through. A failing one is reported and the others
still run: the summary table at the end gives each one's status and wall time, and the exit status is
1 if any failed. Benchmarks are timed on a shared machine: quote the numbers they write, not these.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

BENCH_DIR = Path(__file__).resolve().parent
ROOT = BENCH_DIR.parent
PREFIX = "bench_"


@dataclass(frozen=True)
class Outcome:
    name: str
    status: str  # "ok", "FAILED (exit N)" or "interrupted"
    seconds: float

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def discover(folder: Path = BENCH_DIR) -> dict[str, Path]:
    """``{name: script}`` for every ``bench_NAME.py`` in ``folder``, in name order."""
    return {p.stem[len(PREFIX) :]: p for p in sorted(folder.glob(f"{PREFIX}*.py"))}


def select(available: dict[str, Path], only: list[str]) -> dict[str, Path]:
    """The benchmarks ``--only`` names (``live``, ``bench_live`` or ``bench_live.py``); all when none."""
    if not only:
        return available
    wanted = [n.removesuffix(".py").removeprefix(PREFIX) for n in only]
    unknown = [n for n in wanted if n not in available]
    if unknown:
        raise ValueError(f"no benchmark named {', '.join(unknown)}; available: {', '.join(available)}")
    return {n: available[n] for n in dict.fromkeys(wanted)}


def run_one(name: str, script: Path, python: str = sys.executable) -> Outcome:
    """Run one benchmark with its default arguments; its output goes to this terminal."""
    print(f"\n=== {name}: {Path(python).name} {_shown(script)}", flush=True)
    t0 = time.perf_counter()
    try:
        rc = subprocess.run([python, str(script)], cwd=ROOT).returncode
    except KeyboardInterrupt:
        return Outcome(name, "interrupted", time.perf_counter() - t0)
    return Outcome(name, "ok" if rc == 0 else f"FAILED (exit {rc})", time.perf_counter() - t0)


def _shown(script: Path) -> str:
    return str(script.relative_to(ROOT)) if script.is_relative_to(ROOT) else str(script)


def summary_table(outcomes: list[Outcome]) -> str:
    """A Markdown table: benchmark, status, wall time."""
    rows = ["| benchmark | status | wall time |", "|---|---|---:|"]
    rows += [f"| {o.name} | {o.status} | {o.seconds:.1f} s |" for o in outcomes]
    total = sum(o.seconds for o in outcomes)
    rows.append(f"| **all {len(outcomes)}** | {sum(o.ok for o in outcomes)} ok | {total:.1f} s |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="NAME",
        help="run only this benchmark (repeatable); NAME as in --list",
    )
    ap.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    a = ap.parse_args(argv)
    try:
        chosen = select(discover(), a.only)
    except ValueError as e:
        ap.error(str(e))
    if a.list:
        for name, script in chosen.items():
            print(f"{name:16} {_shown(script)}")
        return 0
    outcomes: list[Outcome] = []
    for name, script in chosen.items():
        outcomes.append(run_one(name, script))
        if outcomes[-1].status == "interrupted":
            break
    print("\n" + summary_table(outcomes))
    return 0 if outcomes and all(o.ok for o in outcomes) and len(outcomes) == len(chosen) else 1


if __name__ == "__main__":
    raise SystemExit(main())
