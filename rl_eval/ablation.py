"""An ablation: one comparison config, several arms that each change a few settings, one table of gains.

Issue 15 asks which factor, if any, recovers the paper's 2.3x lap-completion gain of the paper's method
over Dyna-PPO. An ablation file (``rl_eval/configs/ablation.toml``) is an :class:`ExperimentConfig` (the
shared settings) plus ``[arms.NAME]`` tables; each arm is the shared settings with its own keys laid over
them (sub-tables such as ``[arms.NAME.coach]`` merge key by key), run as an ordinary comparison in
``OUT/NAME/`` (so resuming and the refusal of runs made with another config work as for ``nli rl
compare``). An arm that runs only the ``treatment`` method is measured against the ``baseline`` runs of
the arm it names in ``compare_to``: changing the coach does not change an uncoached baseline.

The report (``OUT/REPORT.md``, ``OUT/ablation_summary.json``) gives, per arm, the treatment's and the
baseline's lap completion with their 95% percentile bootstrap intervals (:func:`rl_eval.metrics.mean_ci`), the ratio of the means with a 95% percentile
bootstrap interval over seeds, and PPO's diagnostics of the coach's actions (override advantage and the
log pi(a_h) gain per update), then says which arms, if any, separate from the baseline and whose ratio
interval holds the paper's figure.

    nli rl compare --config ablation --out runs/ablation --workers 2
"""

from __future__ import annotations

import copy
import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from nli_taxonomy.atomic import atomic_write_json, atomic_write_text
from rl_eval.config import ExperimentConfig, config_file, read_config_file
from rl_eval.methods import get_method

SUITE_KEYS = ("name", "baseline", "treatment", "target_ratio", "arms")
"""the top-level keys of an ablation file that are not ExperimentConfig fields"""
ARM_KEYS = ("description", "compare_to")
"""the keys of an arm that are not ExperimentConfig fields"""
MUST_MATCH = ("tasks", "observation", "total_timesteps", "eval_episodes", "lap_eval_episodes")
"""an arm and the arm whose baseline it is measured against must agree on these (else the ratio compares
different tests)"""


@dataclass(frozen=True)
class Arm:
    """One arm: a comparison in ``OUT/<name>/``."""

    name: str
    description: str
    config: ExperimentConfig
    compare_to: str
    """the arm whose ``baseline`` runs this arm's ``treatment`` is measured against (itself when it runs both)"""
    changes: dict[str, Any]
    """the arm's own keys (what it changes in the shared settings), for the report"""


@dataclass
class Ablation:
    name: str
    baseline: str
    """the method every gain is measured against (Dyna-PPO)"""
    treatment: str
    """the method each arm varies (the paper's method)"""
    target_ratio: float
    """the gain the paper reports (lap completion, treatment / baseline)"""
    arms: list[Arm]
    source: dict[str, Any] = field(default_factory=dict)
    """the file as read (recorded as OUT/ablation.json)"""

    def arm(self, name: str) -> Arm:
        for a in self.arms:
            if a.name == name:
                return a
        raise KeyError(name)

    def with_overrides(self, **over: Any) -> "Ablation":
        """The same ablation with ExperimentConfig fields (seeds, total_timesteps, ...) replaced in every arm."""
        arms = [replace(a, config=replace(a.config, **over)) for a in self.arms]
        return replace(self, arms=arms)


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def is_ablation(name_or_path: str | os.PathLike) -> bool:
    """Does this config (a packaged name or a file) define arms? (False for a plain comparison or a bad name.)"""
    try:
        d = read_config_file(config_file(name_or_path))
    except ValueError:
        return False
    return isinstance(d, dict) and "arms" in d


