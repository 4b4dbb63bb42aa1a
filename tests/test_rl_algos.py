"""PPO pieces (GAE, the paper's modified ratio), Dyna relabeling, determinism, the wrapper."""

import numpy as np
import pytest

import torch  # noqa: F401  (a hard dependency: a broken install fails here)

from nli_taxonomy.instruction import ActionOverride, Instruction, VoiceReward  # noqa: E402
from rl_eval.algos.dyna_ppo import DynaRewards, LinearRewardModel, RewardModelConfig  # noqa: E402
from rl_eval.algos.ppo import PPOConfig, compute_gae, ppo_ratio  # noqa: E402
from rl_eval.coach_step import CoachStep, VoiceRewardEvent  # noqa: E402
from rl_eval.commands import InstructionQueue, TimedInstruction  # noqa: E402


def test_gae_matches_hand_computation():
    r = np.array([1.0, 0.0, 2.0])
    v = np.array([0.5, 0.4, 0.3])
    dones = np.array([0.0, 0.0, 1.0])  # a new episode starts at t=2
    g, lam = 0.9, 0.8
    adv, ret = compute_gae(r, v, dones, next_value=0.7, next_done=0.0, gamma=g, gae_lambda=lam)
    d2 = 2.0 + g * 0.7 - 0.3
    d1 = 0.0 + 0 - 0.4  # episode ended after t=1: no bootstrap
    d0 = 1.0 + g * 0.4 - 0.5
    a1 = d1
    a0 = d0 + g * lam * a1
    np.testing.assert_allclose(adv, [a0, a1, d2])
    np.testing.assert_allclose(ret, adv + v)


def test_modified_ratio_floors_old_probability_only_on_overridden_steps():
    new = torch.log(torch.tensor([0.2, 0.2, 0.2, 0.5]))
    old = torch.log(torch.tensor([0.01, 0.01, 0.1, 0.5]))
    over = torch.tensor([0.0, 1.0, 1.0, 1.0])
    r = ppo_ratio(new, old, over, 0.05)
    np.testing.assert_allclose(r.numpy(), [0.2 / 0.01, 0.2 / 0.05, 0.2 / 0.1, 1.0], rtol=1e-5)


def test_ppo_config_rejects_bad_minibatching():
    with pytest.raises(ValueError, match="divisible"):
        PPOConfig(num_steps=100, num_minibatches=7)


def test_reward_model_recovers_beta_and_voice_tilts_it():
    rng = np.random.default_rng(0)
    m = LinearRewardModel(RewardModelConfig(ridge=1e-6))
    true = np.array([1.5, 1.0, 0.5])
    for _ in range(500):
        f = rng.uniform(0.05, 1, 3)
        m.observe(f, float(np.prod(f**true)), False)
    m.observe(np.ones(3), -50.0, True)  # terminal: not modelled
    np.testing.assert_allclose(m.fit(), true, atol=1e-4)
    feats = np.array([[0.9, 0.1, 0.9], [0.9, 0.2, 0.9], [0.9, 0.3, 0.9]])
    new = m.voice(feats[0], -30.0, feats, np.zeros(3, bool))
    assert new[0] == pytest.approx(-1.0)  # r_h scaled, at t-g
    assert m.beta[1] > true[1]  # scolded where the car was off-centre: deviation weighs more
    np.testing.assert_allclose(new[1:], [np.prod(f**m.beta) for f in feats[1:]])


def _rewards(info) -> list[tuple[float, int]]:
    """(r_h, g) of the voice rewards in a step's CoachStep record."""
    return [(e.reward, e.steps_back) for e in CoachStep.of(info).voice_rewards]


def _coach(overridden=False, human_action=None, voice=()) -> dict:
    """The ``info`` an InstructionWrapper would add."""
    return {
        CoachStep.KEY: CoachStep(
            overridden=overridden,
            human_action=human_action,
            voice_rewards=tuple(VoiceRewardEvent(r, g, None) for r, g in voice),
        )
    }


def _ins(cmd, sub="turn_left"):
    return Instruction(text=sub, type="action", subtype=sub, confidence=1.0, command=cmd, labels=(sub,))


