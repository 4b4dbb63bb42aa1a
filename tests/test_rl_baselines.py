"""The reference methods through the harness a user runs them with (rl_eval.experiment.run_one): Deep COACH
(rl_eval/baselines/deep_coach.py) on the simulated coach's oracle channel, and the stable-baselines3 PPO and
SAC baselines (rl_eval/baselines/sb3.py). Real highway-env, real training, tiny budgets (the `smoke` sizes).

What a user depends on: a finished run folder whose result.json has finite metrics in range, exactly the
env-step budget asked for (the comparison's premise: the same budget for every method), Deep COACH trained
by the coach's words (and only by them), a saved agent that loads and scores what result.json says, and
seeded SB3 runs that repeat exactly.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from rl_eval.algos.ppo import PPOConfig
from rl_eval.coach import CoachConfig
from rl_eval.config import ExperimentConfig
from rl_eval.experiment import RunSpec, run_one

TASK = "lane_following"
BUDGET = 512
TEST_METRICS = ("success_rate", "lap_completion_pct", "cumulative_reward", "avg_deviation_m", "episodes")
TIMING = ("train_s", "env_steps_per_s")  # wall-clock figures: the only fields two identical runs may differ in


def _cfg(methods, **kw) -> ExperimentConfig:
    """The `smoke` preset's sizes (rl_eval/experiment.py) for one task and seed."""
    base = dict(
        name="baselines-test",
        methods=list(methods),
        tasks=[TASK],
        seeds=[1],
        total_timesteps=BUDGET,
        eval_episodes=2,
        lap_eval_episodes=2,
        curve_episodes=1,
        save_video=False,
        ppo=PPOConfig(num_steps=256, num_minibatches=4, update_epochs=2),
        coach=CoachConfig(channel="oracle", start_epoch=1),
    )
    base.update(kw)
    return ExperimentConfig(**base)


def _run(root, method, seed=1, **kw):
    spec = RunSpec(method, TASK, seed)
    result = run_one(spec, _cfg([method], seeds=[seed], **kw), root)
    return result, spec.dir(root)


def _check_finished_run(result, run_dir, cfg_episodes=2):
    """result.json is the returned result, every metric finite and in its range, the budget spent exactly."""
    on_disk = json.loads((run_dir / "result.json").read_text())
    assert on_disk == json.loads(json.dumps(result))
    for k in TEST_METRICS + ("env_steps", "overridden_share", *TIMING):
        assert isinstance(result[k], (int, float)) and math.isfinite(result[k]), (k, result[k])
    assert 0.0 <= result["success_rate"] <= 100.0 and 0.0 <= result["lap_completion_pct"] <= 100.0
    assert result["avg_deviation_m"] >= 0.0 and result["episodes"] == cfg_episodes
    assert 0.0 <= result["overridden_share"] <= 1.0 and result["train_s"] > 0
    assert (result["method"], result["task"]) == (run_dir.parent.name, TASK)
    config = json.loads((run_dir / "config.json").read_text())
    assert config["method"] == result["method"] and config["experiment"]["total_timesteps"] == BUDGET
    assert result["env_steps"] == BUDGET, (
        f"{result['method']} trained {result['env_steps']} env steps on a budget of {BUDGET}"
    )


def _saved_agent(run_dir):
    """The weights the run saved (``agent.safetensors`` or ``agent/model.safetensors``: whatever the layout, one
    safetensors file), or None when the run saved no agent."""
    from safetensors.numpy import load_file

    files = sorted(run_dir.rglob("*.safetensors"))
    assert len(files) <= 1, files
    return load_file(str(files[0])) if files else None


# ------------------------------------------------------------------------------------------------ Deep COACH
@pytest.fixture(scope="module")
def deep_coach_runs(tmp_path_factory):
    """The same seed twice: with the coach speaking from epoch 1, and with a coach that never starts."""
    coached = _run(tmp_path_factory.mktemp("dc"), "deep_coach_oracle")
    silent = _run(
        tmp_path_factory.mktemp("dc_silent"), "deep_coach_oracle", coach=CoachConfig(channel="oracle", start_epoch=99)
    )
    return coached, silent


def test_deep_coach_run_is_finished_in_range_and_on_budget(deep_coach_runs):
    (result, run_dir), _ = deep_coach_runs
    _check_finished_run(result, run_dir)
    assert _saved_agent(run_dir) and (run_dir / "override_log.parquet").is_file()
    curve = json.loads((run_dir / "curve.json").read_text())
    # one learning-curve point per rollout of ppo.num_steps; the coach is silent in epoch 0, speaks from epoch 1
    assert [p["global_step"] for p in curve] == [256, 512]
    assert [p["coach_active"] for p in curve] == [False, True]


