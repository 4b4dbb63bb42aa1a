"""The tasks: gymnasium compliance, the numpy observation, the paper's reward, the action map."""

import math

import gymnasium as gym
import numpy as np
import highway_env  # noqa: F401  (a core dependency: a broken install fails, never skips)
import pytest

from rl_eval.actions import ActionMap  # noqa: E402
from rl_eval.envs import ENV_IDS, make_env  # noqa: E402
from rl_eval.reward import (  # noqa: E402
    RewardFunction,
    RewardParams,
    deviation_factor,
    orientation_factor,
    speed_factor,
    terminal_reward,
)


@pytest.mark.parametrize("env_id", sorted(ENV_IDS.values()))
def test_check_env_passes_on_every_registered_task(env_id):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)


def test_numpy_observation_equals_highway_env_kinematics_on_the_same_state():
    from highway_env.envs.common.observation import KinematicObservation

    from rl_eval.envs.observation import KINEMATIC_FEATURES, kinematics_features

    env = make_env("avoidance")
    env.reset(seed=3)
    ref = KinematicObservation(env, features=list(KINEMATIC_FEATURES), vehicles_count=3)
    rng = np.random.default_rng(0)
    saw_others = False
    for _ in range(60):
        env.step(np.array([rng.uniform(-0.2, 0.2), 0.6, 0.0]))
        ours = kinematics_features(env, KINEMATIC_FEATURES, 3, features_range=None)
        theirs = ref.observe()
        np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-6)
        saw_others |= bool(theirs[1, 0] > 0)
        if env.vehicle.crashed or not env.vehicle.on_road:
            break
    assert saw_others, "the check must cover a state with another vehicle in view"


def test_reward_factors_at_the_papers_points():
    p = RewardParams()
    assert speed_factor(0.0, p) == 0.0
    assert speed_factor(p.s_min_mps / 2, p) == pytest.approx(0.5)
    assert speed_factor(p.s_min_mps, p) == 1.0
    assert speed_factor(p.s_target_mps, p) == 1.0
    assert speed_factor((p.s_target_mps + p.s_max_mps) / 2, p) == pytest.approx(0.5)
    assert speed_factor(p.s_max_mps, p) == pytest.approx(0.0)
    assert deviation_factor(0.0, p) == 1.0
    assert deviation_factor(p.d_max_m / 2, p) == pytest.approx(0.5)
    assert deviation_factor(p.d_max_m, p) == 0.0
    assert deviation_factor(2 * p.d_max_m, p) == 0.0
    assert orientation_factor(math.radians(10), p) == pytest.approx(0.5)
    assert orientation_factor(math.radians(20), p) == pytest.approx(0.0)
    assert orientation_factor(math.radians(-40), p) == 0.0
    assert terminal_reward("offroad", p) == -50
    assert terminal_reward("collision", p) == -100
    assert terminal_reward("stopped", p) == 0
    r, f = RewardFunction(p)(p.s_target_mps, 0.0, 0.0)
    assert r == pytest.approx(1.0) and list(f) == [1.0, 1.0, 1.0]
    r, _ = RewardFunction(p)(p.s_target_mps, p.d_max_m / 2, math.radians(10))
    assert r == pytest.approx(0.25)  # the product of the factors (beta = 1, 1, 1)
    assert RewardFunction(p)(0.0, 0.0, 0.0)[0] == 0.0  # standing still earns nothing
    r, _ = RewardFunction(p)(p.s_target_mps, 0.0, 0.0, terminal="collision")
    assert r == -100


def test_reward_params_reject_impossible_speeds():
    with pytest.raises(ValueError, match="s_min < s_target < s_max"):
        RewardParams(s_min_mps=5, s_target_mps=4, s_max_mps=8)


def test_action_map_throttle_brake_and_steer():
    m = ActionMap()
    acc, steer = m.controls(np.array([0.3, 0.6, 0.0]), 6.0)
    assert acc == pytest.approx(0.0)  # steady state at the target speed
    assert steer == pytest.approx(0.3 * math.radians(70))
    acc_b, _ = m.controls(np.array([0.0, 0.0, 1.0]), 5.0)
    assert acc_b == pytest.approx(-6.0 - 0.4 * 5.0)
    acc_c, steer_c = m.controls(np.array([-3.0, 2.0, -1.0]), 0.0)  # clipped to the box
    assert acc_c == pytest.approx(4.0) and steer_c == pytest.approx(-math.radians(70))


def test_offroad_terminates_with_the_papers_penalty():
    env = make_env("full_lap")
    env.reset(seed=0)
    for _ in range(300):
        _, r, term, trunc, info = env.step(np.array([1.0, 0.8, 0.0]))
        if term:
            break
    assert term and info["terminal"] == "offroad" and r == -50


def test_standing_still_terminates_with_zero():
    env = make_env("lane_following", start_speed_mps=0.0)
    env.reset(seed=0)
    for i in range(100):  # noqa: B007  i is read after the loop
        _, r, term, _, info = env.step(np.array([0.0, 0.0, 1.0]))
        if term:
            break
    assert info["terminal"] == "stopped" and r == 0.0
    assert i + 1 == int(env.task.reward.stopped_timeout_s * env.task.policy_hz)


def test_same_seed_same_episode():
    a, b = make_env("avoidance"), make_env("avoidance")
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    np.testing.assert_array_equal(oa, ob)
    for _ in range(20):
        act = np.array([0.05, 0.6, 0.0])
        np.testing.assert_array_equal(a.step(act)[0], b.step(act)[0])


def test_front_view_image_and_the_residual_cnn_agent_train():
    import torch

    from rl_eval.algos.callbacks import Callback
    from rl_eval.algos.ppo import PPOConfig, train  # the agent comes from train(): no dependence on how it is built

    env = make_env("lane_following", observation="front_view")
    obs, _ = env.reset(seed=0)
    assert obs.shape == (3 * 80 * 160 + 1,) and env.observation_space.contains(obs)
    img = obs[:-1].reshape(3, 80, 160)
    assert img.std() > 0.01  # lane markings and road, not a blank frame
    assert obs[-1] == pytest.approx(env.unwrapped.task.start_speed_mps / env.unwrapped.task.reward.s_max_mps)
    # it really trains: one rollout of 64 steps is logged with finite losses, and the update moves the CNN's
    # convolutions (the weights are read at the start of the rollout and compared with the returned agent)
    logs, start, acted = [], {}, {}

    class Hooks(Callback):
        def on_training_start(self, agent):
            self.agent = agent

        def on_rollout_start(self, epoch):
            if epoch == 0:
                start.update({k: v.detach().clone() for k, v in self.agent.state_dict().items()})
                with torch.no_grad():
                    acted["a"], _, acted["v"] = self.agent.act(torch.as_tensor(obs).unsqueeze(0))

        def on_update_end(self, log):
            logs.append(log)

    trained = train(
        env,
        PPOConfig(total_timesteps=64, num_steps=64, num_minibatches=2, update_epochs=1, encoder="cnn", hidden_size=16),
        callback=Hooks(),
    )
    a, v = acted["a"], acted["v"]
    assert a.shape == (1, 3) and v.shape == (1, 1)
    assert [entry.global_step for entry in logs] == [64]
    assert all(math.isfinite(x) for x in (logs[0].value_loss, logs[0].policy_loss, logs[0].entropy))
    convs = [f"{name}.weight" for name, m in trained.named_modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs, "encoder='cnn' gave an agent without a convolution"
    after = trained.state_dict()
    assert set(after) == set(start)
    assert [k for k in convs if not torch.equal(after[k], start[k])], "the PPO update left every convolution as it was"