def test_wrapper_applies_each_instruction_once_for_td_seconds():
    from rl_eval.envs import make_env
    from rl_eval.wrappers import InstructionWrapper

    ch = InstructionQueue()
    env = InstructionWrapper(make_env("full_lap"), ch, lat_s=0.5)
    env.reset(seed=0)
    env.step(np.array([0.1, 0.5, 0.0]))
    ti = TimedInstruction(_ins(ActionOverride(steer=-0.3, throttle_delta=None, brake=None, duration_s=0.5)))
    ch.put(ti)
    flags, execs = [], []
    for _ in range(8):
        _, _, _, _, info = env.step(np.array([0.1, 0.5, -0.4]))
        flags.append(CoachStep.of(info).overridden)
        execs.append(CoachStep.of(info).human_action)
    assert ti.applied_step == 1 and len(env.applied) == 1
    assert flags == [True] * 5 + [False] * 3  # 0.5 s at 10 Hz
    np.testing.assert_allclose(execs[0], [-0.3, 0.5, -0.4])  # uncommanded dims keep the raw sample
    ch.put(TimedInstruction(_ins(VoiceReward(30.0), "great")))
    _, _, _, _, info = env.step(np.zeros(3))
    assert _rewards(info) == [(30.0, 5)]  # g = lat * fps = 0.5 s * 10 Hz
    _, _, _, _, info = env.step(np.zeros(3))
    assert _rewards(info) == []


def test_wrapper_uses_measured_latency_when_stamped():
    """g = round((applied - speech_end) * fps) for live speech; the preset lat_s otherwise."""
    import time

    from rl_eval.envs import make_env
    from rl_eval.wrappers import InstructionWrapper

    ch = InstructionQueue()
    env = InstructionWrapper(make_env("full_lap"), ch, lat_s=0.5)
    env.reset(seed=0)
    for _ in range(12):
        env.step(np.zeros(3))
    ti = TimedInstruction(_ins(VoiceReward(30.0), "great"))
    ti.stamp("speech_end", time.monotonic() - 0.82)  # spoken 0.82 s before it lands: 8 steps at 10 Hz
    ch.put(ti)
    _, _, _, _, info = env.step(np.zeros(3))
    r_h, g = _rewards(info)[0]
    assert r_h == 30.0 and g == 8 == round((ti.stamps["applied"] - ti.stamps["speech_end"]) * 10)
    [event] = CoachStep.of(info).voice_rewards  # the measured latency travels with it, and the words
    assert event.latency_s == pytest.approx(ti.stamps["applied"] - ti.stamps["speech_end"]) and event.text == "great"
    ch.put(TimedInstruction(_ins(VoiceReward(30.0), "great")))  # no speech_end: the preset 0.5 s
    _, _, _, _, info = env.step(np.zeros(3))
    assert _rewards(info) == [(30.0, 5)] and CoachStep.of(info).voice_rewards[0].latency_s is None
    late = TimedInstruction(_ins(VoiceReward(-30.0), "bad"))
    late.stamp("speech_end", time.monotonic() - 60.0)  # never reaches before the episode start
    ch.put(late)
    _, _, _, _, info = env.step(np.zeros(3))
    assert _rewards(info) == [(-30.0, env.t - 1)]


