"""The fast racetrack (rl_eval/envs/fast_road.py) against the unoptimised one: bit for bit.

Published results depend on the racetrack's dynamics. The reference env below is the task env as it
was before the fast paths: highway-env's stock ``Vehicle`` / ``IDMVehicle`` (with the original
neighbour-edge lane lookup, frozen here), stock lanes, stock ``Road``, highway-env's own reset.
Both envs get the same seeds and actions; every vehicle's state and every env output must be
equal to the last bit at every step.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, StraightLane  # a core dependency: fails, never skips
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from rl_eval import exact_clip
from rl_eval.actions import ACTION_HIGH, ACTION_LOW, ActionMap
from rl_eval.envs import fast_road
from rl_eval.envs.fast_observation import FastLaneObservation
from rl_eval.envs.fast_track import FastTrack
from rl_eval.envs.observation import LaneObservation, _vehicle_row
from rl_eval.envs.racetrack import RacetrackTaskEnv, TaskConfig
from rl_eval.envs.track import Track


# --- the reference: the code before the speed-up, frozen -----------------------------------------


def _reference_lane_candidates(network):
    order = [(a, b) for a, tos in network.graph.items() for b in tos]
    succ = {a: b for a, b in order}
    pred = {b: a for a, b in order}
    out = {}
    for a, b in order:
        edges = {(pred.get(a, a), a), (a, b), (b, succ.get(b, b))}
        out[(a, b)] = [(x, y, i) for x, y in order if (x, y) in edges for i in range(len(network.graph[x][y]))]
    return out


class _ReferenceLaneLookup:
    """The lane lookup as it was: every candidate lane measured with highway-env's own code."""

    def on_state_update(self) -> None:
        road = self.road
        if not road:
            return
        cands = getattr(road, "_ref_candidates", None)
        if cands is None:
            cands = road._ref_candidates = _reference_lane_candidates(road.network)
        idx = cands.get(self.lane_index[:2]) if self.lane_index is not None else None
        if not idx:
            super().on_state_update()
            return
        net = road.network
        d = [net.graph[a][b][i].distance_with_heading(self.position, self.heading) for a, b, i in idx]
        self.lane_index = idx[int(np.argmin(d))]
        self.lane = net.get_lane(self.lane_index)


class ReferenceVehicle(_ReferenceLaneLookup, Vehicle):
    pass


class ReferenceIDMVehicle(_ReferenceLaneLookup, IDMVehicle):
    pass


def _reference_observation_float64(env, ob, pose, last_action) -> np.ndarray:
    """``LaneObservation.observe`` (and ``kinematics_features``) as they were, without the float32 casts.

    The env outputs are float32, which hides most last-bit changes of the float64 values behind
    them; this compares those values themselves.
    """
    features = ob.features
    ego = env.vehicle
    rows = [_vehicle_row(ego, features)]
    others = env.road.close_objects_to(
        ego, env.PERCEPTION_DISTANCE, count=ob.vehicles_count - 1, see_behind=False, sort=True
    )
    if others:
        origin = np.array(_vehicle_row(ego, features))
        rel = np.array([f in ("x", "y", "vx", "vy") for f in features])
        for v in others[-ob.vehicles_count + 1 :]:
            r = np.array(_vehicle_row(v, features))
            r[rel] -= origin[rel]
            rows.append(list(r))
    obs = np.asarray(rows, dtype=np.float64)
    for name, (lo, hi) in ob.features_range.items():
        if name in features:
            c = features.index(name)
            obs[:, c] = -1.0 + 2.0 * (obs[:, c] - lo) / (hi - lo)
            obs[:, c] = np.clip(obs[:, c], -1.0, 1.0)
    if obs.shape[0] < ob.vehicles_count:
        obs = np.vstack([obs, np.zeros((ob.vehicles_count - obs.shape[0], len(features)))])
    ahead = env.track.heading_ahead(pose, np.asarray(ob.lookahead_m))
    lane = np.concatenate(
        [
            [
                np.clip(pose.lateral_m / ob.d_max_m, -3.0, 3.0),
                np.sin(pose.heading_error_rad),
                np.cos(pose.heading_error_rad),
                env.vehicle.speed / ob.speed_scale_mps,
            ],
            np.sin(ahead),
            np.asarray(last_action[:2], dtype=np.float64),
        ]
    )
    return np.concatenate([obs.ravel(), lane])


