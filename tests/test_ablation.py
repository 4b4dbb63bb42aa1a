"""Issue 15's ablation: the file, its checks, the critic warm-up, and `nli rl compare --config <ablation>` end to end."""

import json

import numpy as np
import pytest
import torch

from conftest import nli_cli_app
from rl_eval.ablation import ablation_from_dict, is_ablation, load_ablation, ratio_ci
from rl_eval.config import preset

EARLIER_SEEDS = (
    set(range(0, 10))
    | set(range(100, 110))
    | set(range(200, 220))
    | set(range(300, 320))
    | set(range(400, 420))
    | set(range(500, 510))
)

TINY = {  # the smoke preset's sizes, oracle channel: seconds, not minutes
    "name": "tiny",
    "baseline": "dyna_ppo",
    "treatment": "dyna_ppo_nli_oracle",
    "target_ratio": 2.3,
    "tasks": ["full_lap"],
    "seeds": [1],
    "total_timesteps": 512,
    "eval_episodes": 1,
    "lap_eval_episodes": 1,
    "curve_episodes": 1,
    "save_video": False,
    "ppo": {"num_steps": 256, "num_minibatches": 4, "update_epochs": 2},
    "coach": {"channel": "oracle", "start_epoch": 0, "min_gap_s": 1.0},
    "arms": {
        "base": {"description": "as written", "methods": ["dyna_ppo", "dyna_ppo_nli_oracle"]},
        "warm": {
            "description": "critic first",
            "compare_to": "base",
            "methods": ["dyna_ppo_nli_oracle"],
            "ppo": {"critic_warmup_epochs": 1},
        },
    },
}


def _strict(text: str):
    def bad(c):
        raise ValueError(f"non-standard JSON constant {c}")

    return json.loads(text, parse_constant=bad)


def test_the_packaged_ablation_varies_one_factor_per_arm_on_fresh_seeds():
    ab = load_ablation("ablation")
    assert is_ablation("ablation") and not is_ablation("paper")
    assert (ab.baseline, ab.treatment, ab.target_ratio) == ("dyna_ppo", "dyna_ppo_nli_text", 2.3)
    arms = {a.name: a for a in ab.arms}
    assert set(arms) == {
        "paper",
        "critic_warmup",
        "td_short",
        "td_long",
        "rate_high",
        "rate_low",
        "front_view",
        "takeover",
    }
    assert arms["takeover"].config.ppo.takeover_cost == 2.0 and arms["takeover"].compare_to == "paper"
    paper = arms["paper"].config
    ref = preset("paper")
    assert (paper.total_timesteps, paper.coach, paper.ppo) == (ref.total_timesteps, ref.coach, ref.ppo)
    assert paper.methods == ["dyna_ppo", "dyna_ppo_nli_text"] and paper.tasks == ["full_lap"]
    assert not set(paper.seeds) & EARLIER_SEEDS and len(paper.seeds) == 10
    # each arm changes what it says and nothing else
    assert (
        arms["critic_warmup"].config.ppo.critic_warmup_epochs == 2 and arms["critic_warmup"].config.coach == paper.coach
    )
    assert (
        arms["td_short"].config.coach.steer_duration_s == 0.25 and arms["td_long"].config.coach.steer_duration_s == 1.0
    )
    assert arms["rate_high"].config.coach.min_gap_s == 2.0 and arms["rate_low"].config.coach.min_gap_s == 8.0
    for name in ("td_short", "td_long", "rate_high", "rate_low"):
        assert arms[name].config.ppo == paper.ppo and arms[name].compare_to == "paper"
    fv = arms["front_view"].config
    assert fv.observation == "front_view" and fv.ppo.encoder == "cnn" and arms["front_view"].compare_to == "front_view"
    assert set(fv.methods) == {"dyna_ppo", "dyna_ppo_nli_text"}
    with pytest.raises(ValueError, match="is an ablation"):
        preset("ablation")


def test_ablation_errors_name_the_arm_and_the_key():
    def bad(**change):
        d = json.loads(json.dumps(TINY))
        for k, v in change.items():
            arm, _, key = k.partition("__")
            if key:
                d["arms"][arm][key] = v
            else:
                d[arm] = v
        return ablation_from_dict(d, where="x.toml")

    with pytest.raises(ValueError, match=r"x.toml \[arms.warm\]: unknown key.*learning_rate"):
        bad(warm__learning_rate=1.0)
    with pytest.raises(ValueError, match=r"compare_to = 'nope' is not an arm"):
        bad(warm__compare_to="nope")
    with pytest.raises(ValueError, match=r"must include the treatment"):
        bad(warm__methods=["dyna_ppo"])
    with pytest.raises(ValueError, match=r"total_timesteps = 256 differs from its compare_to arm 'base'"):
        bad(warm__total_timesteps=256)
    with pytest.raises(ValueError, match=r"`description` must say"):
        bad(warm__description="")
    with pytest.raises(ValueError, match="unknown method"):
        bad(treatment="dqn")
    with pytest.raises(ValueError, match=r"\[arms.NAME\] tables"):
        bad(arms={})


