"""Issue 15: a coach that speaks about traffic by time to collision, and BC on what the coach commanded."""

import numpy as np
import pytest
import torch

from nli_taxonomy.instruction import ActionOverride
from rl_eval.coach import CoachConfig, SimulatedCoach
from rl_eval.commands import InstructionQueue
from rl_eval.envs import make_env


def _says(coach, env, info):
    """What the coach says now: it observes the env, then decides (the two calls tick makes when it is free)."""
    coach.observe(env, info)
    return coach.decide(env, info).intent


def _coach_at(gap, closing, speed=6.0, **cfg):
    """The anticipating coach's intent with the car ahead at ``gap`` m, closing at ``closing`` m/s."""
    env = make_env("avoidance").unwrapped
    env.reset(seed=0)
    env.lead_vehicle = lambda: (gap, closing)
    coach = SimulatedCoach(CoachConfig(channel="oracle", **{"traffic": "anticipate", **cfg}), InstructionQueue())
    info = {"speed": speed, "lateral_m": 0.0, "heading_error_rad": 0.0, "reward_features": np.ones(3)}
    return coach, env, info


@pytest.mark.parametrize(
    "gap, closing, want",
    [
        (12.0, 10.0, "stop"),  # 1.2 s to collision
        (20.0, 7.0, "slow_down"),  # 2.9 s
        (20.0, 2.0, None),  # 10 s: nothing to say about traffic
        (4.5, 0.0, "stop"),  # too close, whatever the speeds
    ],
)
def test_anticipating_coach_judges_time_to_collision(gap, closing, want):
    coach, env, info = _coach_at(gap, closing)
    got = _says(coach, env, info)
    assert (got if got in ("stop", "slow_down") else None) == want


def test_a_near_miss_earns_a_reproach_once_the_gap_reopens():
    coach, env, info = _coach_at(3.0, -1.0, speed=0.5)  # too slow to stop for; the gap is a near miss
    assert _says(coach, env, info) != "bad"
    env.lead_vehicle = lambda: (9.0, -1.0)
    assert _says(coach, env, info) == "bad"
    assert _says(coach, env, info) != "bad"  # said once


def test_the_gap_coach_is_the_default_and_unchanged():
    coach, env, info = _coach_at(12.0, 10.0, traffic="gap")
    assert _says(coach, env, info) != "stop"  # 12 m is not under 6 m


def test_commanded_components_and_masked_bc():
    """'slow down' commands the throttle only: the masked BC term has no gradient on steering or brake."""
    from rl_eval.algos.agent import Agent, AgentConfig
    from rl_eval.algos.ppo import BCConfig, PPOConfig, bc_log_likelihood

    slow = ActionOverride(steer=None, throttle_delta=-0.15, brake=None, duration_s=1.0)
    stop = ActionOverride(steer=None, throttle_delta=None, brake=1.0, duration_s=1.0)
    assert slow.commanded == (False, True, False) and stop.commanded == (False, True, True)
    agent = Agent(AgentConfig(obs_dim=2))
    obs, act = torch.zeros(4, 2), torch.tensor([[0.7, 0.3, 0.0]] * 4)
    over, cmd, adv = torch.ones(4), torch.tensor([[0.0, 1.0, 0.0]] * 4), torch.tensor([2.0, 0.0, -2.0, 0.0])
    for comps in ("all", "commanded"):
        agent.zero_grad()
        _, lp, _, _ = agent.get_action_and_value(obs, act)
        bc_log_likelihood(agent, obs, act, lp, over, cmd, adv, PPOConfig(bc=BCConfig(components=comps))).backward()
        g = agent.actor_logstd.grad[0]
        assert (g[0] != 0) == (comps == "all") and g[1] != 0
    # advantage weighting: the step that did best counts most
    _, lp, _, _ = agent.get_action_and_value(obs, act)
    per = torch.tensor([1.0, 0.0, 0.0, 0.0])
    aw = PPOConfig(bc=BCConfig(weighting="advantage", temperature=1.0))
    w = bc_log_likelihood(agent, obs, act, per, over, cmd, adv, aw)
    assert float(w) == pytest.approx(np.exp(2) / (np.exp(2) + 1 + np.exp(-2) + 1))
    with pytest.raises(ValueError, match=r"BCConfig\.components"):
        BCConfig(components="some")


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


# ------------------------------------------------------------------------------------------------
# Lane changes to pass a slower car (CoachConfig.pass_lane_change)
# ------------------------------------------------------------------------------------------------
def _keeper(env, info, offset=None):
    """Lane keeping with the bend's feed-forward, at cruise throttle (no speed control of its own)."""
    lat = info["lateral_m"] if offset is None else offset
    kappa = float(env.road_ahead((4.0,))[0]) / 4.0
    ff = np.arctan(env.vehicle.LENGTH * kappa) / env.task.actions.steer_max_rad
    steer = ff - 0.35 * np.clip(lat, -2.5, 2.5) - 1.2 * info["heading_error_rad"]
    return np.array([np.clip(steer, -1, 1), 0.6, 0.0], dtype=np.float32)


