"""RL harness benchmarks (re-runnable; numbers on a shared machine read slow: say so).

1. Observation: highway-env's pandas ``KinematicObservation.observe()`` vs our numpy
   ``kinematics_features`` on the same states (target: >= 5x faster).
2. Env steps/s: stock ``racetrack-v0`` (Kinematics observation) vs our task env, empty and with 3 cars.
3. Training env steps/s: our PPO vs stable-baselines3 PPO on the same env and budget (target: ours >= SB3).
4. Optionally (``--compare CONFIG``): wall time of a full ``nli rl compare`` and its targets.

Writes ``bench_rl.json`` (every figure, the machine's load before and after, the commit) to ``--out``;
the committed results are ``benchmarks/results/rl_bench/bench_rl.json``, the figures the README quotes:

    .venv/bin/python benchmarks/bench_rl.py                # -> benchmarks/results/rl_bench/bench_rl.json
    .venv/bin/python benchmarks/bench_rl.py --quick --out reports/bench_rl   # a reduced run (fewer steps / reps)
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np


def bench_observation(n: int = 2000) -> dict:
    from highway_env.envs.common.observation import KinematicObservation

    from rl_eval.envs import make_env
    from rl_eval.envs.observation import KINEMATIC_FEATURES, kinematics_features

    env = make_env("avoidance")
    env.reset(seed=0)
    ref = KinematicObservation(env, features=list(KINEMATIC_FEATURES), vehicles_count=3)
    fr = None
    t_pd = t_np = 0.0
    for i in range(n):
        if i % 200 == 0:
            env.reset(seed=i)
            ref = KinematicObservation(env, features=list(KINEMATIC_FEATURES), vehicles_count=3)
            from rl_eval.envs.observation import default_features_range

            fr = default_features_range(env)
        env.step(np.array([0.0, 0.6, 0.0]))
        t0 = time.perf_counter()
        a = ref.observe()
        t1 = time.perf_counter()
        b = kinematics_features(env, KINEMATIC_FEATURES, 3, fr)
        t2 = time.perf_counter()
        t_pd += t1 - t0
        t_np += t2 - t1
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    return {"pandas_us": 1e6 * t_pd / n, "numpy_us": 1e6 * t_np / n, "speedup": t_pd / t_np}


def bench_env(n: int = 3000) -> dict:
    import gymnasium as gym
    import highway_env  # noqa: F401

    from rl_eval.envs import make_env

    out = {}
    for cars in (0, 3):
        stock = gym.make(
            "racetrack-v0", config={"observation": {"type": "Kinematics", "vehicles_count": 3}, "other_vehicles": cars}
        ).unwrapped
        ours = make_env("full_lap", other_vehicles=cars)
        for name, env, act in (
            ("stock_racetrack_v0", stock, np.array([0.0])),
            ("ours", ours, np.array([0.0, 0.6, 0.0])),
        ):
            env.reset(seed=0)
            t0 = time.perf_counter()
            for i in range(n):
                _, _, te, tr, _ = env.step(act)
                if te or tr:
                    env.reset(seed=i)
            out[f"{name}_{cars}cars_steps_per_s"] = n / (time.perf_counter() - t0)
    return out


def bench_training(steps: int = 8192, reps: int = 3, action_dist: str | None = None) -> dict:
    """Our PPO vs SB3 PPO, same env and budget; warm-up first, then alternating repetitions (median).

    ``action_dist``: our policy's distribution (default: PPOConfig's); SB3's MlpPolicy is its plain Gaussian.
    """
    import torch
    from stable_baselines3 import PPO

    from rl_eval.algos.ppo import PPOConfig, train
    from rl_eval.envs import make_env

    torch.set_num_threads(1)
    dist = {"action_dist": action_dist} if action_dist else {}

    def ours(n):
        env = make_env("full_lap")
        t0 = time.perf_counter()
        train(env, PPOConfig(total_timesteps=n, num_steps=1024, num_minibatches=8, update_epochs=8, seed=1, **dist))
        return n / (time.perf_counter() - t0)

    def sb3(n):
        model = PPO(
            "MlpPolicy", make_env("full_lap"), n_steps=1024, batch_size=128, n_epochs=8, seed=1, device="cpu", verbose=0
        )
        t0 = time.perf_counter()
        model.learn(total_timesteps=n)
        return n / (time.perf_counter() - t0)

    ours(1024), sb3(1024)  # warm-up: imports, first allocations
    a, b = [], []
    for _ in range(reps):
        a.append(ours(steps))
        b.append(sb3(steps))
    return {
        "ours_ppo_steps_per_s": float(np.median(a)),
        "sb3_ppo_steps_per_s": float(np.median(b)),
        "ratio": float(np.median(a) / np.median(b)),
        "ours_all": a,
        "sb3_all": b,
        "pair_ratios": [x / y for x, y in zip(a, b)],  # each repetition's two runs, back to back: the load they shared
        "steps": steps,
        "action_dist": action_dist or getattr(PPOConfig(), "action_dist", "gaussian"),
        "note": "same env (nli/FullLap-v0), rollout 1024, 8 epochs x 8 minibatches of 128, 1 torch thread, median of alternating reps",
    }


def _commit() -> str | None:
    import subprocess

    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=Path(__file__).parent
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return os.environ.get("GIT_COMMIT")  # a source snapshot without .git (git archive)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "rl_bench"))
    ap.add_argument("--steps", type=int, default=8192, help="training steps for the PPO vs SB3 comparison")
    ap.add_argument("--reps", type=int, default=3, help="alternating repetitions of the training comparison (median)")
    ap.add_argument(
        "--quick", action="store_true", help="a reduced run: 2048 training steps, 1 repetition, fewer env steps"
    )
    ap.add_argument("--compare", default=None, help="also time `nli rl compare --config CONFIG`")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--action-dist", default=None, help="our PPO's action distribution (default: PPOConfig's)")
    ap.add_argument("--training-only", action="store_true", help="only the PPO vs SB3 comparison (3.)")
    args = ap.parse_args()
    if args.quick:
        args.steps, args.reps = 2048, 1
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import platform
    import time as _t

    import torch

    res = {
        "date": _t.strftime("%Y-%m-%d %H:%M:%S %z"),
        "commit": _commit(),
        "quick": args.quick,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "machine": platform.machine(),
        "load_average": os.getloadavg(),
        "cpus": os.cpu_count(),
    }
    if not args.training_only:
        res["observation"] = bench_observation(500 if args.quick else 2000)
        print("observation", res["observation"], flush=True)
        res["env"] = bench_env(1000 if args.quick else 3000)
        print("env", res["env"], flush=True)
    res["training"] = bench_training(args.steps, args.reps, args.action_dist)
    print("training", res["training"], flush=True)
    if args.compare:
        from rl_eval.config import load_config
        from rl_eval.experiment import run_experiment
        from rl_eval.report import aggregate, gain_summary, write_report

        t0 = time.perf_counter()
        results = run_experiment(load_config(args.compare), out / "compare", workers=args.workers)
        res["compare"] = {
            "config": args.compare,
            "wall_s": time.perf_counter() - t0,
            "targets": gain_summary(aggregate(results)),
        }
        write_report(out / "compare")
        print("compare", res["compare"], flush=True)
    res["load_average_end"] = os.getloadavg()
    from nli_taxonomy.atomic import atomic_write_json

    atomic_write_json(out / "bench_rl.json", res, strict=True)
    print(json.dumps(res, indent=2))
    print(f"written: {out / 'bench_rl.json'}")


if __name__ == "__main__":
    main()
