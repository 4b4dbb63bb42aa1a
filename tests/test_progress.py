"""Long work says what it is doing when its output is piped (make demo, a log): a line at least every
10 s (here a fraction of a second), with how far it is and the time left."""

from __future__ import annotations

import io
import re
import time

from nli_taxonomy.progress import Progress, fmt_seconds, track
from nli_taxonomy.training import EpochLog, EpochPrinter


def test_piped_progress_prints_a_line_while_one_item_takes_long_and_at_the_end():
    out = io.StringIO()
    with Progress("runs", total=2, unit="run", file=out, every_s=0.1) as p:
        assert not p.bar  # a StringIO is no terminal: plain lines
        time.sleep(0.35)  # the first run trains: silence is not allowed to last
        p.advance(note="last: a")
        p.advance()
    lines = out.getvalue().splitlines()
    assert lines[0] == "runs: 2 run to do"
    beats = [x for x in lines if x.startswith("runs: 0/2 run (0%), ")]
    assert len(beats) >= 2 and all("eta ?" in x for x in beats), lines
    assert re.fullmatch(r"runs: done, 2/2 run in \d+s", lines[-1]), lines


def test_progress_off_prints_nothing_and_track_counts_what_it_yields():
    out = io.StringIO()
    with Progress("x", total=3, file=out, enabled=False) as p:
        p.advance()
    assert out.getvalue() == ""
    assert list(track([1, 2, 3], "items", file=out, every_s=0)) == [1, 2, 3]
    assert "items: 3/3 item (100%)" in out.getvalue() and out.getvalue().endswith("items: done, 3/3 item in 0s\n")


def test_fmt_seconds():
    assert [fmt_seconds(s) for s in (4.4, 65, 3725, float("inf"))] == ["4s", "1m05s", "1h02m", "?"]


def test_epoch_lines_come_at_least_every_interval_with_the_time_left():
    lines: list[str] = []
    slow = EpochPrinter(300, 30, log_every=1000, every_s=0.0, print_line=lines.append, prefix="cv fold 1/5  ")
    quiet = EpochPrinter(300, 30, log_every=1000, every_s=3600, print_line=lines.append, line_on_best=False)
    for p in (slow, quiet):
        for ep in range(1, 6):
            p(EpochLog(ep, 1.0, 1.0, 0.5, ep == 1, 2.0))
    assert len(lines) == 5 + 1  # every epoch once the interval passes; else only the first
    # 2 s/epoch, best at epoch 1: patience 30 stops it after epoch 31 at the soonest, 300 epochs at the latest
    assert lines[4] == "cv fold 1/5  epoch 5/300  val_acc 0.5000  [2.00 s/epoch, 10s elapsed, eta 52s..9m50s]"