def _lane_offset(env, lane):
    a, b, _ = env.vehicle.lane_index
    return env.road.network.graph[a][b][lane].local_coordinates(env.vehicle.position)[1]


class _Follower:
    """Lane keeping that completes the lane change it was steered into: when an override ends, it keeps the
    lane the car will be well inside 2 s later (the nearest-lane keeper would steer back)."""

    def __init__(self):
        self.lane, self.was_over = None, False

    def __call__(self, env, info):
        from rl_eval.coach_step import CoachStep

        if self.lane is None:
            self.lane = env.vehicle.lane_index[2]
        over = bool(info.get(CoachStep.KEY) and info[CoachStep.KEY].overridden)
        if self.was_over and not over:
            drift = env.vehicle.speed * np.sin(info["heading_error_rad"]) * 2.0
            ahead = [abs(_lane_offset(env, j) + drift) for j in (0, 1)]
            if min(ahead) < 1.5:
                self.lane = int(np.argmin(ahead))
        self.was_over = over
        return _keeper(env, info, offset=_lane_offset(env, self.lane))


def _scene(ego_lane, lead_gap=15.0, lead_speed=4.0, ego_speed=6.0, others=(), edge=("a", "b"), s=5.0):
    """The avoidance env with only the cars given: the ego ``s`` m into ``edge`` (the start straight) in
    ``ego_lane``, a car ``lead_gap`` m ahead of it in its lane, and ``others`` as (lane, metres ahead, speed)."""
    from rl_eval.envs.racetrack import TrackIDMVehicle

    env = make_env("avoidance", other_vehicles=0).unwrapped
    env.reset(seed=0)
    ego = env.vehicle
    lane = env.road.network.get_lane((*edge, ego_lane))
    ego.position, ego.heading, ego.speed = lane.position(s, 0.0), lane.heading_at(s), ego_speed
    ego.lane_index, ego.lane = (*edge, ego_lane), lane
    cars = ([(ego_lane, lead_gap, lead_speed)] if lead_gap is not None else []) + list(others)
    for k, ahead, speed in cars:
        v = TrackIDMVehicle.make_on_lane(env.road, (*edge, k), longitudinal=s + ahead, speed=speed)
        v.target_speed = speed
        env.road.vehicles.append(v)
    env.track.reset()
    _, _, _, _, info = env.step(np.array([0.0, 0.6, 0.0]))  # settle the pose and the lane lookups
    return env, info


def _passing_coach(**cfg):
    kw = {"channel": "oracle", "traffic": "anticipate", "pass_lane_change": True, "silence_prob": 0.0, **cfg}
    return SimulatedCoach(CoachConfig(**kw), InstructionQueue())


def test_the_turn_toward_the_other_lane_leads_there():
    """The side is measured, not assumed: the taxonomy's steer for the coach's word for that side moves the car over."""
    from rl_eval.envs.traffic import adjacent_lanes

    coach = _passing_coach()
    for lane in (0, 1):
        env, info = _scene(lane, lead_gap=None)
        ((side, other),) = adjacent_lanes(env).items()
        assert (side, other) == (("right", 1) if lane == 0 else ("left", 0))
        turn = getattr(coach.says, f"steer_{side}")
        assert turn == ("turn_right" if side == "right" else "turn_left")
        for t in range(40):
            a = _keeper(env, info, offset=_lane_offset(env, other))
            if t < 10:
                a[0] = coach.taxonomy.subtype(turn).implementation.steer
            _, _, _, _, info = env.step(a)
        assert env.vehicle.lane_index[2] == other and abs(info["lateral_m"]) < 0.5


@pytest.mark.parametrize("lane, want", [(0, "turn_right"), (1, "turn_left")])
def test_closing_on_a_slower_car_with_the_lane_beside_clear_the_coach_says_pass(lane, want):
    env, info = _scene(lane)  # 15 m behind a car 2 m/s slower: 7.5 s to collision
    coach = _passing_coach()
    assert _says(coach, env, info) == want
    # the coach as before: nothing about traffic yet at 7.5 s (and slow_down, not a turn, at 3.3 s)
    old = SimulatedCoach(CoachConfig(channel="oracle", traffic="anticipate"), InstructionQueue())
    assert _says(old, env, info) not in ("turn_left", "turn_right", "slow_down", "stop")
    env, info = _scene(lane, lead_gap=10.0, ego_speed=7.0)
    assert _says(_passing_coach(), env, info) == want
    assert (
        _says(SimulatedCoach(CoachConfig(channel="oracle", traffic="anticipate"), InstructionQueue()), env, info)
        == "slow_down"
    )


@pytest.mark.parametrize(
    "beside",
    [
        (0.0, 6.0),  # alongside
        (-9.0, 6.0),  # just behind
        (-13.0, 8.5),  # farther behind, but 1.5 m/s faster than the ego: it closes the gap
        (13.0, 4.0),  # ahead in the lane beside, as slow as the car ahead
    ],
)
def test_with_the_lane_beside_occupied_the_coach_slows_down(beside):
    ahead, speed = beside
    env, info = _scene(0, lead_gap=10.0, ego_speed=7.0, others=[(1, ahead, speed)])  # 3.3 s to collision
    assert _says(_passing_coach(), env, info) == "slow_down"


