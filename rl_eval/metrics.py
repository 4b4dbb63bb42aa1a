"""The paper's test metrics (Sec. 5.1) and what it lacks: intervals across seeds, steps to a target.

Per test episode: success (lane following: never left the road; avoidance: never collided; full
lap: finished the lap), lap completion ``P = Length_c / Length * 100``, cumulative reward (the
undiscounted sum of the paper's reward) and average lane deviation (m from the lane centre).
Safety next to them in every table: collisions per 1,000 env steps, in test and during training.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np


@dataclass
class EpisodeMetrics:
    success: bool
    lap_completion_pct: float
    cumulative_reward: float
    avg_deviation_m: float
    steps: int
    terminal: str | None
    collided: bool = False


def run_episode(
    env, policy: Callable[[np.ndarray], np.ndarray], seed: int, frames: list | None = None
) -> EpisodeMetrics:
    """One test episode with ``policy``; ``frames`` (a list) collects rgb_array renders."""
    obs, info = env.reset(seed=seed)
    done = False
    total, devs, steps = 0.0, [], 0
    terminal = None
    if frames is not None:
        frames.append(env.render())
    while not done:
        obs, r, term, trunc, info = env.step(policy(obs))
        total += r
        devs.append(abs(info["lateral_m"]))
        steps += 1
        done = term or trunc
        terminal = info["terminal"]
        if frames is not None:
            frames.append(env.render())
    task = env.unwrapped.task.task
    if task == "lane_following":
        success = terminal is None
    elif task == "avoidance":
        success = terminal != "collision"
    else:
        success = bool(info.get("lap_done", False))
    return EpisodeMetrics(
        success=bool(success),
        lap_completion_pct=100.0 * min(info["progress"], 1.0),
        cumulative_reward=float(total),
        avg_deviation_m=float(np.mean(devs)) if devs else 0.0,
        steps=steps,
        terminal=terminal,
        collided=terminal == "collision" or bool(info.get("crashed", False)),
    )


def summarize_episodes(eps: list[EpisodeMetrics]) -> dict[str, float]:
    """The paper's metrics over a set of test episodes (success rate in %, as in Tables 2 and 3)."""
    return {
        "success_rate": 100.0 * float(np.mean([e.success for e in eps])),
        "lap_completion_pct": float(np.mean([e.lap_completion_pct for e in eps])),
        "cumulative_reward": float(np.mean([e.cumulative_reward for e in eps])),
        "avg_deviation_m": float(np.mean([e.avg_deviation_m for e in eps])),
        "collisions_per_1k_steps": collisions_per_1k(sum(e.collided for e in eps), sum(e.steps for e in eps)),
        "collision_free_pct": 100.0 * float(np.mean([not e.collided for e in eps])),
        "episodes": len(eps),
    }


def collisions_per_1k(collisions: int, steps: int) -> float:
    """Collisions per 1,000 env steps (0 when nothing was driven)."""
    return 1000.0 * collisions / steps if steps else 0.0


def evaluate(env, policy, episodes: int, seed0: int = 10_000) -> dict[str, float]:
    return summarize_episodes([run_episode(env, policy, seed0 + i) for i in range(episodes)])


# t_{0.975, df} for small samples (two-sided 95%); beyond 30 the normal 1.96 is close enough
_T975 = {
    1: 12.706,
    2: 4.303,
    3: 3.182,
    4: 2.776,
    5: 2.571,
    6: 2.447,
    7: 2.365,
    8: 2.306,
    9: 2.262,
    10: 2.228,
    11: 2.201,
    12: 2.179,
    13: 2.160,
    14: 2.145,
    15: 2.131,
    16: 2.120,
    17: 2.110,
    18: 2.101,
    19: 2.093,
    20: 2.086,
    25: 2.060,
    30: 2.042,
}


def t975(df: int) -> float:
    if df <= 0:
        return float("nan")
    if df in _T975:
        return _T975[df]
    keys = sorted(k for k in _T975 if k <= df)
    return _T975[keys[-1]] if df <= 30 else 1.96


METRIC_RANGES: dict[str, tuple[float, float]] = {
    "success_rate": (0.0, 100.0),
    "lap_completion_pct": (0.0, 100.0),
    "collision_free_pct": (0.0, 100.0),
    "overridden_share": (0.0, 1.0),
    "channel_accuracy": (0.0, 1.0),
    "avg_deviation_m": (0.0, math.inf),
    "instructions_spoken": (0.0, math.inf),
    "env_steps_per_s": (0.0, math.inf),
    "steps_to_target": (0.0, math.inf),
    "collisions_per_1k_steps": (0.0, math.inf),
    "train_collisions_per_1k_steps": (0.0, math.inf),
}
"""the values a metric can take (unlisted: any real number); no interval leaves them"""

N_BOOT = 10_000
"""bootstrap resamples of the seeds behind every interval (seeded: the same values give the same interval)"""


@dataclass
class MeanCI:
    """Mean across seeds with a two-sided 95% percentile-bootstrap interval.

    A percentile interval is made of resampled means, so it never leaves the range of the values, nor
    therefore the metric's (a t-interval gave lap completion 94.4 [86.2, 102.6] on fresh seeds). ``values``
    (the seeds' values) lets disjoint seed sets be pooled exactly (:func:`rl_eval.report.pool_stats`)."""

    mean: float
    lo: float
    hi: float
    n: int
    std: float
    values: list[float] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def fmt(self, digits: int = 1) -> str:
        if self.n < 2 or math.isnan(self.lo):
            return f"{self.mean:.{digits}f}"
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"


def bootstrap_ci(x: np.ndarray, n_boot: int = N_BOOT, seed: int = 0) -> tuple[float, float]:
    """The 2.5 and 97.5 percentiles of the mean of ``x`` resampled with replacement ``n_boot`` times."""
    rng = np.random.default_rng(seed)
    means = x[rng.integers(len(x), size=(n_boot, len(x)))].mean(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def mean_ci(values) -> MeanCI:
    """The mean of ``values`` (None and NaN left out) with its bootstrap interval.

    >>> ci = mean_ci([1.0, 2.0, 3.0])
    >>> ci.mean, 1.0 <= ci.lo <= ci.hi <= 3.0
    (2.0, True)
    """
    x = np.asarray(
        [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))], dtype=np.float64
    )
    n = len(x)
    if n == 0:
        return MeanCI(float("nan"), float("nan"), float("nan"), 0, float("nan"))
    m = float(x.mean())
    if n < 2:
        return MeanCI(m, float("nan"), float("nan"), n, float("nan"), x.tolist())
    lo, hi = bootstrap_ci(x)
    return MeanCI(m, min(lo, m), max(hi, m), n, float(x.std(ddof=1)), x.tolist())


def steps_to_target(curve: list[dict], key: str, target: float) -> int | None:
    """First env step at which a learning-curve point reaches ``target`` (None = never)."""
    for p in curve:
        if p.get(key) is not None and p[key] >= target:
            return int(p["global_step"])
    return None