def ablation_from_dict(d: dict[str, Any], where: str = "ablation") -> Ablation:
    """Build and check an :class:`Ablation`; every error names the file, the arm and the key."""
    if not isinstance(d, dict):
        raise ValueError(f"{where}: expected a table of settings and [arms.NAME] tables, got {type(d).__name__}")
    if not isinstance(d.get("arms"), dict) or not d["arms"]:
        raise ValueError(f"{where}: an ablation needs [arms.NAME] tables (at least one)")
    for k in ("baseline", "treatment"):
        if not isinstance(d.get(k), str):
            raise ValueError(f"{where}: `{k}` must name a method, got {d.get(k)!r}")
        get_method(d[k])
    target = d.get("target_ratio", 2.3)
    if not isinstance(target, (int, float)) or isinstance(target, bool) or not target > 0:
        raise ValueError(f"{where}: target_ratio must be a number > 0, got {target!r}")
    name = d.get("name", "ablation")
    shared = {k: v for k, v in d.items() if k not in SUITE_KEYS}
    arms: list[Arm] = []
    for arm_name, spec in d["arms"].items():
        at = f"{where} [arms.{arm_name}]"
        if not isinstance(spec, dict):
            raise ValueError(f"{at}: expected a table, got {type(spec).__name__}")
        changes = {k: v for k, v in spec.items() if k not in ARM_KEYS}
        merged = _merge(shared, changes)
        merged["name"] = f"{name}/{arm_name}"
        cfg = ExperimentConfig.from_dict(merged, where=at)
        desc = spec.get("description", "")
        if not isinstance(desc, str) or not desc:
            raise ValueError(f"{at}: `description` must say what the arm changes and why")
        arms.append(Arm(arm_name, desc, cfg, spec.get("compare_to", arm_name), changes))
    names = [a.name for a in arms]
    baseline, treatment = d["baseline"], d["treatment"]
    for a in arms:
        at = f"{where} [arms.{a.name}]"
        if treatment not in a.config.methods:
            raise ValueError(f"{at}: methods {a.config.methods} must include the treatment {treatment!r}")
        if a.compare_to not in names:
            raise ValueError(f"{at}: compare_to = {a.compare_to!r} is not an arm; arms: {', '.join(names)}")
        ref = next(b for b in arms if b.name == a.compare_to)
        if baseline not in ref.config.methods:
            raise ValueError(f"{at}: compare_to arm {ref.name!r} does not run the baseline {baseline!r}")
        for k in MUST_MATCH:
            if getattr(a.config, k) != getattr(ref.config, k):
                raise ValueError(
                    f"{at}: {k} = {getattr(a.config, k)!r} differs from its compare_to arm {ref.name!r} "
                    f"({getattr(ref.config, k)!r}): the ratio would compare different tests"
                )
    return Ablation(name, baseline, treatment, float(target), arms, source=d)


def load_ablation(name_or_path: str | os.PathLike) -> Ablation:
    """A packaged ablation (``ablation``) or a TOML/JSON ablation file."""
    p = config_file(name_or_path)
    return ablation_from_dict(read_config_file(p), where=str(p))


def load_ablation_folder(root: str | Path) -> Ablation:
    """The ablation an ``OUT`` folder was run with (its ``ablation.json``: the file and each arm as run)."""
    p = Path(root) / "ablation.json"
    if not p.is_file():
        raise ValueError(f"{root}: not an ablation folder (no ablation.json)")
    d = json.loads(p.read_text(encoding="utf-8"))
    ab = ablation_from_dict(d["source"], where=str(p))
    arms = [
        replace(a, config=ExperimentConfig.from_dict(d["arms"][a.name], where=f"{p} arms.{a.name}"))
        if a.name in d.get("arms", {})
        else a
        for a in ab.arms
    ]
    return replace(ab, arms=arms)


def run_ablation(
    ab: Ablation,
    root: str | Path,
    workers: int = 2,
    ray_address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    command: str | None = None,
) -> dict[str, list[dict[str, Any]]]:
    """Run every arm (``OUT/<arm>/``, resumable like a comparison); returns each arm's results.

    ``OUT/ablation.json`` records the file, each arm as run and ``command`` (the report quotes it).
    """
    from rl_eval.experiment import run_experiment

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(
        root / "ablation.json",
        {"source": ab.source, "arms": {a.name: a.config.to_dict() for a in ab.arms}, "command": command},
        strict=True,
    )
    return {
        a.name: run_experiment(
            a.config, root / a.name, workers=workers, ray_address=ray_address, overwrite=overwrite, progress=progress
        )
        for a in ab.arms
    }


