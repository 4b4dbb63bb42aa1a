"""``nli rl``: train, evaluate and compare agents on the highway-env tasks (light imports only).

Option defaults and help texts come from the dataclasses (:mod:`nli_taxonomy.cli_options`): an option that
overrides a config file (``--steps``, ``--seeds``, ...) defaults to "the config's value", and its help
names the :class:`~rl_eval.experiment.ExperimentConfig` field and its built-in default.
"""

from __future__ import annotations

import json
import logging
from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

from nli_taxonomy.cli_options import (
    fail,
    field_doc,
    field_help,
    field_option,
    module_constant,
    parameter_default,
    parameter_option,
    str_enum,
)

rl_app = typer.Typer(
    help="RL harness: PPO / Dyna-PPO / Dyna-PPO+NLI with a simulated voice coach on highway-env.", no_args_is_help=True
)
log = logging.getLogger("rl_eval")

EXP = "rl_eval.config:ExperimentConfig"
RUN_EXPERIMENT = "rl_eval.experiment:run_experiment"

Task = str_enum("Task", module_constant("rl_eval.envs.racetrack", "TASKS"))
Channel = str_enum("Channel", module_constant("rl_eval.coach", "CHANNELS"))


class IfNoClassifier(str, Enum):
    fail = "fail"
    oracle = "oracle"


CONFIG_HELP = (
    "A packaged config (smoke | demo | paper | full | reference | traffic | traffic2 | ablation: "
    "`nli rl configs` lists them) or a TOML/JSON ExperimentConfig (or ablation) file, e.g. a tuning pass's "
    "variant, benchmarks/data/rl_tuning/pass4/bc0.5_start0.toml."
)


def parse_seeds(text: str, option: str = "--seeds") -> list[int]:
    """``1,2,3`` or ``300-319`` (inclusive) or a mix -> a list of ints (duplicates refused)."""
    out: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",")):
            if not part:
                continue
            lo, sep, hi = part.partition("-")
            if sep and lo:  # a range a-b, inclusive
                if int(hi) < int(lo):
                    raise ValueError
                out += list(range(int(lo), int(hi) + 1))
            else:
                out.append(int(part))
    except ValueError:
        raise ValueError(
            f"{option}: expected comma-separated integers or ranges (1,2,3 or 300-319), got {text!r}"
        ) from None
    if not out:
        raise ValueError(f"{option}: no seed given")
    dup = sorted({s for s in out if out.count(s) > 1})
    if dup:
        raise ValueError(f"{option}: seed(s) {', '.join(map(str, dup))} given twice")
    return out