def test_deep_coach_hears_only_evaluative_feedback_and_it_changes_the_policy(deep_coach_runs):
    from nli_taxonomy import load_taxonomy

    (result, run_dir), (silent, silent_dir) = deep_coach_runs
    tax = load_taxonomy()
    rewards = {s.id for s in tax.subtypes if tax.type_of(s.id) == "reward"}
    assert result["instructions_spoken"] > 0, "the coach said nothing to Deep COACH"
    assert result["instructions_by_intent"] and set(result["instructions_by_intent"]) <= rewards, result[
        "instructions_by_intent"
    ]
    assert sum(result["instructions_by_intent"].values()) >= result["instructions_spoken"] > 0
    assert result["overridden_share"] == 0.0  # feedback only: no action ever overridden
    # the silent coach's run, same seed and same initialisation: no feedback, no update
    assert silent["instructions_spoken"] == 0 and silent["env_steps"] == BUDGET
    coached_w, silent_w = _saved_agent(run_dir), _saved_agent(silent_dir)
    assert set(coached_w) == set(silent_w)
    changed = [k for k in coached_w if not np.array_equal(coached_w[k], silent_w[k])]
    assert changed, "Deep COACH's policy is the same with and without the coach's feedback"


def test_deep_coach_saved_agent_loads_and_scores_what_result_json_says(deep_coach_runs, nli_app):
    from typer.testing import CliRunner

    (result, run_dir), _ = deep_coach_runs
    r = CliRunner().invoke(nli_app, ["rl", "eval", str(run_dir), "--episodes", "2", "--seed", "10000"])
    assert r.exit_code == 0, r.output
    scored = json.loads(r.stdout[r.stdout.index("{") :])
    assert scored["task"] == TASK
    for k in TEST_METRICS:
        assert scored[k] == pytest.approx(result[k], rel=1e-9, abs=1e-9), k


# ------------------------------------------------------------------------------------------------ SB3
@pytest.fixture(scope="module")
def sb3_runs(tmp_path_factory):
    """Each SB3 method twice with the same seed, in two folders."""
    runs = {}

    def get(method):
        if method not in runs:
            runs[method] = [_run(tmp_path_factory.mktemp(f"{method}_{i}"), method) for i in range(2)]
        return runs[method]

    return get


@pytest.mark.parametrize("method", ["sb3_ppo", "sb3_sac"])
def test_sb3_runs_are_seeded_and_repeat_exactly(sb3_runs, method):
    (a, dir_a), (b, dir_b) = sb3_runs(method)
    assert a["method"] == method and a["instructions_spoken"] == 0  # uncoached reference points
    assert {k: v for k, v in a.items() if k not in TIMING} == {k: v for k, v in b.items() if k not in TIMING}
    curves = [json.loads((d / "curve.json").read_text()) for d in (dir_a, dir_b)]
    no_clock = [[{k: v for k, v in p.items() if k != "sps"} for p in c] for c in curves]  # sps: wall clock
    assert no_clock[0] == no_clock[1]


@pytest.mark.parametrize("method", ["sb3_ppo", "sb3_sac"])
def test_sb3_run_is_finished_in_range_and_on_budget(sb3_runs, method):
    (result, run_dir), _ = sb3_runs(method)
    _check_finished_run(result, run_dir)


@pytest.mark.parametrize("method", ["sb3_ppo", "sb3_sac"])
def test_sb3_run_folder_without_an_agent_is_a_clear_error_for_nli_rl_eval(sb3_runs, method, nli_app):
    """The SB3 runs save no agent (run_one saves the harness's own torch agents only); `nli rl eval` must say
    so, not crash. Once SB3 agents are saved, they must load like the others."""
    from typer.testing import CliRunner

    (_, run_dir), _ = sb3_runs(method)
    r = CliRunner().invoke(nli_app, ["rl", "eval", str(run_dir), "--episodes", "1"])
    if _saved_agent(run_dir) is not None:
        assert r.exit_code == 0, r.output
        return
    assert r.exit_code == 2 and "not a run folder" in r.output and str(run_dir) in r.output, r.output


def test_sb3_unknown_algorithm_is_refused():
    from rl_eval.baselines.sb3 import train_sb3
    from rl_eval.envs import make_env

    with pytest.raises(ValueError, match="unknown SB3 algorithm 'sb3_a2c'"):
        train_sb3("sb3_a2c", make_env(TASK), 64, seed=0)


def test_the_smoke_preset_sizes_used_here_are_the_presets(tmp_path):
    """The sizes above are the smoke preset's: if the preset changes, this test says so (update _cfg)."""
    from rl_eval.config import preset

    smoke = preset("smoke")
    mine = _cfg(["deep_coach_oracle"])
    for k in ("total_timesteps", "eval_episodes", "lap_eval_episodes", "curve_episodes"):
        assert getattr(mine, k) == getattr(smoke, k), k
    assert (mine.ppo.num_steps, mine.ppo.num_minibatches, mine.ppo.update_epochs) == (
        smoke.ppo.num_steps,
        smoke.ppo.num_minibatches,
        smoke.ppo.update_epochs,
    )
    assert (mine.coach.channel, mine.coach.start_epoch) == (smoke.coach.channel, smoke.coach.start_epoch)
    assert replace(mine, methods=["sb3_ppo", "sb3_sac"]).methods == ["sb3_ppo", "sb3_sac"]  # the methods exist
