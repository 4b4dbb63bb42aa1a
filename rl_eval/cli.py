"""``nli rl``: train, evaluate and compare agents on the highway-env tasks (light imports only)."""

from __future__ import annotations

import json
import logging
from enum import Enum
from pathlib import Path

import typer

rl_app = typer.Typer(help="RL harness: PPO / Dyna-PPO / Dyna-PPO+NLI with a simulated voice coach on highway-env.",
                     no_args_is_help=True)
log = logging.getLogger("rl_eval")


class Task(str, Enum):
    lane_following = "lane_following"
    full_lap = "full_lap"
    avoidance = "avoidance"


class Channel(str, Enum):
    oracle = "oracle"
    text = "text"
    voice = "voice"


def _fail(msg: str) -> None:
    typer.secho(f"error: {msg}", fg=typer.colors.RED, err=True)
    raise typer.Exit(2)


@rl_app.command("compare")
def compare(
    config: str = typer.Option("demo", help="smoke | demo | paper | full | reference, or a JSON ExperimentConfig file."),
    out: Path = typer.Option(..., help="Output folder (runs + REPORT.md); rerunning skips finished runs."),
    workers: int = typer.Option(2, help="Parallel worker processes."),
    ray: str = typer.Option(None, "--ray", help="Ray cluster address (e.g. auto or 127.0.0.1:6379) instead of local workers."),
    seeds: str = typer.Option(None, help="Override the seeds, e.g. 1,2,3."),
    seed: int = typer.Option(None, help="Run a single seed (same as --seeds N)."),
    steps: int = typer.Option(None, help="Override the env-step budget per run."),
    channel: Channel = typer.Option(None, help="Replace every NLI method's channel by this one."),
    methods: str = typer.Option(None, help="Override the methods, e.g. dyna_ppo,dyna_ppo_nli_text."),
    tasks: str = typer.Option(None, help="Override the tasks, e.g. full_lap,avoidance."),
    eval_episodes: int = typer.Option(None, help="Override the test episodes per run."),
    videos: bool = typer.Option(True, help="Render a test-episode mp4 per method."),
    if_no_classifier: str = typer.Option("fail", help="When the text/voice channels' classifier is missing: fail, or "
                                         "oracle (run those methods on the oracle channel, said loudly in the report)."),
) -> None:
    """Run methods x tasks x seeds and write REPORT.md with the tables and learning curves."""
    from dataclasses import replace

    from rl_eval.experiment import load_config, run_experiment
    from rl_eval.report import write_report

    try:
        cfg = load_config(config)
        if seed is not None:
            cfg = replace(cfg, seeds=[seed])
        if seeds:
            cfg = replace(cfg, seeds=[int(s) for s in seeds.split(",")])
        if steps:
            cfg = replace(cfg, total_timesteps=steps)
        if methods:
            cfg = replace(cfg, methods=[m.strip() for m in methods.split(",") if m.strip()])
        if tasks:
            cfg = replace(cfg, tasks=[t.strip() for t in tasks.split(",") if t.strip()])
        if eval_episodes:
            cfg = replace(cfg, eval_episodes=eval_episodes, lap_eval_episodes=eval_episodes)
        cfg.__post_init__()
        if channel is not None:
            from rl_eval.experiment import parse_method

            bases = [parse_method(m)[0] for m in cfg.methods]
            ms = [f"{b}_{channel.value}" if b.startswith("dyna_ppo_nli") else m for m, b in zip(cfg.methods, bases)]
            cfg = replace(cfg, methods=list(dict.fromkeys(ms)))
    except ValueError as e:
        _fail(str(e))
    if if_no_classifier not in ("fail", "oracle"):
        _fail(f"--if-no-classifier: expected fail or oracle, got {if_no_classifier!r}")
    needs = [m for m in cfg.methods if m.endswith(("_text", "_voice")) or m in ("deep_coach", "dyna_ppo_nli", "dyna_ppo_nli_bc")]
    if needs:
        try:
            from rl_eval.coach import load_interpreter

            load_interpreter()
        except Exception as e:  # noqa: BLE001 - any load failure means no text channel
            if if_no_classifier == "fail":
                _fail(f"{e}\n(rerun with --if-no-classifier oracle to use the oracle channel instead)")
            import re

            ms = [re.sub(r"_(text|voice)$", "_oracle", m) if m in needs else m for m in cfg.methods]
            ms = [m + "_oracle" if m in ("deep_coach", "dyna_ppo_nli", "dyna_ppo_nli_bc") else m for m in ms]
            typer.secho(f"WARNING: the classifier is not available ({e}); running {needs} on the ORACLE channel",
                        fg=typer.colors.YELLOW, err=True)
            cfg = replace(cfg, methods=list(dict.fromkeys(ms)), name=f"{cfg.name} (ORACLE fallback: classifier missing)")
    out.mkdir(parents=True, exist_ok=True)
    results = run_experiment(cfg, out, workers=workers, ray_address=ray)
    failed = [r for r in results if "error" in r]
    report = write_report(out, videos=videos and cfg.save_video)
    typer.echo(f"{len(results)} runs finished; report: {report}")
    if failed:
        raise typer.Exit(1)


