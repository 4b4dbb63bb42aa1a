"""Issue 23 (1): the agent's bounded action distribution (``action_dist = "tanh_gaussian"``) and the old one.

The tanh-squashed Gaussian's log-density equals torch.distributions' reference and integrates to 1 over the box;
its deterministic action lies inside the box; the coach's actions from the taxonomy's action table (brake = 1 and
throttle = 0 on the box edge included) get finite log-probabilities, so the paper's floored ratio and the BC term
work on voice-overridden steps; an agent folder from before the option loads as the Gaussian it was.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch.distributions import AffineTransform, Normal, TanhTransform, TransformedDistribution

from nli_taxonomy import load_taxonomy
from nli_taxonomy.instruction import ACTION_HIGH, ACTION_LOW, ActionOverride, command_for
from rl_eval.algos.agent import LOG_2, LOG_SQRT_2PI, Agent, AgentConfig
from rl_eval.algos.ppo import BCConfig, PPOConfig, ppo_ratio
from rl_eval.coach_step import CoachStep

LOW, HIGH = torch.tensor(ACTION_LOW, dtype=torch.float32), torch.tensor(ACTION_HIGH, dtype=torch.float32)


def _agent(dist="tanh_gaussian", obs_dim=4, seed=0, bias=None) -> Agent:
    torch.manual_seed(seed)
    agent = Agent(AgentConfig(obs_dim=obs_dim, action_dist=dist))
    if bias is not None:
        with torch.no_grad():
            agent.actor_mean[-1].bias.copy_(torch.tensor(bias))
    return agent


def _reference(agent: Agent, x: torch.Tensor) -> TransformedDistribution:
    """torch.distributions' squashed Gaussian: Normal(mean, std) -> tanh -> center + half * y, per component."""
    mean = agent.actor_mean(x)
    std = torch.exp(agent.actor_logstd).expand_as(mean)
    center, half = (HIGH + LOW) / 2, (HIGH - LOW) / 2
    return TransformedDistribution(Normal(mean, std), [TanhTransform(), AffineTransform(center, half)])