class ReferenceEnv(RacetrackTaskEnv):
    ego_class = ReferenceVehicle
    traffic_class = ReferenceIDMVehicle
    fast_paths = False


# --- exact comparison ----------------------------------------------------------------------------


def _bits(x) -> bytes:
    """The exact bits of a number or array (so -0.0 != 0.0 and a 1-ulp change shows)."""
    a = np.asarray(x)
    return a.dtype.str.encode() + str(a.shape).encode() + a.tobytes()


def _vehicle_state(v) -> tuple:
    state = [
        ("kind", "IDM" if isinstance(v, IDMVehicle) else "Vehicle"),
        ("position", _bits(v.position)),
        ("heading", _bits(v.heading)),
        ("speed", _bits(v.speed)),
        ("lane_index", tuple(str(x) for x in v.lane_index)),
        ("crashed", bool(v.crashed)),
        ("steering", _bits(v.action["steering"])),
        ("acceleration", _bits(v.action["acceleration"])),
    ]
    if isinstance(v, IDMVehicle):
        state += [
            ("target_lane_index", tuple(str(x) for x in v.target_lane_index)),
            ("timer", _bits(v.timer)),
            ("target_speed", _bits(v.target_speed)),
        ]
    return tuple(state)


def _snapshot(env, out) -> tuple:
    vehicles = tuple(_vehicle_state(v) for v in env.road.vehicles)
    if out is None:
        return vehicles, None
    obs, reward, terminated, truncated, info = out
    info_bits = tuple(
        (k, _bits(val) if isinstance(val, (float, np.floating, np.ndarray)) else repr(val))
        for k, val in sorted(info.items())
    )
    return vehicles, (_bits(obs), _bits(reward), terminated, truncated, info_bits)


def _first_difference(a, b) -> str:
    (va, oa), (vb, ob) = a, b
    if len(va) != len(vb):
        return f"vehicle count {len(va)} != {len(vb)}"
    for i, (x, y) in enumerate(zip(va, vb)):
        for (name, fx), (_, fy) in zip(x, y):
            if fx != fy:
                return f"vehicle {i} {name}: {fx!r} != {fy!r}"
    names = ("obs", "reward", "terminated", "truncated", "info")
    return "; ".join(f"{n}: {x!r} != {y!r}" for n, x, y in zip(names, oa, ob) if x != y)