def _names(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


@rl_app.command("compare")
def compare(
    config: str = typer.Option("demo", help=CONFIG_HELP),
    out: Path = typer.Option(
        ...,
        help="Output folder (runs + REPORT.md). Rerunning reuses the finished runs made with "
        "the same config and refuses runs made with another one (see --overwrite).",
    ),
    workers: int = parameter_option(RUN_EXPERIMENT, "workers", help="Parallel worker processes.", min=1),
    ray: str = typer.Option(
        None, "--ray", help="Ray cluster address (e.g. auto or 127.0.0.1:6379) instead of local workers."
    ),
    seeds: str = field_option(EXP, "seeds", override=True, help=field_help(EXP, "seeds") + ", e.g. 1,2,3 or 300-319."),
    seed: Optional[int] = typer.Option(None, help="Run a single seed (same as --seeds N).", min=0),
    steps: Optional[int] = field_option(EXP, "total_timesteps", "--steps", override=True, min=1),
    channel: Optional[Channel] = typer.Option(None, help="Replace every NLI method's channel by this one."),
    methods: str = field_option(EXP, "methods", override=True, help=field_help(EXP, "methods") + "; comma-separated."),
    tasks: str = field_option(
        EXP, "tasks", override=True, help="Tasks, comma-separated: " + field_doc(EXP, "tasks").help + "."
    ),
    eval_episodes: Optional[int] = field_option(
        EXP,
        "eval_episodes",
        override=True,
        min=1,
        help="Test episodes per run, every task (sets eval_episodes and lap_eval_episodes).",
    ),
    videos: Optional[bool] = field_option(EXP, "save_video", "--videos/--no-videos", override=True),
    overwrite: bool = typer.Option(
        False,
        help="Delete the runs in --out made with another config (and redo those in "
        "this comparison) instead of refusing.",
    ),
    if_no_classifier: IfNoClassifier = typer.Option(
        IfNoClassifier.fail,
        help="When the text/voice channels' classifier is missing: fail, or oracle (run those "
        "methods on the oracle channel, said loudly in the report).",
    ),
) -> None:
    """Run methods x tasks x seeds and write REPORT.md with the tables and learning curves."""
    from dataclasses import replace

    from rl_eval.ablation import is_ablation
    from rl_eval.config import load_config
    from nli_taxonomy.outdir import FolderBusyError, ForeignOutputError, claim_output
    from rl_eval.experiment import ConfigMismatch, run_experiment
    from rl_eval.methods import get_method

    if is_ablation(config):
        return _compare_ablation(
            config,
            out,
            workers,
            ray,
            seeds,
            seed,
            steps,
            eval_episodes,
            overwrite,
            unsupported={"--channel": channel, "--methods": methods, "--tasks": tasks, "--videos": videos},
            if_no_classifier=if_no_classifier,
        )
    try:
        cfg = load_config(config)
        over: dict = {}
        if seed is not None and seeds:
            raise ValueError("give --seed or --seeds, not both")
        if seed is not None:
            over["seeds"] = [seed]
        if seeds:
            over["seeds"] = parse_seeds(seeds)
        if steps is not None:
            over["total_timesteps"] = steps
        if methods:
            over["methods"] = _names(methods)
        if tasks:
            over["tasks"] = _names(tasks)
        if eval_episodes is not None:
            over["eval_episodes"] = over["lap_eval_episodes"] = eval_episodes
        if videos is not None:
            over["save_video"] = videos
        cfg = replace(cfg, **over)  # validates (ExperimentConfig.__post_init__)
        if channel is not None:
            ms = [get_method(m).with_channel(channel.value).id if get_method(m).nli else m for m in cfg.methods]
            cfg = replace(cfg, methods=list(dict.fromkeys(ms)))
    except ValueError as e:
        raise fail(_name_options(str(e))) from None
    if not _check_classifier(cfg.methods, if_no_classifier):
        ms = [get_method(m).with_channel("oracle").id if get_method(m).needs_classifier else m for m in cfg.methods]
        cfg = replace(cfg, methods=list(dict.fromkeys(ms)), name=f"{cfg.name} (ORACLE fallback: classifier missing)")
    try:
        claim_output(out, "nli rl compare")
        results = run_experiment(cfg, out, workers=workers, ray_address=ray, overwrite=overwrite)
    except (ConfigMismatch, ForeignOutputError, FolderBusyError) as e:
        raise fail(str(e)) from None
    failed = [r for r in results if "error" in r]
    from rl_eval.report import write_report

    report = write_report(out, videos=cfg.save_video)
    typer.echo(f"{len(results) - len(failed)} runs finished; report: {report}")
    if failed:
        typer.secho(
            f"{len(failed)} run(s) failed: " + ", ".join(f"{r['task']}/{r['method']}/seed{r['seed']}" for r in failed),
            fg=typer.colors.RED,
            err=True,
        )
        raise typer.Exit(1)


def _check_classifier(methods: list[str], if_no_classifier: IfNoClassifier) -> bool:
    """True when the text/voice channels' classifier loads (or none is needed); else fail or warn (oracle)."""
    from rl_eval.methods import get_method

    needs = [m for m in methods if get_method(m).needs_classifier]
    if not needs:
        return True
    try:
        from rl_eval import commands

        commands.load_interpreter()
        return True
    except Exception as e:  # noqa: BLE001 - any load failure means no text channel
        if if_no_classifier == IfNoClassifier.fail:
            raise fail(f"{e}\n(rerun with --if-no-classifier oracle to use the oracle channel instead)") from None
        typer.secho(
            f"WARNING: the classifier is not available ({e}); running {needs} on the ORACLE channel",
            fg=typer.colors.YELLOW,
            err=True,
        )
        return False


def _compare_ablation(
    config: str,
    out: Path,
    workers: int,
    ray: Optional[str],
    seeds: Optional[str],
    seed: Optional[int],
    steps: Optional[int],
    eval_episodes: Optional[int],
    overwrite: bool,
    unsupported: dict,
    if_no_classifier: IfNoClassifier,
) -> None:
    """``nli rl compare --config ablation``: every arm in OUT/<arm>/, then OUT/REPORT.md with the gains."""
    import shlex
    import sys

    from nli_taxonomy.outdir import FolderBusyError, ForeignOutputError, claim_output
    from rl_eval.ablation import load_ablation, run_ablation, write_ablation_report
    from rl_eval.experiment import ConfigMismatch

    try:
        given = [k for k, v in unsupported.items() if v]
        if given:
            raise ValueError(
                f"{', '.join(given)}: not with an ablation ({config}): each arm sets its own methods, "
                "tasks and channel; edit the file (or a copy) instead"
            )
        ab = load_ablation(config)
        over: dict = {}
        if seed is not None and seeds:
            raise ValueError("give --seed or --seeds, not both")
        if seed is not None or seeds:
            over["seeds"] = [seed] if seed is not None else parse_seeds(seeds)
        if steps is not None:
            over["total_timesteps"] = steps
        if eval_episodes is not None:
            over["eval_episodes"] = over["lap_eval_episodes"] = eval_episodes
        ab = ab.with_overrides(**over) if over else ab
    except ValueError as e:
        raise fail(_name_options(str(e))) from None
    methods = list(dict.fromkeys(m for a in ab.arms for m in a.config.methods))
    if not _check_classifier(methods, if_no_classifier):
        raise fail("an ablation measures the paper's method on its own channel; it does not fall back to the oracle")
    command = "nli " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    try:
        claim_output(out, "nli rl compare")
        results = run_ablation(ab, out, workers=workers, ray_address=ray, overwrite=overwrite, command=command)
    except (ConfigMismatch, ForeignOutputError, FolderBusyError) as e:
        raise fail(str(e)) from None
    report = write_ablation_report(ab, out, command=command)
    failed = [r for rs in results.values() for r in rs if "error" in r]
    typer.echo(
        f"{sum(len(rs) for rs in results.values()) - len(failed)} runs finished in {len(ab.arms)} arms; "
        f"report: {report}"
    )
    if failed:
        typer.secho(
            f"{len(failed)} run(s) failed: " + ", ".join(f"{r['task']}/{r['method']}/seed{r['seed']}" for r in failed),
            fg=typer.colors.RED,
            err=True,
        )
        raise typer.Exit(1)


_OPTION_OF = {
    "total_timesteps": "--steps",
    "seeds": "--seeds",
    "methods": "--methods",
    "tasks": "--tasks",
    "eval_episodes": "--eval-episodes",
    "lap_eval_episodes": "--eval-episodes",
}


def _name_options(msg: str) -> str:
    """``ExperimentConfig.total_timesteps ...`` -> ``ExperimentConfig.total_timesteps (--steps) ...``."""
    for key, opt in _OPTION_OF.items():
        tag = f"ExperimentConfig.{key}"
        if tag in msg and f"{tag} (" not in msg:
            msg = msg.replace(tag, f"{tag} ({opt})", 1)
    return msg


@rl_app.command("configs")
def configs_cmd() -> None:
    """List the packaged configs (`--config NAME`) with their first comment line."""
    from rl_eval.config import config_description, config_names

    for n in config_names():
        typer.echo(f"{n:40s} {config_description(n)}")


@rl_app.command("train")
def train(
    method: str = typer.Option(
        "dyna_ppo_nli_text",
        help="A method id: ppo, dyna_ppo, dyna_ppo_nli_{oracle,text,voice}, "
        "dyna_ppo_nli_bc_{oracle,text,voice}, deep_coach, sb3_ppo, sb3_sac.",
    ),
    task: Task = typer.Option(Task("full_lap"), help="The task to train on."),
    steps: Optional[int] = field_option(EXP, "total_timesteps", "--steps", override=True, min=1),
    seed: Optional[int] = typer.Option(None, help="Training seed. Default: the config's first seed.", min=0),
    out: Path = typer.Option(..., help="Run folder (config.json, curve.json, result.json, agent/)."),
    config: str = typer.Option("full", help="The hyperparameters: " + CONFIG_HELP),
    eval_episodes: Optional[int] = field_option(
        EXP,
        "eval_episodes",
        override=True,
        min=1,
        help="Test episodes after training (sets eval_episodes and lap_eval_episodes).",
    ),
    overwrite: bool = typer.Option(False, help="Redo the run if --out holds one made with another config."),
) -> None:
    """Train one agent and evaluate it."""
    from dataclasses import replace

    from rl_eval.config import load_config
    from nli_taxonomy.outdir import ForeignOutputError, claim_output
    from rl_eval.experiment import ConfigMismatch, RunSpec, run_one

    try:
        cfg = load_config(config)
        over: dict = {"methods": [method], "tasks": [task.value], "seeds": [cfg.seeds[0] if seed is None else seed]}
        if steps is not None:
            over["total_timesteps"] = steps
        if eval_episodes is not None:
            over["eval_episodes"] = over["lap_eval_episodes"] = eval_episodes
        cfg = replace(cfg, **over)
    except ValueError as e:
        raise fail(_name_options(str(e))) from None
    spec = RunSpec(method, task.value, cfg.seeds[0])
    try:
        claim_output(out, "nli rl train")
        res = run_one(spec, cfg, out, overwrite=overwrite)
    except (ConfigMismatch, ForeignOutputError) as e:
        raise fail(str(e)) from None
    typer.echo(json.dumps({k: v for k, v in res.items() if k != "instructions_by_intent"}, indent=2))


@rl_app.command("eval")
def evaluate_cmd(
    run: Path = typer.Argument(..., help="A run folder written by `nli rl train`/`compare` (has agent/)."),
    episodes: int = field_option(EXP, "eval_episodes", "--episodes", min=1, help="Test episodes (the paper: 100)."),
    task: Optional[Task] = typer.Option(None, help="Evaluate on another task than the one trained on."),
    seed: int = typer.Option(
        module_constant("rl_eval.experiment", "TEST_SEED0"),
        help="Seed of the first test episode (the training runs' tests start here too).",
    ),
    video: Path = typer.Option(None, help="Also render the first test episode to this mp4."),
    sampled: bool = typer.Option(
        False,
        help="Sample actions as in training (seeded by --seed) instead of taking the "
        "Gaussian's mean (ExperimentConfig.test_policy = sampled).",
    ),
    mean: bool = typer.Option(
        False,
        help="Drive by the mean of the sampled actions (deterministic; ExperimentConfig.test_policy = mean).",
    ),
) -> None:
    """Evaluate a trained agent: success rate, lap completion, cumulative reward, lane deviation, collisions."""
    from rl_eval.envs import make_env
    from rl_eval.experiment import AGENT_DIR, load_agent
    from rl_eval.metrics import evaluate, run_episode

    cfg_p, agent_p = run / "config.json", run / AGENT_DIR
    if not cfg_p.is_file() or not agent_p.is_dir():
        raise fail(f"{run}: not a run folder (needs config.json and {AGENT_DIR}/)")
    cfgd = json.loads(cfg_p.read_text())
    t = task.value if task else cfgd["task"]
    env = make_env(t, observation=cfgd["experiment"].get("observation", "kinematic"))
    try:
        agent = load_agent(run)
    except (OSError, ValueError) as e:
        raise fail(str(e)) from None
    if sampled and mean:
        raise fail("--sampled and --mean are two test policies: give one")

    name = "sampled" if sampled else "mean" if mean else "deterministic"
    m = evaluate(env, agent.test_policy(name, seed), episodes, seed0=seed)
    typer.echo(json.dumps({"task": t, "policy": name, **m}, indent=2))
    if video:
        from rl_eval.report import write_video

        venv = make_env(t, render_mode="rgb_array")
        frames: list = []
        run_episode(venv, agent.test_policy(name, seed), seed, frames=frames)
        write_video(frames, video)
        typer.echo(f"video: {video}")


@rl_app.command("report")
def report_cmd(
    roots: List[Path] = typer.Argument(
        ..., help="A comparison folder (from `nli rl compare`); with --pool, two or more."
    ),
    out: Path = typer.Option(None, help="Where to write REPORT.md (default: the folder itself; required with --pool)."),
    pool: bool = typer.Option(
        False,
        "--pool",
        help="Pool the folders (the same config on disjoint seeds) into one "
        "table: summary.json, steps_to_match.json, pooled_from.json, REPORT.md.",
    ),
    videos: bool = typer.Option(False, help="Render a test-episode mp4 per method."),
) -> None:
    """(Re)write REPORT.md for a finished or partial comparison, or pool several (--pool)."""
    from nli_taxonomy.outdir import check_output, claim_output

    if pool:
        if out is None:
            raise fail("--pool needs --out (the pooled report's folder)")
        from rl_eval.report import write_pooled_report

        cmd = "nli rl report --pool " + " ".join(str(r) for r in roots) + f" --out {out}"
        try:
            claim_output(out, "nli rl report")  # a ValueError
            p = write_pooled_report(roots, out, command=cmd)
        except ValueError as e:
            raise fail(str(e)) from None
        typer.echo(f"report: {p}")
        return
    if len(roots) != 1:
        raise fail(f"got {len(roots)} folders: give one, or --pool to pool several")
    try:
        if out is not None:
            claim_output(out, "nli rl report")
        else:  # REPORT.md goes into the comparison itself: it must be one (a missing folder is reported below)
            check_output(roots[0], "nli rl report", "folder")
        if (roots[0] / "ablation.json").is_file():  # an ablation: every arm's report and the table of gains
            from rl_eval.ablation import load_ablation_folder, write_ablation_report

            if out is not None:
                raise ValueError(f"{roots[0]} is an ablation folder: its REPORT.md is written there (no --out)")
            p = write_ablation_report(load_ablation_folder(roots[0]), roots[0])
            typer.echo(f"report: {p}")
            return
        from rl_eval.report import write_report

        p = write_report(roots[0], out, videos=videos)
    except ValueError as e:
        raise fail(str(e)) from None
    typer.echo(f"report: {p}")


def _floats_default(name: str) -> str:
    return ",".join(f"{v:g}" for v in parameter_default("rl_eval.robustness:variants", name))


@rl_app.command("robustness")
def robustness_cmd(
    config: str = typer.Option("demo", help="Its first NLI method is swept. " + CONFIG_HELP),
    out: Path = typer.Option(..., help="Output folder; one sub-folder per variant (resumable)."),
    drop: str = typer.Option(_floats_default("drops"), help="Dropped-utterance probabilities."),
    delay: str = typer.Option(_floats_default("delays"), help="Extra delays in seconds."),
    mislabel: str = typer.Option(_floats_default("mislabels"), help="Mislabel probabilities."),
    workers: int = parameter_option(RUN_EXPERIMENT, "workers", help="Parallel worker processes.", min=1),
    seeds: str = field_option(EXP, "seeds", override=True, help=field_help(EXP, "seeds") + ", e.g. 1,2,3."),
) -> None:
    """Inject instruction errors (dropped, delayed, mislabeled) and report the sensitivity."""
    from dataclasses import replace

    from rl_eval.config import load_config
    from nli_taxonomy.atomic import atomic_write_json, atomic_write_text
    from rl_eval.experiment import ConfigMismatch
    from rl_eval.robustness import robustness_table, run_robustness, variants
    from nli_taxonomy.outdir import claim_output

    def floats(x: str, option: str) -> tuple[float, ...]:
        try:
            return tuple(float(v) for v in x.split(",") if v.strip())
        except ValueError:
            raise ValueError(f"{option}: expected comma-separated numbers, got {x!r}") from None

    try:
        cfg = load_config(config)
        if seeds:
            cfg = replace(cfg, seeds=parse_seeds(seeds))
        sweep = variants(floats(drop, "--drop"), floats(delay, "--delay"), floats(mislabel, "--mislabel"))
        claim_output(out, "nli rl robustness")  # its ForeignOutputError is a ValueError
        summary = run_robustness(cfg, out, sweep=sweep, workers=workers)
    except (ValueError, ConfigMismatch) as e:
        raise fail(str(e)) from None
    md = "# Robustness to instruction errors\n\n" + robustness_table(summary) + "\n"
    atomic_write_text(out / "ROBUSTNESS.md", md)
    atomic_write_json(out / "robustness.json", summary, strict=True)
    typer.echo(md)


@rl_app.command("check-envs")
def check_envs() -> None:
    """Run gymnasium's check_env on every registered task."""
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    from rl_eval.envs import ENV_IDS

    for env_id in ENV_IDS.values():
        check_env(gym.make(env_id).unwrapped, skip_render_check=True)
        typer.echo(f"{env_id}: ok")


def register(app: typer.Typer) -> None:
    app.add_typer(rl_app, name="rl")