def test_log_prob_equals_the_transformed_distribution_reference():
    agent = _agent()
    x = torch.randn(64, 4)
    with torch.no_grad():
        u = agent.dist(x).sample() * 1.5  # also samples a little beyond the Gaussian's usual range
        action = agent.env_action(u)
        ref = _reference(agent, x).log_prob(action)
        ours = agent.log_prob_components(x, u)
    ok = torch.isfinite(ref)  # the reference's atanh loses precision near the edge; ours is computed from u
    assert ok.float().mean() > 0.9
    np.testing.assert_allclose(ours[ok].numpy(), ref[ok].numpy(), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(agent.log_prob(x, u).detach().numpy(), ours.sum(1).numpy(), rtol=1e-6)
    # the update's path (get_action_and_value) and the rollout's fast path give the same log-probabilities
    _, lp, _, _ = agent.get_action_and_value(x, u)
    np.testing.assert_allclose(lp.detach().numpy(), ours.sum(1).numpy(), rtol=1e-6)
    raw, lp_act, _ = agent.act(x[:1])
    assert torch.equal(lp_act, agent.log_prob(x[:1], raw).detach())  # ratio exactly 1 before the first update


def _torch_act(agent: Agent, x: torch.Tensor):
    """The rollout's fast path as it was before issue 23 (4), every operation a torch kernel."""
    with torch.inference_mode():
        mean = agent.actor_mean(x)
        logstd = agent.actor_logstd
        std = torch.exp(logstd)
        a = mean + std * torch.randn_like(mean)
        if agent.config.action_dist == "tanh_gaussian":
            normal = (a - mean).pow_(2).neg_().div_(2 * torch.exp(2 * logstd)).sub_(logstd).sub_(LOG_SQRT_2PI)
            corr = torch.rsub(a, LOG_2).sub_(F.softplus(a * -2.0)).mul_(2.0).add_(agent._log_half)
            logp = normal.sub_(corr).sum(1)
        else:
            logp = (-((a - mean) ** 2) / (2 * std**2) - logstd - LOG_SQRT_2PI).sum(1)
        return a, logp, agent.critic(x)


@pytest.mark.parametrize("dist", ["tanh_gaussian", "gaussian"])
def test_act_gives_the_bits_of_the_torch_formula(dist):
    """act()'s log-density arithmetic runs in numpy (fewer torch dispatches); its sample, log-prob and value are the
    all-torch formula's to the bit, over log-stds and means far from the start (softplus's linear branch included),
    and after the log-std moves (the cached copies follow it)."""
    rng = np.random.default_rng(0)
    for k in range(24):
        torch.manual_seed(k)
        agent = Agent(AgentConfig(obs_dim=6, action_dist=dist, init_logstd=float(rng.uniform(-3.0, 1.5))))
        scale = (0.1, 1.0, 10.0, 100.0)[k % 4]
        with torch.no_grad():
            agent.actor_mean[-1].bias.add_(torch.randn(3) * scale)
        for step in range(60):
            if step == 30:
                with torch.no_grad():
                    agent.actor_logstd.add_(0.25)
            x = torch.randn(1, 6) * scale
            torch.manual_seed(1000 * k + step)
            want = _torch_act(agent, x)
            torch.manual_seed(1000 * k + step)
            got = agent.act(x)
            for w, g in zip(want, got):
                assert w.dtype == g.dtype and w.shape == g.shape
                assert w.numpy().tobytes() == g.numpy().tobytes(), (dist, k, step, want, got)


def test_log_prob_is_a_density_on_the_box_and_stable_far_out():
    """Monte-Carlo-free check: the density of each component integrates to 1 over its range."""
    agent = _agent(obs_dim=1)
    x = torch.zeros(1, 1)
    for comp in range(3):
        grid = torch.linspace(float(LOW[comp]), float(HIGH[comp]), 200_001)[1:-1]
        a = torch.zeros(len(grid), 3) + agent.env_action(agent.actor_mean(x)).detach()
        a[:, comp] = grid
        with torch.no_grad():
            lp = agent.log_prob_components(x.expand(len(grid), 1), agent.raw_action(a))[:, comp]
        mass = float(torch.trapezoid(torch.exp(lp.double()), grid.double()))
        assert mass == pytest.approx(1.0, abs=2e-3), (comp, mass)
    # far in the tails the stable form stays finite where log(1 - tanh(u)^2) is log(0)
    u = torch.tensor([[30.0, -30.0, 40.0]])
    assert torch.isfinite(agent.log_prob_components(x, u)).all()
    assert not torch.isfinite(torch.log(1 - torch.tanh(u) ** 2)).all()


@pytest.mark.parametrize("bias", [[0.0, 0.5, 0.0], [50.0, -50.0, 50.0], [-50.0, 50.0, -50.0]])
def test_the_deterministic_action_is_inside_the_box(bias):
    agent = _agent(bias=bias)
    for obs in np.random.default_rng(0).normal(size=(20, 4)).astype(np.float32):
        for act in (agent.policy()(obs), agent.policy(deterministic=False, seed=3)(obs)):
            assert np.all(act >= ACTION_LOW - 1e-7) and np.all(act <= ACTION_HIGH + 1e-7), act
    # the old distribution: the deterministic action is the raw mean, outside the box when the mean is
    g = _agent("gaussian", bias=bias)
    mean = g.policy()(np.zeros(4, np.float32))
    assert np.allclose(mean, bias, atol=0.1)


@pytest.mark.parametrize("dist", ["tanh_gaussian", "gaussian"])
def test_the_mean_policy_is_the_average_of_the_samples_env_actions(dist):
    """mean_policy: deterministic, inside the box, and the average env action of the policy's samples (the env clips
    the Gaussian's); where tanh bends it throttles less and brakes more than tanh(mean), as the samples do."""
    agent = _agent(dist, bias=[0.3, 1.5, -1.2])
    with torch.no_grad():
        agent.actor_logstd.fill_(0.0)
    obs = np.zeros(4, np.float32)
    mean = agent.mean_policy()(obs)
    assert np.array_equal(mean, agent.mean_policy()(obs))
    assert np.all(mean >= ACTION_LOW) and np.all(mean <= ACTION_HIGH)
    torch.manual_seed(0)
    with torch.no_grad():
        u = agent.actor_mean(torch.as_tensor(obs)[None]) + torch.exp(agent.actor_logstd) * torch.randn(200_000, 3)
        env = agent.env_action(u) if dist == "tanh_gaussian" else torch.clamp(u, LOW, HIGH)
    np.testing.assert_allclose(mean, env.mean(0).numpy(), atol=0.006)  # 4 standard errors of the Monte Carlo mean
    if dist == "tanh_gaussian":
        mode = agent.policy()(obs)
        assert mean[1] < mode[1] - 0.05 and mean[2] > mode[2] + 0.05, (mean, mode)


def _taxonomy_overrides() -> list[tuple[str, ActionOverride]]:
    out = []
    for profile in (None, "racetrack"):
        tax = load_taxonomy(profile=profile)
        out += [(f"{profile}:{s}", command_for(tax, s)) for s in tax.action_ids()]
    return out


def test_the_coachs_actions_get_finite_log_probs_and_the_floored_ratio():
    """Every action override in the taxonomy (stop: brake 1, throttle 0; speed up to throttle 1) on a tanh agent."""
    overrides = _taxonomy_overrides()
    assert {"None:stop", "racetrack:turn_left", "None:speed_up"} <= {k for k, _ in overrides}
    agent = _agent()
    x = torch.randn(8, 4)
    with torch.no_grad():
        raw, old_lp, _ = agent.act(x)  # inference tensors: clone to change them
        raw = raw.clone()
        executed = agent.env_action(raw)
    # the agent's own actions near the edges too, so "speed up" reaches throttle 1 and "slow down" throttle 0
    executed[0], executed[1] = torch.tensor([0.0, 0.95, 0.0]), torch.tensor([0.0, 0.05, 0.9])
    raw[:2] = agent.raw_action(executed[:2])
    for name, cmd in overrides:
        a_h = torch.stack([torch.as_tensor(cmd.human_action(e.numpy()), dtype=torch.float32) for e in executed])
        assert torch.all(a_h >= LOW) and torch.all(a_h <= HIGH)
        u_h = agent.raw_action(a_h, raw, executed)
        lp = agent.log_prob(x, u_h).detach()
        assert torch.isfinite(lp).all(), (name, a_h, lp)
        # the components the coach left alone keep the agent's own raw sample exactly
        kept = a_h == executed
        assert torch.equal(u_h[kept], raw[kept]), name
        # and the env action of the pre-image is a_h (edges: within SQUASH_EPS of the half-range)
        np.testing.assert_allclose(agent.env_action(u_h).numpy(), a_h.numpy(), atol=1e-3)
        # the paper's ratio: pi(a_h) / max(pi_old(a_h), floor), finite and floored
        new = lp + 0.1
        r = ppo_ratio(new, lp, torch.ones(8), 0.05)
        assert torch.isfinite(r).all()
        np.testing.assert_allclose(
            r.numpy(), torch.exp(new - torch.clamp(lp, min=float(np.log(0.05)))).numpy(), rtol=1e-5
        )
    stop = dict(overrides)["None:stop"]
    a_h = torch.as_tensor(stop.human_action(executed[2].numpy()), dtype=torch.float32)
    assert a_h[1] == 0.0 and a_h[2] == 1.0  # both on the box edge: infinite pre-image without the clamp
    assert torch.isfinite(agent.raw_action(a_h.unsqueeze(0))).all()
    lp = agent.log_prob(x[2:3], agent.raw_action(a_h.unsqueeze(0), raw[2:3], executed[2:3])).detach()
    assert torch.isfinite(lp).all() and float(lp) < np.log(0.05)  # an unlikely a_h: the floor is what counts
    r = ppo_ratio(lp, lp, torch.ones(1), 0.05)
    assert float(r) == pytest.approx(float(torch.exp(lp)) / 0.05, rel=1e-5)


def test_the_ratio_floor_and_the_override_in_training_with_tanh():
    """Every step overridden with "stop" (brake = 1, throttle = 0: the box edge): finite log-probs, the floor
    applies (pi_old(a_h) tiny), and the BC term teaches the deterministic action to brake."""
    from test_rl_algos import toy_env

    from rl_eval.algos.callbacks import Callback
    from rl_eval.algos.ppo import train

    class Logs(Callback):
        def __init__(self):
            self.logs = []

        def on_update_end(self, log):
            self.logs.append(log)

    stop = ActionOverride(steer=None, throttle_delta=None, brake=1.0, duration_s=1.0)

    def info_at(t):
        return {
            CoachStep.KEY: CoachStep(
                overridden=True, human_action=stop.human_action(np.array([0.0, 0.5, 0.0])), commanded=stop.commanded
            )
        }

    brake = {}
    for coef in (0.0, 1.0):
        logs = Logs()
        cfg = PPOConfig(
            total_timesteps=1920,
            num_steps=64,
            num_minibatches=2,
            update_epochs=4,
            seed=0,
            bc=BCConfig(coef=coef),
            action_dist="tanh_gaussian",
        )
        agent = train(toy_env(info_at, reward=0.0, horizon=64), cfg, callback=logs)
        assert agent.config.action_dist == "tanh_gaussian"
        assert all(np.isfinite(e.policy_loss) and np.isfinite(e.override_logp_gain) for e in logs.logs)
        assert logs.logs[0].override_floor_frac == 1.0  # pi_old(a_h) below the floor at the start: it applies
        brake[coef] = agent.policy()(np.zeros(2, np.float32))
    assert brake[1.0][2] > 0.9 and brake[1.0][1] < 0.1  # cloned towards brake 1, throttle 0
    assert brake[0.0][2] < 0.3  # the paper's update alone: zero advantage, nothing learned (starts at 0.12)


def test_agent_folders_record_the_distribution_and_old_ones_load_as_gaussian(tmp_path):
    agent = _agent()
    agent.save_pretrained(tmp_path / "tanh")
    cfg = json.loads((tmp_path / "tanh" / "config.json").read_text())
    assert cfg["action_dist"] == "tanh_gaussian" and cfg["action_low"] == [-1.0, 0.0, 0.0]
    again = Agent.from_pretrained(tmp_path / "tanh")
    assert again.config == agent.config
    obs = np.ones(4, np.float32)
    np.testing.assert_array_equal(again.policy()(obs), agent.policy()(obs))
    # a folder written before issue 23: no action_dist key
    old = _agent("gaussian")
    old.save_pretrained(tmp_path / "old")
    raw = json.loads((tmp_path / "old" / "config.json").read_text())
    for k in ("action_dist", "action_low", "action_high"):
        raw.pop(k)
    (tmp_path / "old" / "config.json").write_text(json.dumps(raw))
    loaded = Agent.from_pretrained(tmp_path / "old")
    assert loaded.config.action_dist == "gaussian"
    np.testing.assert_array_equal(loaded.policy()(obs), old.policy()(obs))
    assert set(loaded.state_dict()) == set(agent.state_dict())  # no extra tensors: the weights file is unchanged


def test_configs_take_and_check_the_option():
    from rl_eval.config import ExperimentConfig

    # the default since issue 23 (rl_eval/README.md); an agent folder without the key is still a Gaussian one
    assert PPOConfig().action_dist == "tanh_gaussian" and AgentConfig(obs_dim=2).action_dist == "gaussian"
    with pytest.raises(ValueError, match="action_dist"):
        PPOConfig(action_dist="beta")
    with pytest.raises(ValueError, match="action_dist"):
        AgentConfig(obs_dim=2, action_dist="beta")
    cfg = (
        ExperimentConfig.from_dict({"ppo": {"action_dist": "tanh_gaussian"}})
        if hasattr(ExperimentConfig, "from_dict")
        else ExperimentConfig(ppo=PPOConfig(action_dist="tanh_gaussian"))
    )
    assert cfg.ppo.action_dist == "tanh_gaussian"


def test_runs_stored_before_the_option_were_gaussian_and_old_presets_pin_it():
    """A stored run's config.json without ppo.action_dist was made with the Gaussian: resuming compares it as such."""
    from rl_eval.config import load_config
    from rl_eval.experiment import with_new_defaults

    stored = load_config("paper").to_dict()
    del stored["ppo"]["action_dist"]
    assert with_new_defaults(stored)["ppo"]["action_dist"] == "gaussian"
    assert with_new_defaults({})["ppo"]["action_dist"] == "gaussian"
    from rl_eval.ablation import load_ablation

    for name in ("paper", "traffic", "full", "reference"):  # they reproduce earlier tables
        assert load_config(name).ppo.action_dist == "gaussian", name
    for name in ("traffic2", "ablation"):
        assert {arm.config.ppo.action_dist for arm in load_ablation(name).arms} == {"gaussian"}, name
    assert load_config("smoke").ppo.action_dist == "tanh_gaussian"
