"""Every interval of the RL tables and reports stays inside its metric's range (issue 22): lap completion is a
percentage, so no "94.4 [86.2, 102.6]". Intervals are seeded percentile bootstraps: the same seeds' values
give the same interval, run after run."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from rl_eval import report as rl_report
from rl_eval.metrics import METRIC_RANGES, mean_ci

# seeds where a t-interval leaves [0, 100]: most laps finished, a few not
NEAR_TOP = [100.0] * 16 + [95.0, 90.0, 40.0, 30.0]
NEAR_BOTTOM = [0.0] * 16 + [5.0, 10.0, 60.0, 70.0]


def _t_interval(x: list[float]) -> tuple[float, float]:
    from scipy import stats

    a = np.asarray(x)
    h = stats.t.ppf(0.975, len(a) - 1) * a.std(ddof=1) / math.sqrt(len(a))
    return a.mean() - h, a.mean() + h


def test_the_examples_would_leave_the_range_with_a_t_interval():
    assert _t_interval(NEAR_TOP)[1] > 100 and _t_interval(NEAR_BOTTOM)[0] < 0


@pytest.mark.parametrize("values", [NEAR_TOP, NEAR_BOTTOM, [100.0, 100.0, 0.0], [100.0] * 5, [37.5, 80.0]])
def test_an_interval_never_leaves_the_range_of_its_values(values):
    ci = mean_ci(values)
    assert min(values) <= ci.lo <= ci.mean <= ci.hi <= max(values), ci
    assert ci.fmt(1).startswith(f"{ci.mean:.1f} [")


def test_intervals_are_deterministic():
    assert mean_ci(NEAR_TOP) == mean_ci(list(NEAR_TOP))
    np.random.seed(123)  # the global generator plays no part
    assert mean_ci(NEAR_TOP).to_dict() == mean_ci(NEAR_TOP).to_dict()


def _results(rng: np.random.Generator) -> list[dict]:
    out = []
    for task in ("lane_following", "full_lap"):
        for method in ("dyna_ppo", "dyna_ppo_nli_bc_text"):
            for seed in range(12):
                lap = float(rng.choice([100.0, 100.0, 100.0, rng.uniform(0, 100)]))
                out.append(
                    {
                        "task": task,
                        "method": method,
                        "seed": seed,
                        "success_rate": float(rng.choice([0.0, 100.0, 100.0])),
                        "lap_completion_pct": lap,
                        "collision_free_pct": float(rng.choice([100.0, 100.0, 90.0])),
                        "cumulative_reward": float(rng.normal(200, 80)),
                        "avg_deviation_m": float(rng.uniform(0, 1)),
                        "instructions_spoken": int(rng.integers(0, 200)),
                        "overridden_share": float(rng.uniform(0, 0.02)),
                        "env_steps_per_s": float(rng.uniform(100, 900)),
                        "channel_accuracy": 1.0,
                        "collisions_per_1k_steps": float(rng.choice([0.0, 0.0, 3.0])),
                        "train_collisions_per_1k_steps": float(rng.uniform(0, 2)),
                        "curve": [
                            {
                                "global_step": 1024 * (i + 1),
                                "success_rate": 100.0 * (i > 3),
                                "lap_completion_pct": min(100.0, 20.0 * i),
                            }
                            for i in range(8)
                        ],
                    }
                )
    return out


def _assert_inside(cell: dict, where: str) -> None:
    for metric, (low, high) in METRIC_RANGES.items():
        d = cell.get(metric)
        if d and d["n"] > 1 and d["lo"] is not None and math.isfinite(d["lo"]):
            assert low <= d["lo"] <= d["mean"] <= d["hi"] <= high, (where, metric, d)


def test_no_interval_of_a_comparison_leaves_its_metrics_range():
    agg = rl_report.aggregate(_results(np.random.default_rng(0)))
    for task, methods in agg.items():
        for m, cell in methods.items():
            _assert_inside(cell, f"{task}/{m}")
    table = rl_report.results_table(agg, "lane_following", "full_lap", "t")
    for lo, hi in re.findall(r"\[(-?[\d.]+), (-?[\d.]+)\]", table):
        assert float(lo) <= float(hi)
    lap_cells = [line.split("|")[3] for line in table.splitlines() if line.startswith("| Dyna")]
    assert all(0 <= float(x) <= 100 for c in lap_cells for x in re.findall(r"[\d.]+", c.split("[")[1])), lap_cells


def test_pooled_intervals_stay_in_range_with_or_without_the_seeds_values():
    halves = [NEAR_TOP[:10], NEAR_TOP[10:]]
    exact = rl_report.pool_stats([mean_ci(h).to_dict() for h in halves], METRIC_RANGES["lap_completion_pct"])
    assert exact == mean_ci(NEAR_TOP).to_dict()
    # a summary.json from before issue 22 kept mean, std and n only
    old = [{k: v for k, v in mean_ci(h).to_dict().items() if k != "values"} for h in halves]
    pooled = rl_report.pool_stats(old, METRIC_RANGES["lap_completion_pct"])
    assert 0 <= pooled["lo"] <= pooled["mean"] <= pooled["hi"] <= 100, pooled
    assert pooled["mean"] == pytest.approx(np.mean(NEAR_TOP))
