"""Issue 15: a coach that speaks about traffic by time to collision, and BC on what the coach commanded."""

import numpy as np
import pytest
import torch

from nli_taxonomy.instruction import ActionOverride
from rl_eval.coach import CoachConfig, SimulatedCoach
from rl_eval.commands import InstructionQueue
from rl_eval.envs import make_env


def _coach_at(gap, closing, speed=6.0, **cfg):
    """The anticipating coach's intent with the car ahead at ``gap`` m, closing at ``closing`` m/s."""
    env = make_env("avoidance").unwrapped
    env.reset(seed=0)
    env.lead_vehicle = lambda: (gap, closing)
    coach = SimulatedCoach(CoachConfig(channel="oracle", **{"traffic": "anticipate", **cfg}), InstructionQueue())
    info = {"speed": speed, "lateral_m": 0.0, "heading_error_rad": 0.0, "reward_features": np.ones(3)}
    return coach, env, info


@pytest.mark.parametrize("gap, closing, want", [
    (12.0, 10.0, "stop"),       # 1.2 s to collision
    (20.0, 7.0, "slow_down"),   # 2.9 s
    (20.0, 2.0, None),          # 10 s: nothing to say about traffic
    (4.5, 0.0, "stop"),         # too close, whatever the speeds
])
def test_anticipating_coach_judges_time_to_collision(gap, closing, want):
    coach, env, info = _coach_at(gap, closing)
    got = coach.intent(env, info, np.array([0.0, 0.6, 0.0]))
    assert (got if got in ("stop", "slow_down") else None) == want


def test_a_near_miss_earns_a_reproach_once_the_gap_reopens():
    coach, env, info = _coach_at(3.0, -1.0, speed=0.5)  # too slow to stop for; the gap is a near miss
    assert coach.intent(env, info, np.zeros(3)) != "bad"
    env.lead_vehicle = lambda: (9.0, -1.0)
    assert coach.intent(env, info, np.zeros(3)) == "bad"
    assert coach.intent(env, info, np.zeros(3)) != "bad"  # said once


def test_the_gap_coach_is_the_default_and_unchanged():
    coach, env, info = _coach_at(12.0, 10.0, traffic="gap")
    assert coach.intent(env, info, np.array([0.0, 0.6, 0.0])) != "stop"  # 12 m is not under 6 m


def test_commanded_components_and_masked_bc():
    """'slow down' commands the throttle only: the masked BC term has no gradient on steering or brake."""
    from rl_eval.algos.agent import Agent, AgentConfig
    from rl_eval.algos.ppo import PPOConfig, bc_log_likelihood

    slow = ActionOverride(steer=None, throttle_delta=-0.15, brake=None, duration_s=1.0)
    stop = ActionOverride(steer=None, throttle_delta=None, brake=1.0, duration_s=1.0)
    assert slow.commanded == (False, True, False) and stop.commanded == (False, True, True)
    agent = Agent(AgentConfig(obs_dim=2))
    obs, act = torch.zeros(4, 2), torch.tensor([[0.7, 0.3, 0.0]] * 4)
    over, cmd, adv = torch.ones(4), torch.tensor([[0.0, 1.0, 0.0]] * 4), torch.tensor([2.0, 0.0, -2.0, 0.0])
    for comps in ("all", "commanded"):
        agent.zero_grad()
        _, lp, _, _ = agent.get_action_and_value(obs, act)
        bc_log_likelihood(agent, obs, act, lp, over, cmd, adv, PPOConfig(bc_components=comps)).backward()
        g = agent.actor_logstd.grad[0]
        assert (g[0] != 0) == (comps == "all") and g[1] != 0
    # advantage weighting: the step that did best counts most
    _, lp, _, _ = agent.get_action_and_value(obs, act)
    per = torch.tensor([1.0, 0.0, 0.0, 0.0])
    w = bc_log_likelihood(agent, obs, act, per, over, cmd, adv, PPOConfig(bc_weighting="advantage", bc_temperature=1.0))
    assert float(w) == pytest.approx(np.exp(2) / (np.exp(2) + 1 + np.exp(-2) + 1))
    with pytest.raises(ValueError, match="bc_components"):
        PPOConfig(bc_components="some")


def test_the_wrapper_reports_what_the_command_set():
    from nli_taxonomy.instruction import Instruction
    from rl_eval.coach_step import CoachStep
    from rl_eval.commands import TimedInstruction
    from rl_eval.wrappers import InstructionWrapper

    q = InstructionQueue()
    env = InstructionWrapper(make_env("full_lap"), q)
    env.reset(seed=0)
    slow = ActionOverride(steer=None, throttle_delta=-0.15, brake=None, duration_s=1.0)
    q.put(TimedInstruction(Instruction("slow down", "action", "slow_down", 1.0, slow, ("slow_down",))))
    assert CoachStep.of(env.step(np.array([0.2, 0.6, 0.0]))[4]).commanded == (False, True, False)
