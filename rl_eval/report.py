"""Reports of a finished comparison: tables shaped like the paper's Tables 2 and 3, learning curves,
a test-episode video per method, and the robustness (instruction error) sensitivity.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from nli_taxonomy.atomic import atomic_path, atomic_write_bytes, atomic_write_json, atomic_write_text
from rl_eval.experiment import collect_results, config_diff, union, with_new_defaults
from rl_eval.methods import METHOD_LABELS
from rl_eval.metrics import METRIC_RANGES, mean_ci


def _label(m: str) -> str:
    return METHOD_LABELS.get(m, m)


def aggregate(results: list[dict[str, Any]], target: float = 90.0) -> dict[str, dict[str, dict[str, Any]]]:
    """{task: {method: {metric: MeanCI dict}}} across seeds."""
    from rl_eval.metrics import steps_to_target

    by = defaultdict(lambda: defaultdict(list))
    for r in results:
        if "error" not in r:
            r = dict(r)
            # env steps until the evaluation policy reaches the target: 90% success (lane following) or
            # 90% lap completion (lap tasks), from the learning curve
            key = "success_rate" if r["task"] == "lane_following" else "lap_completion_pct"
            r["steps_to_target"] = steps_to_target(r.get("curve") or [], key, target)
            # how PPO treated the coach's actions, averaged over the coached epochs (rl_eval.algos.ppo.EpochLog)
            for k in ("override_advantage", "override_logp_gain"):
                vals = [e[k] for e in r.get("curve") or [] if e.get(k) is not None]
                r[k] = float(np.mean(vals)) if vals else None
            by[r["task"]][r["method"]].append(r)
    keys = (
        "success_rate",
        "lap_completion_pct",
        "cumulative_reward",
        "avg_deviation_m",
        "instructions_spoken",
        "overridden_share",
        "env_steps_per_s",
        "steps_to_target",
        "channel_accuracy",
        "override_advantage",
        "override_logp_gain",
        "collisions_per_1k_steps",
        "collision_free_pct",
        "train_collisions_per_1k_steps",
    )
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for task, methods in by.items():
        out[task] = {}
        for m, runs in methods.items():
            agg = {k: mean_ci([r.get(k) for r in runs]).to_dict() for k in keys}
            agg["seeds"] = sorted(r["seed"] for r in runs)
            agg["steps_to_target_reached"] = sum(r.get("steps_to_target") is not None for r in runs)
            out[task][m] = agg
    return out


_NONE = {"n": 0, "mean": None, "lo": None, "hi": None}
"""a metric that older result folders (pooled from summary.json) do not have"""


def _fmt(d: dict, digits: int = 1) -> str:
    """``mean [lo, hi]`` (the interval is bounded where it is made: :class:`rl_eval.metrics.MeanCI`)."""
    if d["n"] == 0 or d["mean"] is None or np.isnan(d["mean"]):
        return "–"
    if d["n"] < 2 or np.isnan(d["lo"]):
        return f"{d['mean']:.{digits}f}"
    return f"{d['mean']:.{digits}f} [{d['lo']:.{digits}f}, {d['hi']:.{digits}f}]"


def results_table(agg, success_task: str, lap_task: str, title: str) -> str:
    """Markdown table like the paper's Table 2 (lane following | full lap) or 3 (avoidance)."""
    methods = list(dict.fromkeys(list(agg.get(success_task, {})) + list(agg.get(lap_task, {}))))
    succ_name = "Lane following" if success_task == "lane_following" else "Avoidance"
    lines = [
        f"**{title}** (mean [95% CI] across seeds; success rate in % of test episodes; collisions per "
        "1,000 env steps in the full-lap-type task's test episodes and during its training)",
        "",
        f"| | {succ_name} | Full lap | | | | | | | |",
        "|---|---|---|---|---|---|---|---|---|---|",
        "| | Success rate | Lap complete % | Cum. Rw | Avg Dev. (m) | Collisions /1k (test) | Collisions /1k (training) "
        "| Instructions | Overridden % | Seeds |",
    ]
    for m in methods:
        s = agg.get(success_task, {}).get(m)
        l = agg.get(lap_task, {}).get(m)
        row = [_label(m), _fmt(s["success_rate"], 0) if s else "–"]
        if l:
            ov = dict(l["overridden_share"])
            for k in ("mean", "lo", "hi"):
                ov[k] = ov[k] * 100 if ov[k] is not None else None
            row += [
                _fmt(l["lap_completion_pct"]),
                _fmt(l["cumulative_reward"]),
                _fmt(l["avg_deviation_m"], 2),
                _fmt(l.get("collisions_per_1k_steps", _NONE), 2),
                _fmt(l.get("train_collisions_per_1k_steps", _NONE), 2),
                _fmt(l["instructions_spoken"], 0),
                _fmt(ov, 1),
                str(len(l["seeds"])),
            ]
        else:
            row += ["–"] * 8
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def plot_curves(
    results,
    out_png: Path,
    key: str = "lap_completion_pct",
    ylabel: str = "lap completion (%)",
    coach_start_step: int | None = None,
) -> list[Path]:
    """One PNG per task: mean and 95% band across seeds of ``key`` vs env steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by = defaultdict(lambda: defaultdict(list))
    for r in results:
        if r.get("curve"):
            by[r["task"]][r["method"]].append(r["curve"])
    paths = []
    for task, methods in sorted(by.items()):
        fig, ax = plt.subplots(figsize=(6, 3.6))
        for m, curves in methods.items():
            n = min(len(c) for c in curves)
            if n == 0:
                continue
            x = np.array([p["global_step"] for p in curves[0][:n]])
            Y = np.array([[p[key] for p in c[:n]] for c in curves], dtype=float)
            mu = Y.mean(0)
            ax.plot(x, mu, label=_label(m))
            if len(curves) > 1:
                cis = [mean_ci(Y[:, i]) for i in range(n)]
                lo, hi = np.array([c.lo for c in cis]), np.array([c.hi for c in cis])
                if key.endswith("_pct"):
                    lo, hi = np.clip(lo, 0, 100), np.clip(hi, 0, 100)
                ax.fill_between(x, lo, hi, alpha=0.2)
        if coach_start_step:
            ax.axvline(coach_start_step, color="grey", ls="--", lw=1)
            ax.text(coach_start_step, ax.get_ylim()[1], " coaching starts", va="top", fontsize=7, color="grey")
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.set_title(task.replace("_", " "))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        p = Path(str(out_png).format(task=task))
        p.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def write_video(frames: list[np.ndarray], path: Path, fps: int = 10) -> Path:
    """rgb frames -> H.264 mp4 (PyAV)."""
    import av

    path = Path(path)
    h, w = frames[0].shape[:2]
    h2, w2 = h - h % 2, w - w % 2
    with atomic_path(path) as tmp, av.open(str(tmp), mode="w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w2, h2, "yuv420p"
        for f in frames:
            for pkt in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f[:h2, :w2, :3]), format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)
    return path


def render_videos(root: Path, out_dir: Path, task: str = "full_lap", max_steps: int = 600) -> list[Path]:
    """One test episode per method (first seed) rendered to mp4."""
    from rl_eval.envs import make_env
    from rl_eval.experiment import AGENT_DIR, load_agent
    from rl_eval.metrics import run_episode

    paths = []
    for d in sorted((Path(root) / task).glob("*")):
        seeds = sorted(p.parent for p in d.glob(f"seed*/{AGENT_DIR}/config.json"))
        if not seeds:
            continue
        env = make_env(task, render_mode="rgb_array", episode_s=max_steps / 10)
        agent = load_agent(seeds[0])
        frames: list = []
        run_episode(env, agent.policy(), seed=10_000, frames=frames)
        env.close()
        paths.append(write_video(frames, Path(out_dir) / f"{task}_{d.name}.mp4"))
    return paths


def gain_summary(agg) -> list[str]:
    """The issue's targets: NLI vs Dyna-PPO lap completion, voice vs text gain, lane-following success.

    Reported for each coached family present: the paper's method (``dyna_ppo_nli_*``) and the BC extension
    (``dyna_ppo_nli_bc_*``, not in the paper).
    """
    lines = []
    fl = agg.get("full_lap", {})
    base = fl.get("dyna_ppo")
    for fam in ("dyna_ppo_nli", "dyna_ppo_nli_bc"):
        text, voice = f"{fam}_text", f"{fam}_voice"
        for m in (text, voice, f"{fam}_oracle"):
            if base and m in fl:
                b, x = base["lap_completion_pct"], fl[m]["lap_completion_pct"]
                ratio = x["mean"] / b["mean"] if b["mean"] else float("inf")
                sep = x["lo"] > b["hi"] if not (np.isnan(x["lo"]) or np.isnan(b["hi"])) else False
                lines.append(
                    f"- full lap: {_label(m)} / DynaPPO lap completion = {ratio:.2f}x "
                    f"({x['mean']:.1f}% vs {b['mean']:.1f}%); 95% CIs {'do not overlap' if sep else 'overlap'}"
                )
        if base and text in fl and voice in fl:
            g_t = fl[text]["lap_completion_pct"]["mean"] - base["lap_completion_pct"]["mean"]
            g_v = fl[voice]["lap_completion_pct"]["mean"] - base["lap_completion_pct"]["mean"]
            text_sep = fl[text]["lap_completion_pct"]["lo"] > base["lap_completion_pct"]["hi"]
            who = _label(text).replace(" (text)", "")
            if g_t > 0 and text_sep:
                lines.append(
                    f"- {who}: voice keeps {100 * g_v / g_t:.0f}% of the text channel's gain "
                    f"({g_v:+.1f} vs {g_t:+.1f} points)"
                )
            elif g_t > 0:  # a share of a gain that is within the noise is a ratio of noise
                lines.append(
                    f"- {who}: the text channel's gain ({g_t:+.1f} points; voice {g_v:+.1f}) is within the "
                    "seeds' noise (95% CIs overlap), so the voice/text share is not meaningful"
                )
            else:
                lines.append(
                    f"- {who}: no text-channel gain at the final budget ({g_t:+.1f} points; voice {g_v:+.1f}): "
                    "the voice/text share is undefined; see the budget table"
                )
    for m, a in agg.get("lane_following", {}).items():
        lines.append(f"- lane following success, {_label(m)}: {a['success_rate']['mean']:.0f}%")
    return lines


def budget_table(results, task: str = "full_lap", base: str = "dyna_ppo", key: str = "lap_completion_pct") -> str:
    """Learning-curve points as 'the same env-step budget' comparisons: each NLI method vs ``base``."""
    curves = defaultdict(dict)
    for r in results:
        if r.get("task") == task and r.get("curve"):
            curves[r["method"]][r["seed"]] = {p["global_step"]: p[key] for p in r["curve"]}
    if base not in curves:
        return ""
    others = [m for m in curves if m != base and m.startswith("dyna_ppo_nli")]
    if not others:
        return ""
    steps = sorted(set.intersection(*[set(c) for m in [base] + others for c in curves[m].values()]))
    head = (
        "| env steps | "
        + " | ".join([_label(base)] + [_label(m) for m in others])
        + " | "
        + " | ".join(f"{_label(m)} / {_label(base)}" for m in others)
        + " |"
    )
    lines = [
        f"Lap completion % of the evaluation policy at each budget ({task}; mean [95% CI] across seeds; "
        "**bold** ratio = the intervals do not overlap):",
        "",
        head,
        "|" + "---|" * (1 + 2 * len(others) + 1),
    ]
    for st in steps:
        b = mean_ci([c[st] for c in curves[base].values()])
        cells = [_fmt(b.to_dict())]
        ratios = []
        for m in others:
            x = mean_ci([c[st] for c in curves[m].values()])
            cells.append(_fmt(x.to_dict()))
            sep = not (np.isnan(x.lo) or np.isnan(b.hi)) and x.lo > b.hi
            r = x.mean / b.mean if b.mean else float("inf")
            ratios.append(f"**{r:.2f}x**" if sep else f"{r:.2f}x")
        lines.append(f"| {st} | " + " | ".join(cells + ratios) + " |")
    return "\n".join(lines)


def steps_to_match(
    results, task: str = "full_lap", base: str = "dyna_ppo", key: str = "lap_completion_pct", target: float = 90.0
) -> tuple[str, dict[str, Any]]:
    """The "same completion in at most half the env steps" criterion, from the learning curves.

    Level L = the baseline's mean curve value at its final budget B. For each NLI method: the first
    curve step at which its *mean* curve reaches L (met when <= B / 2). Also per seed, env steps to
    ``target`` with runs that never reach it counted as "> B" (a censored median, not the mean over
    the seeds that happened to reach it, which flatters a method whose slow seeds never get there).
    """
    curves = defaultdict(dict)
    for r in results:
        if r.get("task") == task and r.get("curve") and "error" not in r:
            curves[r["method"]][r["seed"]] = [(p["global_step"], p[key]) for p in r["curve"]]
    if base not in curves:
        return "", {}

    def mean_curve(cs):
        n = min(len(c) for c in cs.values())
        return [(list(cs.values())[0][i][0], float(np.mean([c[i][1] for c in cs.values()]))) for i in range(n)]

    bmc = mean_curve(curves[base])
    budget, level = bmc[-1]

    def first(mc, lv):
        return next((st for st, v in mc if v >= lv), None)

    def censored_median(cs):
        vals = [next((st for st, v in c if v >= target), None) for c in cs.values()]
        x = sorted(v if v is not None else float("inf") for v in vals)
        med = float(np.median(x)) if x else float("nan")
        return med, sum(v is not None for v in vals), len(vals)

    out: dict[str, Any] = {"budget": budget, "level": level, "methods": {}}
    lines = [
        f"Env steps to the baseline's final mean lap completion ({level:.1f}% at {budget} steps, mean learning curve) "
        f"and to {target:.0f}% per seed (median over all seeds; a seed that never gets there counts as > {budget}):",
        "",
        f"| method | steps to {level:.1f}% (mean curve) | <= half ({budget // 2})? | median steps to {target:.0f}% | seeds reaching {target:.0f}% |",
        "|---|---|---|---|---|",
    ]
    for m in [base] + sorted(x for x in curves if x != base and x.startswith("dyna_ppo_nli")):
        st = first(mean_curve(curves[m]), level)
        med, k, n = censored_median(curves[m])
        half = st is not None and st <= budget / 2
        out["methods"][m] = {
            "steps_to_level": st,
            "half_budget_met": half if m != base else None,
            "median_steps_to_target": None if not np.isfinite(med) else med,
            "reached": k,
            "seeds": n,
        }
        lines.append(
            f"| {_label(m)} | {st if st is not None else f'> {budget}'} | {('yes' if half else 'no') if m != base else '–'} "
            f"| {f'{med:.0f}' if np.isfinite(med) else f'> {budget}'} | {k}/{n} |"
        )
    return "\n".join(lines), out


def write_report(root: str | Path, out: str | Path | None = None, videos: bool = False) -> Path:
    """REPORT.md (+ PNG curves, mp4 videos, summary.json) for the comparison under ``root``."""
    root = Path(root)
    out = Path(out) if out else root
    out.mkdir(parents=True, exist_ok=True)
    results = collect_results(root)
    if not results:
        raise ValueError(f"{root}: no finished runs (no */*/seed*/result.json)")
    agg = aggregate(results)
    exp = json.loads((root / "experiment.json").read_text()) if (root / "experiment.json").is_file() else {}
    md = [f"# RL comparison: {exp.get('name', root.name)}", ""]
    if exp:
        md += [
            f"Budget {exp['total_timesteps']} env steps per run, {len(exp['seeds'])} seeds, "
            f"{exp['eval_episodes']} test episodes per lane-following run, {exp.get('lap_eval_episodes') or exp['eval_episodes']} per lap run; "
            f"coach ({exp['coach']['channel']} channel unless the method says otherwise) from epoch {exp['coach']['start_epoch']}"
            + (
                f" for {exp['coach']['stop_after_epochs']} epochs"
                if exp["coach"]["stop_after_epochs"]
                else " to the end"
            )
            + f"; rollout {exp['ppo']['num_steps']} steps/epoch. Test episodes run the "
            + {
                "sampled": "policy's sampled actions (test_policy = sampled)",
                "mean": "mean of the policy's sampled actions (test_policy = mean)",
            }.get(exp.get("test_policy"), "deterministic policy")
            + " without the coach.",
            "",
        ]
    if "lane_following" in agg or "full_lap" in agg:
        md += [results_table(agg, "lane_following", "full_lap", "Table 2 — tasks without other vehicles"), ""]
    if "avoidance" in agg:
        md += [results_table(agg, "avoidance", "avoidance", "Table 3 — tasks with other vehicles"), ""]
    md += ["## Targets", ""] + gain_summary(agg) + [""]
    bt = budget_table(results)
    if bt:
        md += ["## The same env-step budget", "", bt, ""]
    stm, stm_d = steps_to_match(results)
    if stm:
        md += ["## The same completion in fewer env steps", "", stm, ""]
    md += ["## Learning curves", ""]
    start = exp["coach"]["start_epoch"] * exp["ppo"]["num_steps"] if exp else None
    for p in plot_curves(results, out / "curve_{task}.png", coach_start_step=start):
        md.append(f"![{p.stem}]({p.name})")
    md.append("")
    # speed and coaching detail
    md += [
        "## Per method detail",
        "",
        "Steps to target: env steps until the evaluation policy first reaches 90% success "
        "(lane following) or 90% lap completion (lap tasks), mean over the seeds that reached it. "
        "Override advantage: the mean GAE advantage of the voice-overridden steps, in rollout standard deviations "
        "(PPO reinforces the coach's actions only where it is > 0). log pi(a_h) gain: how far one update moved "
        "log pi(a_h|s) on those steps (> 0: towards the coach). Both averaged over the coached epochs.",
        "",
        "| task | method | env steps/s (train) | steps to target | channel accuracy | override advantage (sd) "
        "| log pi(a_h) gain per update | runs |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for task, ms in agg.items():
        for m, a in ms.items():
            md.append(
                f"| {task} | {_label(m)} | {_fmt(a['env_steps_per_s'], 0)} | {_fmt(a['steps_to_target'], 0)} "
                f"({a['steps_to_target_reached']}/{len(a['seeds'])} reached) | {_fmt(a['channel_accuracy'], 2)} "
                f"| {_fmt(a['override_advantage'], 3)} | {_fmt(a['override_logp_gain'], 3)} | {len(a['seeds'])} |"
            )
    md.append("")
    if videos:
        try:
            vids = render_videos(root, out)
            md += ["## Test-episode videos", ""] + [f"- [{v.name}]({v.name})" for v in vids] + [""]
        except Exception as e:  # rendering needs pygame/libx264; the tables stand without it
            md += [f"(videos skipped: {type(e).__name__}: {e})", ""]
    elif sorted(out.glob("*.mp4")):
        md += ["## Test-episode videos", ""] + [f"- [{v.name}]({v.name})" for v in sorted(out.glob("*.mp4"))] + [""]
    errors = [r for r in results if "error" in r]
    if errors:
        md += ["## Failed runs", ""] + [f"- {e['task']}/{e['method']}/seed{e['seed']}: {e['error']}" for e in errors]
    atomic_write_json(out / "summary.json", agg, strict=True)
    if stm_d:
        atomic_write_json(out / "steps_to_match.json", stm_d, strict=True)
    return atomic_write_text(out / "REPORT.md", "\n".join(md))


# ------------------------------------------------------------------------------------------------
# Pooling finished comparisons (e.g. two seed sets of the same preset) into one table
# ------------------------------------------------------------------------------------------------
def pool_stats(parts: list[dict[str, Any]], bounds: tuple[float, float] = (-math.inf, math.inf)) -> dict[str, Any]:
    """Combine ``{mean, std, n[, values]}`` summaries of disjoint samples into the summary of their union.

    When every part keeps its seeds' ``values`` (summaries written since issue 22): exactly
    :func:`rl_eval.metrics.mean_ci` on the concatenated values, bootstrap interval included. Older summaries
    kept only mean, std and n: the pooled mean and sample standard deviation (pooled sum of squares
    ``sum((n_i - 1) s_i^2 + n_i (m_i - m)^2)``) with a t-interval cut to ``bounds``, the metric's range
    (:data:`rl_eval.metrics.METRIC_RANGES`), so no interval leaves it either way.
    """
    from rl_eval.metrics import mean_ci, t975

    nan = float("nan")
    ps = [p for p in parts if p and (p.get("n") or 0) > 0 and p.get("mean") is not None and math.isfinite(p["mean"])]
    if ps and all(len(p.get("values") or []) == p["n"] for p in ps):
        return mean_ci([v for p in ps for v in p["values"]]).to_dict()
    n = sum(int(p["n"]) for p in ps)
    if n == 0:
        return {"mean": nan, "lo": nan, "hi": nan, "n": 0, "std": nan}
    m = sum(p["n"] * p["mean"] for p in ps) / n
    if n < 2:
        return {"mean": m, "lo": nan, "hi": nan, "n": n, "std": nan}
    ss = 0.0
    for p in ps:
        sd = p.get("std")
        within = (p["n"] - 1) * sd * sd if p["n"] > 1 and sd is not None and math.isfinite(sd) else 0.0
        ss += within + p["n"] * (p["mean"] - m) ** 2
    sd = math.sqrt(ss / (n - 1))
    h = t975(n - 1) * sd / math.sqrt(n)
    return {"mean": m, "lo": max(m - h, bounds[0]), "hi": min(m + h, bounds[1]), "n": n, "std": sd}


def _nan_for_none(o: Any) -> Any:
    if isinstance(o, dict):
        return {k: _nan_for_none(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_nan_for_none(v) for v in o]
    return float("nan") if o is None else o


def _folder_summary(root: Path) -> tuple[dict, dict, str]:
    """(aggregate, steps_to_match, source) of one comparison folder: from its runs, else its summary files."""
    results = collect_results(root)
    if results:
        return aggregate(results), steps_to_match(results)[1], f"{len(results)} runs (result.json)"
    sp = root / "summary.json"
    if not sp.is_file():
        raise ValueError(f"{root}: neither finished runs (*/*/seed*/result.json) nor a summary.json to pool")
    agg = json.loads(sp.read_text(encoding="utf-8"))
    mp = root / "steps_to_match.json"
    stm = json.loads(mp.read_text(encoding="utf-8")) if mp.is_file() else {}
    for task in agg.values():  # a strict summary.json has null where the report had NaN
        for a in task.values():
            for k, v in a.items():
                if isinstance(v, dict):
                    a[k] = _nan_for_none(v)
    return agg, stm, "summary.json + steps_to_match.json (per-cell n, mean, std)"


def pool_folders(roots: list[str | Path]) -> dict[str, Any]:
    """Pool comparison folders that ran the same config on disjoint seeds.

    Returns ``{"aggregate": {task: {method: {metric: {mean, lo, hi, n, std}}, "seeds": [...]}},
    "steps_to_match": {"methods": {m: {"reached", "seeds"}}}, "sources": [...], "experiment": {...}}``.
    Refuses folders whose settings differ (apart from name, methods, tasks, seeds) or whose seeds overlap.
    """
    roots = [Path(r) for r in roots]
    if len(roots) < 2:
        raise ValueError("pooling needs at least two folders")
    exps, summaries, sources = [], [], []
    for r in roots:
        ep = r / "experiment.json"
        if not ep.is_file():
            raise ValueError(f"{r}: not a comparison folder (no experiment.json)")
        exps.append(json.loads(ep.read_text(encoding="utf-8")))
        agg, stm, how = _folder_summary(r)
        summaries.append((agg, stm))
        sources.append(
            {
                "folder": str(r),
                "from": how,
                "name": exps[-1].get("name"),
                "cells": {t: {m: a["seeds"] for m, a in ms.items()} for t, ms in agg.items()},
            }
        )
    keep = ("methods", "tasks", "seeds", "save_video", "name")
    exps = [with_new_defaults(e) for e in exps]  # a setting added since a folder ran: it ran with the default
    base = {k: v for k, v in exps[0].items() if k not in keep}
    for r, e in zip(roots[1:], exps[1:]):
        diff = config_diff(base, {k: v for k, v in e.items() if k not in keep})
        if diff:
            raise ValueError(
                f"{roots[0]} and {r} ran different configurations, so their runs do not pool: " + "; ".join(diff[:8])
            )
    pooled: dict[str, dict[str, dict[str, Any]]] = {}
    cells = {(t, m) for agg, _ in summaries for t, ms in agg.items() for m in ms}
    for t, m in sorted(cells):
        parts = [(r, agg[t][m]) for r, (agg, _) in zip(roots, summaries) if m in agg.get(t, {})]
        seen: dict[int, Path] = {}
        for r, a in parts:
            for s in a.get("seeds", []):
                if s in seen:
                    raise ValueError(f"{t}/{m}: seed {s} is in both {seen[s]} and {r}; pooled seeds must be disjoint")
                seen[s] = r
        metrics = sorted({k for _, a in parts for k, v in a.items() if isinstance(v, dict)})
        cell: dict[str, Any] = {
            k: pool_stats([a.get(k) for _, a in parts], METRIC_RANGES.get(k, (-math.inf, math.inf))) for k in metrics
        }
        cell["seeds"] = sorted(seen)
        cell["steps_to_target_reached"] = sum(int(a.get("steps_to_target_reached") or 0) for _, a in parts)
        pooled.setdefault(t, {})[m] = cell
    reached: dict[str, dict[str, int]] = {}
    for _, stm in summaries:
        for m, v in (stm.get("methods") or {}).items():
            c = reached.setdefault(m, {"reached": 0, "seeds": 0})
            c["reached"] += int(v.get("reached") or 0)
            c["seeds"] += int(v.get("seeds") or 0)
    return {
        "aggregate": pooled,
        "steps_to_match": {
            "task": "full_lap",
            "target_pct": 90.0,
            "methods": reached,
            "note": "seeds whose learning curve reaches 90% of a lap, summed",
        },
        "sources": sources,
        "experiment": base,
    }


def write_pooled_report(roots: list[str | Path], out: str | Path, command: str | None = None) -> Path:
    """``summary.json`` (the report's shape), ``steps_to_match.json``, ``pooled_from.json`` and ``REPORT.md``."""
    p = pool_folders(roots)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    agg = p["aggregate"]
    atomic_write_json(out / "summary.json", agg, strict=True)
    atomic_write_json(out / "steps_to_match.json", p["steps_to_match"], strict=True)
    atomic_write_json(
        out / "pooled_from.json",
        {"command": command, "sources": p["sources"], "experiment": p["experiment"]},
        strict=True,
    )
    seeds = sorted({s for ms in agg.values() for a in ms.values() for s in a["seeds"]})
    e = p["experiment"]
    md = [f"# Pooled RL comparison: {len(seeds)} seeds from {len(p['sources'])} folders", ""]
    if command:
        md += ["```bash", command, "```", ""]
    md += [
        "Same statistics as each folder's REPORT.md (`rl_eval.metrics.mean_ci`: mean across seeds and a 95% "
        "percentile bootstrap interval), computed for the union of the folders' seeds: from the runs' result.json "
        "where a folder has them, or the seeds' values its summary.json keeps (since issue 22); a summary.json "
        "from before keeps only each cell's n, mean and standard deviation, which give the pooled mean and a "
        "t-interval cut to the metric's range. The folders ran the same configuration apart from their seeds "
        "(checked).",
        "",
        "| folder | pooled from | cells (task / method: seeds) |",
        "|---|---|---|",
    ]
    for s in p["sources"]:
        cells = "; ".join(f"{t}/{m}: {_seed_ranges(v)}" for t, ms in s["cells"].items() for m, v in ms.items())
        md.append(f"| `{s['folder']}` | {s['from']} | {cells} |")
    md += [
        "",
        f"Budget {e.get('total_timesteps')} env steps per run, {e.get('eval_episodes')} test episodes per "
        f"lane-following run, {e.get('lap_eval_episodes') or e.get('eval_episodes')} per lap run; coach from epoch "
        f"{e.get('coach', {}).get('start_epoch')}; rollout {e.get('ppo', {}).get('num_steps')} steps/epoch.",
        "",
    ]
    if "lane_following" in agg or "full_lap" in agg:
        md += [results_table(agg, "lane_following", "full_lap", "Table 2 — tasks without other vehicles, pooled"), ""]
    if "avoidance" in agg:
        md += [results_table(agg, "avoidance", "avoidance", "Table 3 — tasks with other vehicles, pooled"), ""]
    md += ["## Targets", ""] + gain_summary(agg) + [""]
    fl, lf, reached = agg.get("full_lap", {}), agg.get("lane_following", {}), p["steps_to_match"]["methods"]
    base = fl.get("dyna_ppo")
    md += [
        "## The README's table",
        "",
        "| | Lane following success % | Full lap completion % [95% CI] | vs DynaPPO | seeds whose learning curve "
        "reaches 90% of a lap |",
        "|---|---|---|---|---|",
    ]
    for m in union(list(fl), list(lf)):
        ratio = ""
        if base and m != "dyna_ppo" and m in fl:
            b, x = base["lap_completion_pct"], fl[m]["lap_completion_pct"]
            sep = math.isfinite(x["lo"]) and math.isfinite(b["hi"]) and x["lo"] > b["hi"]
            ratio = f"{x['mean'] / b['mean']:.2f}x" if b["mean"] else "–"
            ratio = f"**{ratio}**" if sep else ratio
        r = reached.get(m)
        share = f"{r['reached']}/{r['seeds']}" if r else "–"
        md.append(
            f"| {_label(m)} | {_fmt(lf[m]['success_rate'], 0) if m in lf else '–'} "
            f"| {_fmt(fl[m]['lap_completion_pct']) if m in fl else '–'} | {ratio} | {share} |"
        )
    md += [
        "",
        "Bold: the 95% intervals do not overlap the baseline's. Learning curves and the budget tables are "
        "per folder (each folder's REPORT.md): a summary.json does not hold the curves.",
        "",
    ]
    atomic_write_bytes(out / "REPORT.md", "\n".join(md).encode("utf-8"))
    return out / "REPORT.md"


def _seed_ranges(seeds: list[int]) -> str:
    seeds = sorted(seeds)
    out, i = [], 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        out.append(str(seeds[i]) if i == j else f"{seeds[i]}-{seeds[j]}")
        i = j + 1
    return ", ".join(out)