def toy_env(info_at, reward: float, horizon: int):
    """A constant-observation env whose ``info`` at step t is ``info_at(t)`` (what a wrapper would add)."""
    import gymnasium as gym

    class Toy(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
        action_space = gym.spaces.Box(np.array([-1, 0, 0], np.float32), np.ones(3, np.float32))

        def reset(self, seed=None, options=None):
            self.t = 0
            return np.zeros(2, np.float32), {}

        def step(self, a):
            self.t += 1
            return np.zeros(2, np.float32), reward, False, self.t >= horizon, info_at(self.t)

    return Toy()


def test_relabeling_applies_r_h_g_steps_earlier():
    """A voice reward arriving at step t sets the reward of step t-g (Algorithm 1 lines 12-16)."""
    from rl_eval.algos.ppo import train

    env = toy_env(
        lambda t: {"reward_features": np.array([1.0, 1.0, 1.0]), **_coach(voice=[(-30.0, 3)] if t == 10 else [])},
        reward=1.0,
        horizon=16,
    )

    seen = {}

    class Spy(LinearRewardModel):
        def voice(self, fp, r_h, wf, wt):
            out = super().voice(fp, r_h, wf, wt)
            seen["len"] = len(wf)
            seen["first"] = out[0]
            return out

    rm = Spy(RewardModelConfig())
    import rl_eval.algos.ppo as ppo

    captured = {}
    orig = ppo.compute_gae

    def spy_gae(rewards, *a, **k):
        captured["r"] = rewards.copy()
        return orig(rewards, *a, **k)

    ppo.compute_gae = spy_gae
    try:
        train(
            env,
            PPOConfig(total_timesteps=16, num_steps=16, num_minibatches=2, update_epochs=1),
            rewards=DynaRewards(rm),
        )
    finally:
        ppo.compute_gae = orig
    # the voice reward arrived on the 10th step (index 9): it targets index 6, relabels 6..9
    assert seen["len"] == 4
    assert captured["r"][6] == pytest.approx(-1.0)
    assert captured["r"][5] == pytest.approx(1.0)


def test_same_seed_gives_identical_actions():
    from rl_eval.algos.ppo import train
    from rl_eval.envs import make_env

    acts = []
    for _ in range(2):
        env = make_env("lane_following")
        agent = train(env, PPOConfig(total_timesteps=256, num_steps=128, num_minibatches=2, update_epochs=1, seed=3))
        pol = agent.policy(deterministic=False, seed=5)
        obs, _ = make_env("lane_following").reset(seed=1)
        acts.append(np.stack([pol(obs) for _ in range(5)]))
    np.testing.assert_array_equal(acts[0], acts[1])


def test_override_bc_term_pulls_the_policy_to_the_coach_and_is_off_by_default():
    """PPOConfig.bc.coef (beyond the paper) imitates a_h; at 0 the paper's update is unchanged."""
    from rl_eval.algos.ppo import BCConfig, train

    def always_coached():  # every step overridden with a hard left; no reward signal at all
        return toy_env(lambda t: _coach(True, np.array([-0.8, 0.5, 0.0], np.float32)), reward=0.0, horizon=64)

    steer = {}
    for coef in (0.0, 1.0):
        cfg = PPOConfig(
            total_timesteps=1920, num_steps=64, num_minibatches=2, update_epochs=4, seed=0, bc=BCConfig(coef=coef)
        )
        steer[coef] = float(train(always_coached(), cfg).policy(deterministic=True)(np.zeros(2, np.float32))[0])
    assert steer[1.0] < -0.4  # cloned towards -0.8
    assert abs(steer[0.0]) < 0.2  # zero advantage: the paper's update has nothing to learn from
    with pytest.raises(ValueError, match=r"BCConfig\.coef: must be >= 0"):
        PPOConfig(bc=BCConfig(coef=-1.0))


def test_epoch_log_reports_how_ppo_treats_the_overrides():
    """RolloutLog.override_* say whether an update moved pi(a_h|s) towards the coach; None without overrides."""
    from rl_eval.algos.callbacks import Callback
    from rl_eval.algos.ppo import BCConfig, train

    class Logs(Callback):
        def __init__(self):
            self.logs = []

        def on_update_end(self, log):
            self.logs.append(log)

    def run(info_at, coef):
        logs = Logs()
        env = toy_env(info_at, reward=0.0, horizon=64)
        train(
            env,
            PPOConfig(
                total_timesteps=256, num_steps=64, num_minibatches=2, update_epochs=4, seed=0, bc=BCConfig(coef=coef)
            ),
            callback=logs,
        )
        return logs.logs

    coached = run(lambda t: _coach(True, np.array([-0.8, 0.5, 0.0], np.float32)), 1.0)
    assert all(e.overridden_frac == 1.0 and e.override_logp_gain > 0 for e in coached)
    assert all(0.0 <= e.override_floor_frac <= 1.0 and np.isfinite(e.override_advantage) for e in coached)
    plain = run(lambda t: {}, 0.0)
    assert all(e.override_advantage is None and e.override_logp_gain is None for e in plain)