@rl_app.command("train")
def train(
    method: str = typer.Option("dyna_ppo_nli_text", help="ppo, dyna_ppo, dyna_ppo_nli_{oracle,text,voice}, deep_coach, sb3_ppo, sb3_sac"),
    task: Task = typer.Option(Task.full_lap),
    steps: int = typer.Option(12_288, help="Env-step budget."),
    seed: int = typer.Option(1),
    out: Path = typer.Option(..., help="Run folder (config.json, curve.json, result.json, agent.safetensors)."),
    config: str = typer.Option("full", help="Preset or JSON config for the hyperparameters."),
    eval_episodes: int = typer.Option(20, help="Test episodes after training."),
) -> None:
    """Train one agent and evaluate it."""
    from dataclasses import replace

    from rl_eval.experiment import RunSpec, load_config, run_one

    try:
        cfg = replace(load_config(config), methods=[method], tasks=[task.value], seeds=[seed], total_timesteps=steps,
                      eval_episodes=eval_episodes, lap_eval_episodes=eval_episodes)
    except ValueError as e:
        _fail(str(e))
    spec = RunSpec(method, task.value, seed)
    res = run_one(spec, cfg, out)
    typer.echo(json.dumps({k: v for k, v in res.items() if k != "instructions_by_intent"}, indent=2))


@rl_app.command("eval")
def evaluate_cmd(
    run: Path = typer.Argument(..., help="A run folder written by `nli rl train`/`compare` (has agent.safetensors)."),
    episodes: int = typer.Option(100, help="Test episodes (the paper: 100)."),
    task: Task = typer.Option(None, help="Evaluate on another task than the one trained on."),
    seed: int = typer.Option(10_000, help="Seed of the first test episode."),
    video: Path = typer.Option(None, help="Also render the first test episode to this mp4."),
) -> None:
    """Evaluate a trained agent: success rate, lap completion, cumulative reward, lane deviation."""
    from rl_eval.algos.ppo import PPOConfig, policy_fn
    from rl_eval.envs import make_env
    from rl_eval.experiment import load_agent
    from rl_eval.metrics import evaluate, run_episode

    cfg_p, agent_p = run / "config.json", run / "agent.safetensors"
    if not cfg_p.is_file() or not agent_p.is_file():
        _fail(f"{run}: not a run folder (needs config.json and agent.safetensors)")
    cfgd = json.loads(cfg_p.read_text())
    t = task.value if task else cfgd["task"]
    env = make_env(t)
    agent = load_agent(agent_p, env.observation_space.shape[0], env.action_space.shape[0], PPOConfig(**cfgd["experiment"]["ppo"]))
    m = evaluate(env, policy_fn(agent), episodes, seed0=seed)
    typer.echo(json.dumps({"task": t, **m}, indent=2))
    if video:
        from rl_eval.report import write_video

        venv = make_env(t, render_mode="rgb_array")
        frames: list = []
        run_episode(venv, policy_fn(agent), seed, frames=frames)
        write_video(frames, video)
        typer.echo(f"video: {video}")


@rl_app.command("report")
def report_cmd(
    root: Path = typer.Argument(..., help="A comparison folder (from `nli rl compare`)."),
    out: Path = typer.Option(None, help="Where to write REPORT.md (default: the folder itself)."),
    videos: bool = typer.Option(False, help="Render a test-episode mp4 per method."),
) -> None:
    """(Re)write REPORT.md for a finished or partial comparison."""
    from rl_eval.report import write_report

    try:
        p = write_report(root, out, videos=videos)
    except ValueError as e:
        _fail(str(e))
    typer.echo(f"report: {p}")


@rl_app.command("robustness")
def robustness_cmd(
    config: str = typer.Option("demo", help="Preset or JSON config (its first NLI method is swept)."),
    out: Path = typer.Option(..., help="Output folder; one sub-folder per variant (resumable)."),
    drop: str = typer.Option("0.25,0.5", help="Dropped-utterance probabilities."),
    delay: str = typer.Option("0.5,1.0", help="Extra delays in seconds."),
    mislabel: str = typer.Option("0.1,0.3", help="Mislabel probabilities."),
    workers: int = typer.Option(2),
    seeds: str = typer.Option(None, help="Override the seeds, e.g. 1,2,3."),
) -> None:
    """Inject instruction errors (dropped, delayed, mislabeled) and report the sensitivity."""
    from dataclasses import replace

    from rl_eval.experiment import load_config
    from rl_eval.robustness import robustness_table, run_robustness, variants

    def floats(x: str) -> tuple[float, ...]:
        return tuple(float(v) for v in x.split(",") if v.strip())

    try:
        cfg = load_config(config)
        if seeds:
            cfg = replace(cfg, seeds=[int(s) for s in seeds.split(",")])
        sweep = variants(floats(drop), floats(delay), floats(mislabel))
    except ValueError as e:
        _fail(str(e))
    summary = run_robustness(cfg, out, sweep=sweep, workers=workers)
    md = "# Robustness to instruction errors\n\n" + robustness_table(summary) + "\n"
    out.mkdir(parents=True, exist_ok=True)
    (out / "ROBUSTNESS.md").write_text(md)
    (out / "robustness.json").write_text(json.dumps(summary, indent=2))
    typer.echo(md)


@rl_app.command("check-envs")
def check_envs() -> None:
    """Run gymnasium's check_env on every registered task."""
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from rl_eval.envs import ENV_IDS

    for task, env_id in ENV_IDS.items():
        check_env(gym.make(env_id).unwrapped, skip_render_check=True)
        typer.echo(f"{env_id}: ok")


def register(app: typer.Typer) -> None:
    app.add_typer(rl_app, name="rl")