def test_stop_still_wins_and_no_pass_into_a_bend():
    env, info = _scene(0, lead_gap=8.0, lead_speed=3.0, ego_speed=8.0)  # 1.6 s: too late to swerve
    assert _says(_passing_coach(), env, info) == "slow_down"
    env, info = _scene(0, lead_gap=6.5, lead_speed=3.0, ego_speed=8.0)  # 1.3 s
    assert _says(_passing_coach(), env, info) == "stop"
    env, info = _scene(0, lead_gap=15.0, s=50.0)  # 8 m before the bend
    assert float(np.max(np.abs(env.road_ahead((10.0, 20.0))))) > 0.2
    assert _says(_passing_coach(), env, info) not in ("turn_left", "turn_right")


def test_mid_pass_the_coach_does_not_steer_it_back():
    env, info = _scene(0)
    coach = _passing_coach()
    decided = [coach.decide(env, info) for _ in range(2)]  # a query: asking twice changes nothing
    assert decided[0] == decided[1] and decided[0].intent == "turn_right" and coach._pass is None
    coach.tick(env, info, step=0)  # said: the pass is under way
    assert [p.intent for p in coach._pending] == ["turn_right"] and coach._pass == decided[0].starts_pass
    for _ in range(8):  # the car swings right, still in its old lane: a drift, were it not the pass
        _, _, _, _, info = env.step(np.array([0.3, 0.6, 0.0]))
    assert env.vehicle.lane_index[2] == 0 and info["lateral_m"] > 1.0
    fresh = _passing_coach()
    fresh._heading_hist = coach._heading_hist = [env.vehicle.heading] * 3
    assert _says(fresh, env, info) == "turn_left"  # a coach that did not ask for it corrects
    assert _says(coach, env, info) not in ("turn_left", "go_straight", "bad", "terrible")
    settled = lambda: (
        env.vehicle.lane_index[2] == 1 and abs(info["lateral_m"]) < 0.5 and abs(info["heading_error_rad"]) < 0.1
    )
    for _ in range(40):
        if settled():
            break
        _, _, _, _, info = env.step(_keeper(env, info, offset=_lane_offset(env, 1)))
    assert settled() and coach._pass is not None and env.t - coach._pass.start_t < coach.cfg.pass_s * 10
    coach.observe(env, info)
    assert coach._pass is None  # settled in the new lane: the pass is over, lane keeping as ever


def test_following_the_coach_changes_lane_and_passes_the_slower_car():
    from rl_eval.wrappers import InstructionWrapper

    env, info = _scene(0)
    lead = env.road.vehicles[-1]
    q = InstructionQueue()
    coach = SimulatedCoach(CoachConfig(channel="oracle", traffic="anticipate", pass_lane_change=True), q)
    wrapped = InstructionWrapper(env, q, coach=coach)
    policy = _Follower()
    fwd = lambda: float(
        (lead.position - env.vehicle.position) @ [np.cos(env.vehicle.heading), np.sin(env.vehicle.heading)]
    )
    for _ in range(150):
        _, _, term, _, info = wrapped.step(policy(env, info))
        assert not term
    assert coach.stats.passes >= 1 and coach.stats.by_intent["turn_right"] >= 1
    assert env.vehicle.lane_index[2] == 1 and lead.lane_index[2] == 0 and fwd() < -5.0  # left behind


def _episode_intents(seed, steps=320, **cfg):
    from rl_eval.wrappers import InstructionWrapper

    q = InstructionQueue()
    coach = SimulatedCoach(CoachConfig(channel="oracle", traffic="anticipate", seed=seed, **cfg), q)
    env = InstructionWrapper(make_env("avoidance"), q, coach=coach)
    _, info = env.reset(seed=seed)
    for _ in range(steps):
        _, _, term, trunc, info = env.step(_keeper(env.unwrapped, info))
        if term or trunc:
            break
    return [(int(it.stamps["spoken_step"]), it.instruction.subtype) for it in env.applied]


def test_without_pass_lane_change_the_coach_says_exactly_what_it_said_before():
    """Recorded with the coach before pass_lane_change existed (9459d4b): an episode that ends in a collision."""
    before = [
        (35, "great"),
        (58, "turn_left"),
        (82, "turn_left"),
        (140, "turn_left"),
        (161, "good"),
        (182, "turn_left"),
        (202, "bad"),
        (220, "slow_down"),
        (271, "good"),
        (292, "slow_down"),
    ]
    assert CoachConfig().pass_lane_change is False
    assert _episode_intents(6) == _episode_intents(6, pass_lane_change=False) == before
    assert _episode_intents(6, pass_lane_change=True)[-1] == (291, "turn_right")  # where it would pass instead
    with pytest.raises(ValueError, match="anticipate"):
        CoachConfig(pass_lane_change=True)
