"""Issue 21 item 7: two ``nli rl compare`` on one ``--out`` cannot both train into it (the folder lock of
``nli transcribe``, :func:`nli_taxonomy.outdir.folder_lock`)."""

from __future__ import annotations

import subprocess
import sys

from typer.testing import CliRunner

from nli_coach.cli import app

HOLD = (
    "import sys; from nli_taxonomy.outdir import claim_output, folder_lock; "
    "out = claim_output(sys.argv[1], 'nli rl compare'); "
    "lock = folder_lock(out, sys.argv[2], 'nli rl compare'); lock.__enter__(); print('held', flush=True); sys.stdin.read()"
)


def test_a_second_compare_on_a_folder_being_written_is_refused(tmp_path):
    from rl_eval.experiment import RUN_LOCK

    out = tmp_path / "cmp"
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(out), RUN_LOCK], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        r = CliRunner().invoke(
            app,
            [
                "rl",
                "compare",
                "--config",
                "smoke",
                "--methods",
                "ppo",
                "--tasks",
                "lane_following",
                "--seeds",
                "2",
                "--steps",
                "256",
                "--eval-episodes",
                "1",
                "--out",
                str(out),
            ],
        )
        assert r.exit_code == 2, r.output
        assert f"another nli rl compare (pid {holder.pid}) is writing this folder" in r.output, r.output
        assert not (out / "experiment.json").exists()  # refused before it wrote anything
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
