"""The one override rule, the one instruction wrapper, the typed coach record, and saved agents."""

import numpy as np
import pytest

from nli_taxonomy.instruction import ACTION_HIGH, ACTION_LOW, ActionOverride, Instruction, VoiceReward, command_for
from nli_taxonomy.taxonomy import load_taxonomy
from rl_eval.coach_step import CoachStep
from rl_eval.commands import InstructionQueue, TimedInstruction
from rl_eval.envs import make_env
from rl_eval.wrappers import InstructionWrapper, OverrideTransition, save_override_log


def _ins(cmd, sub="turn_left", then=()) -> Instruction:
    return Instruction(text=sub, type="action", subtype=sub, confidence=1.0, command=cmd, labels=(sub,), then=then)


def test_one_rule_the_car_executes_the_clipped_human_action():
    """apply(clip(a)) == clip(human_action(a)) for every command of the taxonomy, on raw samples."""
    tax = load_taxonomy().for_environment("racetrack")
    rng = np.random.default_rng(0)
    raws = rng.normal([0.0, 0.5, 0.0], 0.8, size=(200, 3))
    for sid in tax.action_ids():
        cmd = command_for(tax, sid)
        for raw in raws:
            a_h = cmd.human_action(raw)
            np.testing.assert_allclose(
                cmd.apply(np.clip(raw, ACTION_LOW, ACTION_HIGH)), np.clip(a_h, ACTION_LOW, ACTION_HIGH)
            )
            for i, commanded in enumerate(
                (cmd.steer is not None, cmd.throttle_delta is not None or (cmd.brake or 0) > 0, cmd.brake is not None)
            ):
                if not commanded:
                    assert a_h[i] == raw[i], (sid, i)  # the agent's own raw sample: PPO needs it unclipped


def test_reset_drops_what_was_said_about_the_last_episode():
    q = InstructionQueue()
    dropped = []
    env = InstructionWrapper(make_env("full_lap"), q, on_expired=dropped.append)
    env.reset(seed=0)
    env.step(np.array([0.0, 0.5, 0.0]))
    late = TimedInstruction(_ins(VoiceReward(-30.0), "bad"))
    q.put(late)
    env.reset(seed=1)
    assert env.expired == 1 and dropped == [late] and late.applied_step is None
    info = env.step(np.array([0.0, 0.5, 0.0]))[4]
    assert CoachStep.of(info) == CoachStep(overridden=False, human_action=None, override_subtype=None, voice_rewards=())


def test_immediate_mode_adds_scaled_r_h_and_info_mode_only_reports_it():
    rewards = {}
    for mode in ("info", "immediate"):
        q = InstructionQueue()
        env = InstructionWrapper(make_env("full_lap"), q, reward_mode=mode, voice_scale=1 / 30)
        env.reset(seed=0)
        q.put(TimedInstruction(_ins(VoiceReward(30.0), "great")))
        _, r, _, _, info = env.step(np.array([0.0, 0.5, 0.0]))
        assert [e.reward for e in CoachStep.of(info).voice_rewards] == [30.0]
        rewards[mode] = r
    assert rewards["immediate"] - rewards["info"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="reward_mode"):
        InstructionWrapper(make_env("full_lap"), reward_mode="later")


def test_compound_runs_its_commands_in_order_each_for_its_t_d():
    q = InstructionQueue()
    env = InstructionWrapper(make_env("full_lap"), q)
    env.reset(seed=0)
    straight = ActionOverride(steer=0.0, throttle_delta=None, brake=None, duration_s=0.3)
    right = ActionOverride(steer=0.3, throttle_delta=None, brake=None, duration_s=0.2)
    q.put(TimedInstruction(_ins(straight, "go_straight", then=(right,))))
    steers = [CoachStep.of(env.step(np.array([-0.5, 0.5, 0.0]))[4]) for _ in range(7)]
    assert [None if s.human_action is None else round(float(s.human_action[0]), 2) for s in steers] == [
        0.0,
        0.0,
        0.0,
        0.3,
        0.3,
        None,
        None,
    ]
    assert env.overridden_steps == 5


def test_coach_record_is_typed():
    assert CoachStep.of({}) is CoachStep.NONE
    with pytest.raises(TypeError, match="CoachStep"):
        CoachStep.of({CoachStep.KEY: {"overridden": True}})


def test_override_log_round_trips_as_parquet(tmp_path):
    import pyarrow.parquet as pq

    q = InstructionQueue()
    env = InstructionWrapper(make_env("full_lap"), q, log_overrides=True)
    env.reset(seed=0)
    q.put(TimedInstruction(_ins(ActionOverride(steer=-0.3, throttle_delta=None, brake=None, duration_s=0.2))))
    for _ in range(4):
        env.step(np.array([0.1, 0.5, -0.4]))
    assert len(env.override_log) == 2 and all(isinstance(r, OverrideTransition) for r in env.override_log)
    rows = pq.read_table(save_override_log(env.override_log, tmp_path / "o.parquet")).to_pylist()
    assert [r["step"] for r in rows] == [0, 1]
    np.testing.assert_allclose(rows[0]["action"], [-0.3, 0.5, -0.4], rtol=1e-6)  # raw brake sample kept
    np.testing.assert_allclose(rows[0]["env_action"], [-0.3, 0.5, 0.0], rtol=1e-6)  # what the car did


def test_agent_saves_and_loads_as_a_directory(tmp_path):
    from rl_eval.algos.agent import Agent
    from rl_eval.algos.ppo import PPOConfig, train

    agent = train(
        make_env("lane_following"),
        PPOConfig(total_timesteps=128, num_steps=64, num_minibatches=2, update_epochs=1, seed=2),
    )
    d = agent.save_pretrained(tmp_path / "agent")
    assert sorted(p.name for p in d.iterdir()) == ["config.json", "model.safetensors"]
    again = Agent.from_pretrained(d)
    obs, _ = make_env("lane_following").reset(seed=4)
    np.testing.assert_array_equal(agent.policy()(obs), again.policy()(obs))
    (d / "config.json").write_text('{"obs_dim": 3}')
    with pytest.raises(ValueError, match="model.safetensors: does not fit"):
        Agent.from_pretrained(d)
    (d / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json"):
        Agent.from_pretrained(d)


def test_collisions_are_counted_once_per_episode_in_training_and_test():
    """Safety next to distance in every table (issue 15): collisions per 1,000 env steps."""
    import gymnasium as gym

    from rl_eval.metrics import EpisodeMetrics, summarize_episodes
    from rl_eval.wrappers import SafetyMonitor

    class Bumpy(gym.Env):  # crashes from its 3rd step on, episodes of 5 steps
        observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
        action_space = gym.spaces.Box(-1, 1, (3,), np.float32)

        def reset(self, seed=None, options=None):
            self.t = 0
            return np.zeros(1, np.float32), {}

        def step(self, a):
            self.t += 1
            return np.zeros(1, np.float32), 0.0, False, self.t >= 5, {"crashed": self.t >= 3}

    env = SafetyMonitor(Bumpy())
    for _ in range(4):
        env.reset()
        for _ in range(5):
            env.step(np.zeros(3))
    assert (env.collisions, env.steps, env.collisions_per_1k_steps) == (4, 20, 200.0)
    eps = [
        EpisodeMetrics(True, 100.0, 1.0, 0.1, 400, None),
        EpisodeMetrics(False, 50.0, 0.5, 0.2, 100, "collision", True),
    ]
    m = summarize_episodes(eps)
    assert m["collisions_per_1k_steps"] == 2.0 and m["collision_free_pct"] == 50.0
