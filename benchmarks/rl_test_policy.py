"""Test the trained agents of a comparison under several test policies: deterministic (every table's), sampled, mean.

Issue 15's traffic runs crash in test far more often than in training (0.5-1.0 against 0.02-0.1 collisions per
1,000 steps). Is the test policy a different driver from the one that trained? Training samples its actions, and
the sampling noise, clipped to the action box, brakes now and then; the deterministic mean never does. This script
evaluates every run's saved agent under ROOT on the same test episodes both ways and writes one table:

    .venv/bin/python benchmarks/rl_test_policy.py /work/runs/traffic_explore --out benchmarks/results/rl_compare/traffic_explore_seeds0-4

Writes ``test_policy.json`` (per run and per arm/method: both protocols' lap completion, collision-free share,
collisions per 1,000 steps and mean speed) and ``TEST_POLICY.md`` to ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from rl_eval.algos.agent import TEST_POLICIES as PROTOCOLS  # Agent.test_policy says what each is


def _runs(root: Path) -> list[Path]:
    """Run folders (config.json + agent/) under ``root``: a comparison's or every arm's of an ablation."""
    return sorted(p.parent for p in root.rglob("agent") if p.is_dir() and (p.parent / "config.json").is_file())


def evaluate_run(run: Path, episodes: int | None = None, protocols: tuple[str, ...] = PROTOCOLS[:2]) -> dict:
    from rl_eval.envs import make_env
    from rl_eval.experiment import TEST_SEED0, load_agent
    from rl_eval.metrics import run_episode, summarize_episodes

    cfg = json.loads((run / "config.json").read_text())
    exp = cfg["experiment"]
    n = episodes or (
        exp["eval_episodes"]
        if cfg["task"] == "lane_following"
        else exp.get("lap_eval_episodes") or exp["eval_episodes"]
    )
    agent = load_agent(run)
    out = {"run": str(run), "task": cfg["task"], "method": cfg["method"], "seed": cfg["seed"], "episodes": n}
    for name in protocols:
        policy = agent.test_policy(name, seed=TEST_SEED0)
        env = make_env(cfg["task"], observation=exp.get("observation", "kinematic"))
        speeds: list[float] = []

        def watch(obs, policy=policy, env=env):
            speeds.append(float(env.unwrapped.vehicle.speed))  # noqa: B023  called within this iteration
            return policy(obs)

        eps = [run_episode(env, watch, TEST_SEED0 + i) for i in range(n)]
        m = summarize_episodes(eps)
        out[name] = {
            k: m[k] for k in ("lap_completion_pct", "collision_free_pct", "collisions_per_1k_steps", "success_rate")
        }
        out[name]["mean_speed_mps"] = float(np.mean(speeds)) if speeds else float("nan")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("root", type=Path, help="a comparison or ablation folder (nli rl compare --out)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--episodes", type=int, default=None, help="test episodes per run (default: the config's)")
    ap.add_argument(
        "--protocols",
        default="deterministic,sampled",
        help=f"comma-separated test policies, of {', '.join(PROTOCOLS)} (Agent.test_policy says what each is)",
    )
    ap.add_argument("--workers", type=int, default=1, help="processes, a run each at a time (the same figures)")
    args = ap.parse_args()
    protocols = tuple(x.strip() for x in args.protocols.split(",") if x.strip())
    if not protocols or set(protocols) - set(PROTOCOLS):
        raise SystemExit(f"error: --protocols {args.protocols!r}: choose from {', '.join(PROTOCOLS)}")
    from tqdm import tqdm

    from nli_taxonomy.atomic import atomic_write_json, atomic_write_text
    from rl_eval.metrics import mean_ci

    runs = _runs(args.root)
    if not runs:
        raise SystemExit(f"error: {args.root}: no run folders with an agent/ (nli rl compare --out writes them)")
    if args.workers > 1:
        import multiprocessing as mp
        from functools import partial

        with mp.get_context("spawn").Pool(args.workers) as pool:
            work = partial(evaluate_run, episodes=args.episodes, protocols=protocols)
            rows = list(tqdm(pool.imap(work, runs), total=len(runs), desc="runs"))  # in the order of runs
    else:
        rows = [evaluate_run(r, args.episodes, protocols) for r in tqdm(runs, desc="runs")]
    groups: dict[str, list[dict]] = {}
    for r in rows:
        rel = Path(r["run"]).relative_to(args.root)
        groups.setdefault(str(rel.parent), []).append(r)  # arm/task/method or task/method
    table = {}
    md = [
        f"# Test policy: {', '.join(protocols)} ({args.root.name})",
        "",
        "Same test episodes (seeds from 10,000), no coach. Mean [95% CI] over seeds.",
        "",
        "| runs | policy | lap complete % | collision-free % | collisions /1k steps | mean speed m/s | seeds |",
        "|---|---|---|---|---|---|---|",
    ]
    for g, rs in groups.items():
        table[g] = {}
        for pol in protocols:
            agg = {k: mean_ci([r[pol][k] for r in rs]).to_dict() for k in rs[0][pol]}
            table[g][pol] = agg

            def f(d, digits=1):
                return (
                    f"{d['mean']:.{digits}f} [{d['lo']:.{digits}f}, {d['hi']:.{digits}f}]"
                    if d["n"] > 1
                    else f"{d['mean']:.{digits}f}"
                )

            md.append(
                f"| {g} | {pol} | {f(agg['lap_completion_pct'])} | {f(agg['collision_free_pct'], 0)} "
                f"| {f(agg['collisions_per_1k_steps'], 2)} | {f(agg['mean_speed_mps'], 2)} | {len(rs)} |"
            )
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(
        args.out / "test_policy.json", {"root": str(args.root), "groups": table, "runs": rows}, strict=True
    )
    atomic_write_text(args.out / "TEST_POLICY.md", "\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