def test_ratio_interval_is_a_seeded_bootstrap():
    a = ratio_ci([60.0, 70.0, 80.0, 75.0], [30.0, 35.0, 40.0, 20.0])
    assert a == ratio_ci([60.0, 70.0, 80.0, 75.0], [30.0, 35.0, 40.0, 20.0])
    r, lo, hi = a
    assert r == pytest.approx(285 / 125) and lo < r < hi
    assert np.isnan(ratio_ci([1.0], [0.0])[0]) and np.isnan(ratio_ci([], [1.0])[0])


def test_critic_warmup_freezes_the_actor_and_trains_the_critic():
    from rl_eval.algos.callbacks import Callback
    from rl_eval.algos.ppo import PPOConfig, train
    from rl_eval.envs import make_env

    snaps = []

    class Snapshots(Callback):  # the weights before each rollout
        def on_training_start(self, learner):
            self.agent = learner

        def on_rollout_start(self, epoch):
            snaps.append({k: v.clone() for k, v in self.agent.state_dict().items()})

    cfg = PPOConfig(
        total_timesteps=192, num_steps=64, num_minibatches=2, update_epochs=2, critic_warmup_epochs=2, seed=3
    )
    agent = train(make_env("lane_following"), cfg, callback=Snapshots())
    final = agent.state_dict()
    actor = [k for k in final if k.startswith("actor")]
    critic = [k for k in final if k.startswith("critic")]
    assert actor and critic
    for k in actor:  # rollouts 0 and 1 train only the critic
        assert torch.equal(snaps[0][k], snaps[1][k]) and torch.equal(snaps[1][k], snaps[2][k]), k
    assert any(not torch.equal(snaps[0][k], snaps[1][k]) for k in critic)
    assert any(not torch.equal(snaps[2][k], final[k]) for k in actor)  # then the policy learns
    with pytest.raises(ValueError, match="critic_warmup_epochs must be >= 0"):
        PPOConfig(critic_warmup_epochs=-1)


