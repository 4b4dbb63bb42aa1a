"""Robustness sweep: how much of the NLI gain survives instruction errors.

Each variant re-runs the coached method with one injection in the coach (:class:`CoachConfig`):
``drop_prob`` (utterances lost), ``extra_delay_s`` (later arrival: the preset latency ``lat`` no
longer matches, so voice rewards land on the wrong state) or ``mislabel_prob`` (a random wrong
subtype). Runs are ordinary experiment runs under ``OUT/<variant>/`` (resumable).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from rl_eval.config import ExperimentConfig
from rl_eval.experiment import run_experiment
from rl_eval.metrics import mean_ci


def variants(drops=(0.25, 0.5), delays=(0.5, 1.0), mislabels=(0.1, 0.3)) -> dict[str, dict]:
    v = {"clean": {}}
    v.update({f"drop{d:g}": {"drop_prob": d} for d in drops})
    v.update({f"delay+{d:g}s": {"extra_delay_s": d} for d in delays})
    v.update({f"mislabel{m:g}": {"mislabel_prob": m} for m in mislabels})
    return v


def run_robustness(
    cfg: ExperimentConfig,
    root: str | Path,
    method: str | None = None,
    task: str = "full_lap",
    sweep: dict[str, dict] | None = None,
    workers: int = 2,
) -> dict[str, dict]:
    """Run every variant; returns {variant: lap completion MeanCI dict} (plus the uncoached baseline)."""
    root = Path(root)
    method = method or next(m for m in cfg.methods if m.startswith("dyna_ppo_nli"))
    out: dict[str, dict] = {}
    base = replace(cfg, methods=["dyna_ppo"], tasks=[task])
    res = run_experiment(base, root / "baseline", workers=workers, progress=False)
    out["no coach (DynaPPO)"] = mean_ci([r["lap_completion_pct"] for r in res if "error" not in r]).to_dict()
    for name, over in (sweep or variants()).items():
        vcfg = replace(cfg, name=f"{cfg.name}-{name}", methods=[method], tasks=[task], coach=replace(cfg.coach, **over))
        res = run_experiment(vcfg, root / name, workers=workers, progress=False)
        out[name] = mean_ci([r["lap_completion_pct"] for r in res if "error" not in r]).to_dict()
    return out


def robustness_table(summary: dict[str, dict]) -> str:
    clean = summary.get("clean", {}).get("mean")
    base = summary.get("no coach (DynaPPO)", {}).get("mean")
    lines = ["| variant | lap completion % (mean [95% CI]) | share of the clean gain kept |", "|---|---|---|"]
    for k, d in summary.items():
        ci = f"{d['mean']:.1f} [{d['lo']:.1f}, {d['hi']:.1f}]" if d["n"] > 1 else f"{d['mean']:.1f}"
        keep = "–"
        if clean is not None and base is not None and clean != base and k not in ("no coach (DynaPPO)",):
            keep = f"{100 * (d['mean'] - base) / (clean - base):.0f}%"
        lines.append(f"| {k} | {ci} | {keep} |")
    return "\n".join(lines)