# ------------------------------------------------------------------------------------------------
# The report
# ------------------------------------------------------------------------------------------------
def ratio_ci(
    treated: list[float], base: list[float], n_boot: int = 10_000, seed: int = 0
) -> tuple[float, float, float]:
    """mean(treated) / mean(base), with a 95% percentile bootstrap interval (seeds resampled within each group).

    >>> r, lo, hi = ratio_ci([60.0, 70.0, 80.0], [30.0, 35.0, 40.0])
    >>> round(r, 2), lo < r < hi
    (2.0, True)
    """
    t, b = np.asarray(treated, dtype=np.float64), np.asarray(base, dtype=np.float64)
    if len(t) == 0 or len(b) == 0 or b.mean() == 0:
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    tm = t[rng.integers(len(t), size=(n_boot, len(t)))].mean(1)
    bm = b[rng.integers(len(b), size=(n_boot, len(b)))].mean(1)
    ok = bm > 0
    ratios = tm[ok] / bm[ok]
    lo, hi = np.percentile(ratios, [2.5, 97.5]) if len(ratios) else (float("nan"), float("nan"))
    return float(t.mean() / b.mean()), float(lo), float(hi)


def _curve_mean(results: list[dict[str, Any]], key: str) -> list[float]:
    out = []
    for r in results:
        vals = [e[key] for e in r.get("curve") or [] if e.get(key) is not None]
        if vals:
            out.append(float(np.mean(vals)))
    return out


def summarise(ab: Ablation, root: str | Path) -> dict[str, Any]:
    """Per arm: the treatment's and the baseline's lap completion, the ratio and PPO's diagnostics."""
    from rl_eval.experiment import collect_results
    from rl_eval.metrics import mean_ci

    root = Path(root)
    results = {a.name: [r for r in collect_results(root / a.name) if "error" not in r] for a in ab.arms}
    rows = {}
    for a in ab.arms:
        task = a.config.tasks[0]

        def runs(arm: str, method: str) -> list[dict[str, Any]]:
            seeds = set(ab.arm(arm).config.seeds)
            return [r for r in results[arm] if r["method"] == method and r["task"] == task and r["seed"] in seeds]  # noqa: B023  used at once

        tr, bs = runs(a.name, ab.treatment), runs(a.compare_to, ab.baseline)
        lap_t, lap_b = [r["lap_completion_pct"] for r in tr], [r["lap_completion_pct"] for r in bs]
        t_ci, b_ci = mean_ci(lap_t).to_dict(), mean_ci(lap_b).to_dict()
        ratio, lo, hi = ratio_ci(lap_t, lap_b)
        rows[a.name] = {
            "description": a.description,
            "changes": a.changes,
            "compare_to": a.compare_to,
            "task": task,
            "treatment_lap_pct": t_ci,
            "baseline_lap_pct": b_ci,
            "treatment_seeds": sorted(r["seed"] for r in tr),
            "baseline_seeds": sorted(r["seed"] for r in bs),
            "ratio": ratio,
            "ratio_lo": lo,
            "ratio_hi": hi,
            "separate": bool(t_ci["n"] > 1 and b_ci["n"] > 1 and t_ci["lo"] > b_ci["hi"]),
            "target_in_ratio_ci": bool(np.isfinite(lo) and lo <= ab.target_ratio <= hi),
            "override_advantage": mean_ci(_curve_mean(tr, "override_advantage")).to_dict(),
            "override_logp_gain": mean_ci(_curve_mean(tr, "override_logp_gain")).to_dict(),
            "override_floor_pct": mean_ci([100 * x for x in _curve_mean(tr, "override_floor_frac")]).to_dict(),
            "overridden_pct": mean_ci([100 * r["overridden_share"] for r in tr]).to_dict(),
            "instructions": mean_ci([r["instructions_spoken"] for r in tr]).to_dict(),
        }
        if task == "avoidance":  # issue 15's safety target: at least as collision-free (interval not below)
            row = rows[a.name]
            for key in ("collision_free_pct", "collisions_per_1k_steps", "train_collisions_per_1k_steps"):
                row[f"treatment_{key}"] = mean_ci([r.get(key) for r in tr]).to_dict()
                row[f"baseline_{key}"] = mean_ci([r.get(key) for r in bs]).to_dict()
            t_cf, b_cf = row["treatment_collision_free_pct"], row["baseline_collision_free_pct"]
            row["as_safe"] = bool(t_cf["n"] > 1 and b_cf["n"] > 1 and t_cf["hi"] >= b_cf["lo"])
    return {
        "name": ab.name,
        "baseline": ab.baseline,
        "treatment": ab.treatment,
        "target_ratio": ab.target_ratio,
        "arms": rows,
    }