def test_cli_runs_an_ablation_and_reports_each_arm(tmp_path):
    from typer.testing import CliRunner

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(_toml(TINY))
    out = tmp_path / "out"
    app = nli_cli_app()
    r = CliRunner().invoke(app, ["rl", "compare", "--config", str(cfg), "--out", str(out), "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "3 runs finished in 2 arms" in r.output
    for arm, methods in (("base", ["dyna_ppo", "dyna_ppo_nli_oracle"]), ("warm", ["dyna_ppo_nli_oracle"])):
        for m in methods:
            assert (out / arm / "full_lap" / m / "seed1" / "result.json").is_file()
        assert (out / arm / "REPORT.md").is_file()
    warm_cfg = json.loads((out / "warm" / "full_lap" / "dyna_ppo_nli_oracle" / "seed1" / "config.json").read_text())
    assert warm_cfg["experiment"]["ppo"]["critic_warmup_epochs"] == 1
    s = _strict((out / "ablation_summary.json").read_text())
    assert set(s["arms"]) == {"base", "warm"} and s["arms"]["warm"]["compare_to"] == "base"
    assert s["arms"]["warm"]["baseline_seeds"] == [1] and s["arms"]["warm"]["treatment_seeds"] == [1]
    base_lap = _strict((out / "base" / "full_lap" / "dyna_ppo" / "seed1" / "result.json").read_text())[
        "lap_completion_pct"
    ]
    assert s["arms"]["warm"]["baseline_lap_pct"]["mean"] == pytest.approx(base_lap)
    md = (out / "REPORT.md").read_text()
    assert "| base |" in md and "| warm | ppo.critic_warmup_epochs = 1 |" in md and "(base)" in md
    assert json.loads((out / "ablation.json").read_text())["source"]["treatment"] == "dyna_ppo_nli_oracle"
    before = (out / "REPORT.md").read_text()
    (out / "REPORT.md").unlink()
    r = CliRunner().invoke(app, ["rl", "report", str(out)])  # rewrites the ablation's report from its folder
    assert r.exit_code == 0, r.output
    assert (out / "REPORT.md").read_text().split("Which factor")[1] == before.split("Which factor")[1]
    # rerun: every run is reused; a changed arm is refused, naming the run
    stamp = {p: p.stat().st_mtime_ns for p in out.rglob("result.json")}
    r = CliRunner().invoke(app, ["rl", "compare", "--config", str(cfg), "--out", str(out), "--workers", "1"])
    assert r.exit_code == 0 and {p: p.stat().st_mtime_ns for p in out.rglob("result.json")} == stamp
    changed = json.loads(json.dumps(TINY))
    changed["arms"]["warm"]["ppo"]["critic_warmup_epochs"] = 2
    cfg.write_text(_toml(changed))
    r = CliRunner().invoke(app, ["rl", "compare", "--config", str(cfg), "--out", str(out), "--workers", "1"])
    assert r.exit_code == 2 and "critic_warmup_epochs: 1 -> 2" in r.output
    r = CliRunner().invoke(app, ["rl", "compare", "--config", str(cfg), "--out", str(out), "--methods", "ppo"])
    assert r.exit_code == 2 and "--methods: not with an ablation" in r.output


def _toml(d: dict, prefix: str = "") -> str:
    """A minimal TOML writer for the test's nested dict (tables after scalars)."""
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    out = ([f"[{prefix[:-1]}]"] if prefix and lines else []) + lines
    for k, v in tables:
        out.append(_toml(v, f"{prefix}{k}."))
    return "\n".join(out) + "\n"


class _ScriptedCoachEnv:
    """A 2-d env whose 'coach' overrides at fixed steps of each 12-step episode (the takeover cost's unit test)."""

    import gymnasium as _gym

    observation_space = _gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
    action_space = _gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
    OVERRIDDEN = {3, 4, 5, 9}

    def reset(self, seed=None, options=None):
        self.t = 0
        return np.zeros(2, dtype=np.float32), {}

    def step(self, action):
        from rl_eval.coach_step import CoachStep

        over = self.t in self.OVERRIDDEN
        coach = (
            CoachStep(
                overridden=True,
                human_action=np.array([0.0, 0.2, 0.0]),
                override_subtype="slow_down",
                commanded=(False, True, True),
            )
            if over
            else CoachStep()
        )
        self.t += 1
        return np.full(2, self.t / 12, dtype=np.float32), 1.0, False, self.t >= 12, {"coach": coach}


def test_takeover_cost_charges_the_step_before_each_override(monkeypatch):
    from rl_eval.algos import ppo

    seen = []
    real = ppo.compute_gae

    def spy(rewards, *a, **k):
        seen.append(np.array(rewards))
        return real(rewards, *a, **k)

    monkeypatch.setattr(ppo, "compute_gae", spy)
    cfg = dict(total_timesteps=24, num_steps=24, num_minibatches=2, update_epochs=1, seed=0)
    ppo.train(_ScriptedCoachEnv(), ppo.PPOConfig(**cfg))
    ppo.train(_ScriptedCoachEnv(), ppo.PPOConfig(**cfg, takeover_cost=2.0))
    plain, charged = seen
    diff = plain - charged  # two 12-step episodes: overrides begin at steps 3 and 9 of each
    assert np.flatnonzero(diff).tolist() == [2, 8, 14, 20] and np.allclose(diff[[2, 8, 14, 20]], 2.0)
    with pytest.raises(ValueError, match="takeover_cost must be >= 0"):
        ppo.PPOConfig(takeover_cost=-1.0)
    # only the named instructions' takeovers cost (the scripted coach says "slow_down")
    ppo.train(_ScriptedCoachEnv(), ppo.PPOConfig(**cfg, takeover_cost=2.0, takeover_subtypes=("stop",)))
    ppo.train(_ScriptedCoachEnv(), ppo.PPOConfig(**cfg, takeover_cost=2.0, takeover_subtypes=("stop", "slow_down")))
    assert np.array_equal(seen[2], plain) and np.array_equal(seen[3], charged)


def test_takeover_subtypes_must_be_taxonomy_actions():
    from dataclasses import replace

    from rl_eval.config import ExperimentConfig

    p = preset("smoke")
    ok = ExperimentConfig.from_dict(
        {**p.to_dict(), "ppo": {**p.ppo.to_dict(), "takeover_subtypes": ["stop", "slow_down"]}}
    )
    assert ok.ppo.takeover_subtypes == ("stop", "slow_down")
    with pytest.raises(ValueError, match=r"takeover_subtypes \['brake'\] are not action subtypes"):
        replace(p, ppo=replace(p.ppo, takeover_subtypes=("brake",)))


def test_an_avoidance_ablation_reports_safety_next_to_the_gain(tmp_path):
    from rl_eval.ablation import run_ablation, write_ablation_report

    d = json.loads(json.dumps(TINY))
    d["tasks"] = ["avoidance"]
    d["seeds"] = [1, 2]
    d["total_timesteps"] = 256
    d["arms"]["warm"] = {
        "description": "takeover cost",
        "compare_to": "base",
        "methods": ["dyna_ppo_nli_oracle"],
        "ppo": {"takeover_cost": 2.0},
    }
    ab = ablation_from_dict(d, where="tiny")
    run_ablation(ab, tmp_path, workers=1, progress=False)
    md = write_ablation_report(ab, tmp_path).read_text()
    s = _strict((tmp_path / "ablation_summary.json").read_text())
    row = s["arms"]["warm"]
    assert isinstance(row["as_safe"], bool) and row["treatment_collision_free_pct"]["n"] == 2
    assert "| arm | DynaPPO+NLI (oracle) collision-free % |" in md and "faster and as safe" in md
    assert ("at least as collision-free" in md) or ("less collision-free" in md)