def _policy(rng, info, noise: float | None) -> np.ndarray:
    """A noisy lane keeper (long episodes, traffic to meet), or uniform random actions (``noise=None``)."""
    if noise is None:
        return rng.uniform([-1.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    steer = -0.8 * info["lateral_m"] - 1.5 * info["heading_error_rad"]
    a = np.array([steer, 0.7, 0.0]) + rng.normal(0.0, noise, 3)
    a[2] = max(a[2], 0.0) if rng.random() < 0.2 else 0.0
    return np.clip(a, [-1.0, 0.0, 0.0], [1.0, 1.0, 1.0])


class PlainEnv(RacetrackTaskEnv):
    """The task env with its fast paths off (what it falls back to on an unchecked highway-env)."""

    fast_paths = False


def _run_pair(task: TaskConfig, seed: int, steps: int, noise: float, env_class=RacetrackTaskEnv) -> dict:
    fast, ref = env_class(task), ReferenceEnv(task)
    rng = np.random.default_rng(seed)
    episode = 0
    out_f, _ = fast.reset(seed=seed)
    out_r, info_r = ref.reset(seed=seed)
    if env_class is RacetrackTaskEnv:
        assert type(fast.road) is fast_road.FastRoad and type(ref.road) is not fast_road.FastRoad
        assert type(fast.obs_builder) is FastLaneObservation and type(ref.obs_builder) is LaneObservation
        assert type(fast.track) is FastTrack and type(ref.track) is Track
    assert _bits(out_f) == _bits(out_r)
    assert _snapshot(fast, None) == _snapshot(ref, None)
    stats = {"episodes": 1, "collisions": 0, "lane_changes": 0}
    for t in range(steps):
        a = _policy(rng, info_r, noise)
        res_f, res_r = fast.step(a), ref.step(a)
        sf, sr = _snapshot(fast, res_f), _snapshot(ref, res_r)
        assert sf == sr, f"seed {seed} episode {episode} step {t}: {_first_difference(sf, sr)}"
        if isinstance(fast.obs_builder, FastLaneObservation):
            values = np.array(fast.obs_builder.values(fast, fast._pose, fast._last_action), dtype=np.float64)
            want = _reference_observation_float64(fast, fast.obs_builder, fast._pose, fast._last_action)
            assert _bits(values) == _bits(want), f"seed {seed} step {t}: float64 observation values differ"
        info_r = res_r[4]
        stats["collisions"] += sum(v.crashed for v in ref.road.vehicles[1:])
        stats["lane_changes"] += sum(
            v.lane_index != v.target_lane_index for v in ref.road.vehicles if isinstance(v, IDMVehicle)
        )
        if res_r[2] or res_r[3]:
            episode += 1
            stats["episodes"] += 1
            s = seed * 1000 + episode
            out_f, _ = fast.reset(seed=s)
            out_r, info_r = ref.reset(seed=s)
            assert _bits(out_f) == _bits(out_r)
            assert _snapshot(fast, None) == _snapshot(ref, None)
    return stats


@pytest.mark.parametrize(
    "task, seed, steps, noise",
    [
        (TaskConfig(task="avoidance"), 0, 400, 0.15),
        (TaskConfig(task="avoidance"), 1, 400, 0.15),
        (TaskConfig(task="full_lap", other_vehicles=3), 2, 300, 0.15),
        (TaskConfig(task="full_lap", other_vehicles=3), 3, 300, None),  # random actions: short episodes
        (TaskConfig(task="avoidance", other_vehicles=8), 4, 400, 0.15),  # dense: following, lane changes, crashes
    ],
)
def test_fast_env_is_bit_identical_to_reference(task, seed, steps, noise):
    stats = _run_pair(task, seed, steps, noise)
    assert stats["episodes"] >= 1


def test_plain_env_is_bit_identical_to_reference():
    """The fallback (fast paths off): the same dynamics too."""
    _run_pair(TaskConfig(task="avoidance"), 5, 150, 0.15, env_class=PlainEnv)


def test_fast_paths_are_on_for_the_checked_highway_env():
    """The fast paths replicate highway-env code; they switch themselves off when it changes.

    Failing here means the installed highway-env differs from the one they were checked
    against: run this file's identity tests with ``RacetrackTaskEnv.fast_paths = True`` forced; if they
    pass, update ``fast_road.STOCK_DIGEST`` to ``fast_road._stock_digest()``.
    """
    assert fast_road.matches_stock(), fast_road._stock_digest()
    assert RacetrackTaskEnv(TaskConfig(task="avoidance")).fast_paths


def test_reference_comparison_sees_one_ulp():
    """The comparison is exact: a 1-ulp change in a position is a difference."""
    env = RacetrackTaskEnv(TaskConfig(task="avoidance"))
    env.reset(seed=0)
    before = _snapshot(env, None)
    v = env.road.vehicles[1]
    v.position[0] = np.nextafter(v.position[0], np.inf)
    assert _snapshot(env, None) != before


def test_fast_road_is_in_use():
    env = RacetrackTaskEnv(TaskConfig(task="avoidance"))
    env.reset(seed=0)
    assert type(env.road) is fast_road.FastRoad
    lanes = [lane for tos in env.road.network.graph.values() for ls in tos.values() for lane in ls]
    assert {type(lane) for lane in lanes} == {fast_road.FastStraightLane, fast_road.FastCircularLane}
    # highway-env's own observation still works after reset (only skipped inside it)
    assert env.observation_type.observe().shape == (3, 5)


# --- the pieces, on many states (edge cases included) --------------------------------------------


def test_clip_matches_numpy():
    assert exact_clip.clip_scalar is not np.clip  # the installed numpy follows the rule clip_scalar implements
    assert fast_road._clip is exact_clip.clip_scalar
    vals = [-2.0, -1.0, -0.0, 0.0, 0.5, 1.0, 2.0, math.inf, -math.inf, math.nan, 3, -3, np.float64(0.7)]
    for x in vals:
        for lo, hi in [
            (-1, 1),
            (-1.0, 1.0),
            (0, 10.0),
            (-math.pi / 4, math.pi / 4),
            (0.0, 0.0),
            (-0.0, 0.0),
            (math.nan, 1.0),
        ]:
            want, got = np.clip(x, lo, hi), exact_clip.clip_scalar(x, lo, hi)
            assert _bits(np.float64(want)) == _bits(np.float64(got)), (x, lo, hi, want, got)


def test_action_map_clips_as_numpy_clips_to_the_box():
    """The env's action clip and the physics frame's controls pick, in scalars, what np.clip with the box's bounds
    picks (array bounds: numpy's other rule, a -0.0 throttle becomes 0.0), to the bit."""
    assert exact_clip._ELEMENTWISE_AGREES
    am = ActionMap()

    def reference_controls(action, speed):  # the method before issue 23 (4)'s scalar clip
        steer, throttle, brake = (
            float(x) for x in np.clip(np.asarray(action, dtype=np.float64), ACTION_LOW, ACTION_HIGH)
        )
        accel = throttle * am.accel_max_mps2 - am.drag_per_s * speed
        if speed > 0:
            accel -= brake * am.brake_max_mps2
        return round(accel, 12), round(steer * am.steer_max_rad, 12)

    edges = [-2.0, -1.0, -0.0, 0.0, 0.3, 1.0, 1.5, math.inf, -math.inf, math.nan]
    actions = [np.array(a) for a in itertools.product(edges, repeat=3)]
    actions += list(np.random.default_rng(0).normal(scale=2.0, size=(2000, 3)))
    for a in actions:
        for x in (a, a.astype(np.float32)):
            want = np.clip(np.asarray(x, dtype=np.float64), ACTION_LOW, ACTION_HIGH)
            assert _bits(am.clip(x)) == _bits(want), x
            for speed in (0.0, 3.0):
                assert _bits(np.array(am.controls(x, speed))) == _bits(np.array(reference_controls(x, speed))), x
    batch = np.random.default_rng(1).normal(size=(5, 3))  # more than one action: numpy's own clip
    assert _bits(am.clip(batch)) == _bits(np.clip(batch, ACTION_LOW, ACTION_HIGH))


def _track_lanes():
    env = RacetrackTaskEnv(TaskConfig(task="full_lap"))
    env.reset(seed=0)
    stock = ReferenceEnv(TaskConfig(task="full_lap"))
    stock.reset(seed=0)
    fast_lanes = [lane for tos in env.road.network.graph.values() for ls in tos.values() for lane in ls]
    ref_lanes = [lane for tos in stock.road.network.graph.values() for ls in tos.values() for lane in ls]
    assert all(type(r) in (StraightLane, CircularLane) for r in ref_lanes)
    return env, fast_lanes, ref_lanes


def _random_states(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    pos = rng.uniform([-20.0, -80.0], [160.0, 60.0], size=(n, 2))
    heading = rng.uniform(-2 * np.pi, 2 * np.pi, n)
    return pos, heading


def test_lane_geometry_matches_stock():
    """Memoised local coordinates, the lane distance and on_lane: stock values, on random states (twice: hit and miss)."""
    _, fast_lanes, ref_lanes = _track_lanes()
    pos, heading = _random_states(400)
    for p, h in zip(pos, heading):
        for f, r in zip(fast_lanes, ref_lanes):
            for _ in range(2):
                assert _bits(f.local_coordinates(p)) == _bits(r.local_coordinates(p))
                assert _bits(f.distance_with_heading(p, h)) == _bits(r.distance_with_heading(p, h))
                assert f.on_lane(p, margin=1) == r.on_lane(p, margin=1)
            if f.surely_off(float(p[0]), float(p[1]), 1):
                assert not r.on_lane(p, margin=1)
            exact = r.distance_with_heading(p, h)
            b = fast_road.lane_bound(f._nli_kind, f._nli_k, float(p[0]), float(p[1]), float(h))
            if b is not None:
                assert abs(b - exact) < fast_road._MARGIN / 100
            cut = fast_road.lane_bound(f._nli_kind, f._nli_k, float(p[0]), float(p[1]), float(h), cutoff=1.0)
            if cut == math.inf:
                assert exact > 1.0


def test_lane_lookup_matches_reference_argmin():
    """The pruned argmin = highway-env's argmin over the same candidates, near lanes' ends and the wraps too."""
    env, _, _ = _track_lanes()
    road = env.road
    cands = fast_road.lane_candidates(road.network)
    rng = np.random.default_rng(1)
    fast_v = env.road.vehicles[0]
    ref_v = ReferenceVehicle(road, fast_v.position.copy(), fast_v.heading, 5.0)
    n = 0
    for a, b in cands:
        for lane_id in range(len(road.network.graph[a][b])):
            lane = road.network.graph[a][b][lane_id]
            for s in np.concatenate([rng.uniform(-8, lane.length + 8, 40), [0.0, lane.length]]):
                for lat in (-4.0, -2.5, 0.0, 1.0, 2.5, 4.0):
                    p = lane.position(s, lat)
                    for dh in (0.0, 0.3, -1.0, np.pi, -np.pi + 1e-12):
                        for v in (fast_v, ref_v):
                            v.position = p.copy()
                            v.heading = lane.heading_at(s) + dh
                            v.lane_index = (a, b, lane_id)
                            v.on_state_update()
                        assert fast_v.lane_index == ref_v.lane_index, (a, b, lane_id, s, lat, dh)
                        assert fast_v.lane is road.network.get_lane(fast_v.lane_index)
                        n += 1
    assert n > 1000


def test_closest_lane_index_matches_stock_network():
    """The pruned search over every lane (vehicle creation) = highway-env's argmin."""
    env, _, _ = _track_lanes()
    net = env.road.network
    assert type(net) is fast_road.FastRoadNetwork
    pos, heading = _random_states(1500, seed=2)
    for p, h in zip(pos, heading):
        for hh in (h, None):
            assert net.get_closest_lane_index(p, hh) == RoadNetwork.get_closest_lane_index(net, p, hh)


def _lap_states(track: Track, seed: int):
    """Poses all the way round the lap (twice, across the seam), weaving between the lanes."""
    rng = np.random.default_rng(seed)
    xy0, xy1 = track.xy[0], track.xy[1]
    n = len(xy0)
    for i in range(2 * n + 40):
        w = 0.5 + 0.7 * np.sin(i / 23.0) + rng.normal(0.0, 0.1)
        j = i % n
        k = int(j * len(xy1) / n) % len(xy1)
        p = (1 - w) * xy0[j] + w * xy1[k] + rng.normal(0.0, 0.3, 2)
        yield p, float(track.heading[0][j] + rng.normal(0.0, 0.3))


@pytest.mark.parametrize("seed", [0, 1])
def test_fast_track_pose_matches_track(seed):
    env = RacetrackTaskEnv(TaskConfig(task="full_lap"))
    env.reset(seed=0)
    ref, fast = Track.from_network(env.road.network), FastTrack.from_network(env.road.network)
    for p, h in _lap_states(ref, seed):
        a, b = ref.pose(p, h), fast.pose(p, h)
        assert (a.lane, a.index) == (b.lane, b.index)
        for f in ("progress_m", "lateral_m", "heading_error_rad"):
            assert _bits(getattr(a, f)) == _bits(getattr(b, f)), f
        assert ref._last == fast._last


def _f(x):
    """One docstring."""
    return x + 1  # a comment


_F_A = _f


def _f(x):  # noqa: F811
    """Another docstring."""

    return x + 1


_F_B = _f


def _f(x):  # noqa: F811
    return x + 2


_F_C = _f


def test_digest_sees_code_not_comments(monkeypatch):
    """The guard's digest: the same for a comment, docstring or layout change, not for a code change."""
    digests = []
    for f in (_F_A, _F_B, _F_C):
        monkeypatch.setattr(fast_road, "_stock_sources", lambda f=f: [f])
        digests.append(fast_road._stock_digest())
    assert digests[0] == digests[1] != digests[2]