def _changes(ch: dict[str, Any]) -> str:
    flat = []
    for k, v in ch.items():
        if k in ("methods", "seeds"):
            continue
        if isinstance(v, dict):
            flat += [f"{k}.{kk} = {json.dumps(vv)}" for kk, vv in v.items()]
        else:
            flat.append(f"{k} = {json.dumps(v)}")
    return "; ".join(flat) or "(the shared settings)"


def write_ablation_report(ab: Ablation, root: str | Path, command: str | None = None) -> Path:
    """``OUT/REPORT.md`` and ``OUT/ablation_summary.json``; each arm's own REPORT.md in its folder.

    ``command`` (default: the one ``ablation.json`` recorded) is quoted at the top.
    """
    from rl_eval.report import _fmt, _label, write_report

    root = Path(root)
    if command is None and (root / "ablation.json").is_file():
        command = json.loads((root / "ablation.json").read_text(encoding="utf-8")).get("command")
    for a in ab.arms:
        if (root / a.name / "experiment.json").is_file() and list((root / a.name).glob("*/*/seed*/result.json")):
            write_report(root / a.name, videos=False)
    s = summarise(ab, root)
    atomic_write_json(root / "ablation_summary.json", s, strict=True)
    tl, bl = _label(ab.treatment), _label(ab.baseline)
    md = [f"# Ablation: {ab.name}", ""]
    if command:
        md += ["```bash", command, "```", ""]
    md += [
        f"Which factor, if any, recovers the paper's {ab.target_ratio:g}x lap-completion gain of {tl} over {bl}? "
        "Each arm is the shared settings with its own changes, run as a comparison in its own folder (its "
        f"REPORT.md has the full tables and curves). Lap completion: mean [95% percentile bootstrap interval] over seeds; the ratio "
        "of the means has a 95% percentile bootstrap interval (10,000 resamples of the seeds). Override "
        "advantage: the mean GAE advantage of the coach's overridden steps in rollout standard deviations; "
        "log pi(a_h) gain: how far one update moved the policy towards the coach's actions (both averaged over "
        "the coached epochs; the paper's ratio change can only help where both are > 0); below floor: the share of "
        "overridden steps whose pi_old(a_h|s) was under the paper's floor (0.05), where the floored ratio applies.",
        "",
        f"| arm | changes | {tl} lap % | {bl} lap % (arm) | ratio [95% CI] | separate | override advantage (sd) "
        "| log pi(a_h) gain | below floor % | overridden % | seeds |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, r in s["arms"].items():
        ratio = "–" if not np.isfinite(r["ratio"]) else f"{r['ratio']:.2f}x [{r['ratio_lo']:.2f}, {r['ratio_hi']:.2f}]"
        md.append(
            f"| {name} | {_changes(r['changes'])} | {_fmt(r['treatment_lap_pct'])} "
            f"| {_fmt(r['baseline_lap_pct'])} ({r['compare_to']}) | {ratio} "
            f"| {'yes' if r['separate'] else 'no'} | {_fmt(r['override_advantage'], 3)} "
            f"| {_fmt(r['override_logp_gain'], 3)} | {_fmt(r['override_floor_pct'], 0)} "
            f"| {_fmt(r['overridden_pct'], 1)} "
            f"| {len(r['treatment_seeds'])} / {len(r['baseline_seeds'])} |"
        )
    md += [
        "",
        "Separate: the treatment's lap-completion interval lies above the baseline's. Seeds: treatment / baseline.",
        "",
    ]
    safety = {n: r for n, r in s["arms"].items() if "as_safe" in r}
    if safety:
        md += [
            "With other vehicles: collision-free test episodes % and collisions per 1,000 env steps (test, no coach; "
            "training, with the coach). As safe: the treatment's collision-free interval is not below the baseline's.",
            "",
            f"| arm | {tl} collision-free % | {bl} collision-free % | {tl} collisions /1k test | {bl} collisions "
            f"/1k test | {tl} /1k training | {bl} /1k training | faster and as safe |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for name, r in safety.items():
            md.append(
                f"| {name} | {_fmt(r['treatment_collision_free_pct'], 0)} "
                f"| {_fmt(r['baseline_collision_free_pct'], 0)} | {_fmt(r['treatment_collisions_per_1k_steps'], 2)} "
                f"| {_fmt(r['baseline_collisions_per_1k_steps'], 2)} | {_fmt(r['treatment_train_collisions_per_1k_steps'], 2)} "
                f"| {_fmt(r['baseline_train_collisions_per_1k_steps'], 2)} "
                f"| {'yes' if r['separate'] and r['as_safe'] else 'no'} |"
            )
        md.append("")
    md += ["## What the arms say", ""]
    for name, r in s["arms"].items():
        md.append(f"- **{name}** ({r['description']}): " + _verdict(r, ab.target_ratio))
    winners = [n for n, r in s["arms"].items() if r["separate"]]
    md += [
        "",
        "**"
        + (
            f"Arms whose gain separates from {bl}: {', '.join(winners)}."
            if winners
            else f"No arm's gain separates from {bl}: none of these factors recovers the paper's "
            f"{ab.target_ratio:g}x here."
        )
        + "**",
    ]
    if safety:
        both = [n for n in winners if safety.get(n, {}).get("as_safe")]
        md.append(
            "**"
            + (
                f"Faster than {bl} and at least as collision-free: {', '.join(both)}."
                if both
                else f"No arm is both faster than {bl} (separate intervals) and at least as collision-free."
            )
            + "**"
        )
    md.append("")
    md += (
        ["## The arms", ""]
        + [
            f"- `{a.name}/`: {a.description}. Changes: {_changes(a.changes)}; "
            f"methods {', '.join(a.config.methods)}; seeds {a.config.seeds[0]}-{a.config.seeds[-1]} "
            f"({len(a.config.seeds)})."
            for a in ab.arms
        ]
        + [""]
    )
    return atomic_write_text(root / "REPORT.md", "\n".join(md))


def _verdict(r: dict[str, Any], target: float) -> str:
    if not np.isfinite(r["ratio"]):
        return "no finished runs yet."
    parts = [f"{r['ratio']:.2f}x [{r['ratio_lo']:.2f}, {r['ratio_hi']:.2f}]"]
    parts.append("separates from the baseline" if r["separate"] else "does not separate from the baseline")
    parts.append(
        f"the paper's {target:g}x is {'inside' if r['target_in_ratio_ci'] else 'outside'} the ratio's interval"
    )
    if "as_safe" in r:
        parts.append("at least as collision-free" if r["as_safe"] else "less collision-free (its interval is below)")
    adv = r["override_advantage"]["mean"]
    if adv is not None and np.isfinite(adv):
        parts.append(f"override advantage {adv:+.3f} sd")
    return "; ".join(parts) + "."
