"""Exact fast paths for highway-env's racetrack: the same numbers, bit for bit, for less work.

Published results depend on the racetrack's dynamics, so nothing here changes an arithmetic
operation that feeds them. Each trick is one of three kinds:

* **memoise** a pure function: a lane's ``local_coordinates`` of a position is asked for up to six
  times a frame (lane lookup, ``follow_road``, ``steering_control``, ``neighbour_vehicles``,
  ``lane_distance_to``, the observation); the first call runs highway-env's own code and the
  others get its result back. The key is the position's bytes, so only a bit-identical position hits.
* **skip** work whose result provably cannot change the outcome: a lane whose distance, computed
  cheaply in plain floats, exceeds the best by far more than any rounding difference between the
  cheap and the exact computation (``_MARGIN``) cannot win an argmin, and a vehicle that is clearly
  off a lane cannot pass ``on_lane``. The exact code decides every close call.
* **drop numpy overhead** where numpy does no arithmetic of its own: ``np.clip`` on a scalar
  picks one of its three arguments (``_clip`` picks the same one, NaN and ties included), and
  elementwise ``+ - * /`` on small arrays are the same IEEE operations on the scalars.

Every transcendental function (``np.arctan2``, ``np.arcsin``, ``np.tan``, ...) and every dot
product and norm (numpy hands those to BLAS, which fuses multiply-adds: ``a @ b`` differs from
``a[0] * b[0] + a[1] * b[1]`` in the last bit a quarter of the time) stays the numpy call it was.
The same holds for the observation and the track pose (:mod:`rl_eval.envs.fast_observation`,
:mod:`rl_eval.envs.fast_track`). ``tests/test_env_speed_identity.py`` checks all of it against
the unoptimised env, step by step; and since the classes replicate highway-env code, they are
used only while that code is the version they were checked against (:func:`matches_stock`).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import inspect
import logging
import math
import textwrap

import numpy as np
from highway_env import utils
from highway_env.road.lane import CircularLane, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from rl_eval.envs.traffic import nearby_edges
from rl_eval.exact_clip import clip_scalar as _clip

_F64 = np.dtype(np.float64)
_PI = math.pi
_TWO_PI = 2 * math.pi
_MARGIN = 1e-6
"""Slack for a cheap bound. Its rounding differs from the exact computation by ~1e-12 m (rad) on a
track a few hundred metres across; a million times that is still far below any distance that matters."""
_CACHE_SIZE = 64
"""Positions remembered per lane (cleared when full): a frame asks for at most a handful."""


def _stock_sources() -> list:
    """The code the fast paths replicate or rely on (formulas for the bounds): highway-env's, and
    the observation and track pose of :mod:`rl_eval.envs.observation` / :mod:`rl_eval.envs.track`."""
    from highway_env.envs.common.abstract import AbstractEnv
    from highway_env.envs.common.observation import KinematicObservation
    from highway_env.road.lane import AbstractLane
    from highway_env.vehicle.controller import ControlledVehicle
    from highway_env.vehicle.objects import RoadObject

    from rl_eval.envs import observation, track

    return [
        Vehicle.step,
        Vehicle.velocity.fget,
        RoadObject.direction.fget,
        RoadObject._is_colliding,
        RoadObject.handle_collisions,
        IDMVehicle.act,
        IDMVehicle.step,
        IDMVehicle.acceleration,
        ControlledVehicle.steering_control,
        Road.neighbour_vehicles,
        Road.close_objects_to,
        RoadNetwork.get_closest_lane_index,
        AbstractLane.distance_with_heading,
        AbstractLane.local_angle,
        AbstractLane.on_lane,
        StraightLane.__init__,
        StraightLane.local_coordinates,
        StraightLane.heading_at,
        StraightLane.width_at,
        CircularLane.__init__,
        CircularLane.local_coordinates,
        CircularLane.heading_at,
        CircularLane.width_at,
        utils.wrap_to_pi,
        utils.not_zero,
        KinematicObservation.observe,
        AbstractEnv.reset,
        AbstractEnv._info,
        observation._vehicle_row,
        observation.kinematics_features,
        observation.LaneObservation.observe,
        track.Track.pose,
        track.Track.heading_ahead,
        track._wrap,
    ]


def _stock_digest() -> str:
    """sha256 over the code of :func:`_stock_sources`, as syntax trees: comments, docstrings and
    layout do not count, any change to what the code does does."""
    h = hashlib.sha256()
    for f in _stock_sources():
        tree = ast.parse(textwrap.dedent(inspect.getsource(f)))
        for node in ast.walk(tree):
            body = getattr(node, "body", None)
            if (
                isinstance(node, (ast.FunctionDef, ast.ClassDef, ast.Module))
                and body
                and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)
            ):
                node.body = body[1:] or [ast.Pass()]
        h.update(ast.dump(tree).encode())
    return h.hexdigest()


STOCK_DIGEST = "44950fe8e01970da1834e8dcac7ea5c9ab84db15727fe6c9282755e69b553bd1"
""":func:`_stock_digest` of the code these fast paths were checked against (highway-env 1.12.2,
by tests/test_env_speed_identity.py)."""


@functools.cache
def matches_stock() -> bool:
    """Is the code the fast paths replicate the code they were checked against?

    False (another highway-env, an edited observation or track): the task env leaves its fast
    paths off (``RacetrackTaskEnv.fast_paths``) until the identity test passes on that code and
    ``STOCK_DIGEST`` is updated. Computed once, at the first env (~30 ms).
    """
    try:
        same = _stock_digest() == STOCK_DIGEST
    except (OSError, TypeError, SyntaxError):  # no source to read (a frozen install): cannot tell
        same = False
    if not same:
        logging.getLogger("rl_eval").warning(
            "rl_eval.envs.fast_road: the highway-env / observation code differs from the code the exact fast paths "
            "were checked against; the env runs the plain path (same results, ~3x slower). Re-check with "
            "tests/test_env_speed_identity.py and update STOCK_DIGEST."
        )
    return same


# --- lanes ---------------------------------------------------------------------------------------


class _CachedLane:
    """``local_coordinates`` memoised on the position's bytes (the lane never changes).

    A hit returns the tuple highway-env's own method returned for the identical position; a miss
    (or any input that is not a 1-D float64 array, e.g. a list) runs highway-env's method.
    """

    def local_coordinates(self, position):
        if type(position) is np.ndarray and position.dtype is _F64 and position.ndim == 1:
            key = position.tobytes()
            cache = self._nli_lc
            hit = cache.get(key)
            if hit is None:
                if len(cache) >= _CACHE_SIZE:
                    cache.clear()
                hit = cache[key] = super().local_coordinates(position)
            return hit
        return super().local_coordinates(position)


class FastStraightLane(_CachedLane, StraightLane):
    """highway-env's ``StraightLane`` with memoised local coordinates and cheap bounds."""

    def _nli_prepare(self) -> None:
        self._nli_lc = {}
        self._nli_kind = 0
        self._nli_k = (
            float(self.start[0]),
            float(self.start[1]),
            float(self.direction[0]),
            float(self.direction[1]),
            float(self.direction_lateral[0]),
            float(self.direction_lateral[1]),
            float(self.length),
            float(self.heading),
            float(self.width),
        )

    def surely_off(self, px: float, py: float, margin: float) -> bool:
        """True only when ``on_lane(position, margin=margin)`` is certainly False (see the bend's)."""
        sx, sy, d0, d1, l0, l1, length, _, width = self._nli_k
        dx, dy = px - sx, py - sy
        r = dx * l0 + dy * l1
        if abs(r) > width / 2 + margin + _MARGIN:
            return True
        s = dx * d0 + dy * d1
        return s < -self.VEHICLE_LENGTH - _MARGIN or s > length + self.VEHICLE_LENGTH + _MARGIN


class FastCircularLane(_CachedLane, CircularLane):
    """highway-env's ``CircularLane`` with memoised local coordinates and cheap bounds."""

    def _nli_prepare(self) -> None:
        self._nli_lc = {}
        self._nli_kind = 1
        self._nli_k = (
            float(self.center[0]),
            float(self.center[1]),
            float(self.radius),
            float(self.start_phase),
            float(self.direction),
            float(self.length),
            float(np.pi / 2 * self.direction),
            float(self.width),
        )

    def surely_off(self, px: float, py: float, margin: float) -> bool:
        """True only when ``on_lane(position, margin=margin)`` is certainly False.

        ``on_lane`` needs ``|lateral| <= width / 2 + margin`` and ``-5 <= s < length + 5``; the plain-float
        lateral and ``s`` are within ~1e-12 of highway-env's, so a miss by ``_MARGIN`` is a miss.
        """
        cx, cy, radius, sp, direction, length, _, width = self._nli_k
        dx, dy = px - cx, py - cy
        if abs(radius - math.hypot(dx, dy)) > width / 2 + margin + _MARGIN:
            return True
        w = (math.atan2(dy, dx) - sp + _PI) % _TWO_PI
        if w < _MARGIN or w > _TWO_PI - _MARGIN:
            return False  # next to wrap_to_pi's jump (s jumps by a full circle): let the exact code decide
        s = direction * (w - _PI) * radius
        return s < -self.VEHICLE_LENGTH - _MARGIN or s > length + self.VEHICLE_LENGTH + _MARGIN


_FAST_LANES = {StraightLane: FastStraightLane, CircularLane: FastCircularLane}


class FastRoad(Road):
    """highway-env's ``Road`` with ``neighbour_vehicles`` skipping vehicles surely off the lane.

    highway-env projects every vehicle on the lane (``local_coordinates``, an ``arctan2`` on a bend)
    and keeps those ``on_lane(..., margin=1)``; a vehicle several metres to the side of the lane, or
    beyond its ends, fails that test whatever the rounding (``surely_off``), so it is not projected.
    The rest runs highway-env's code line for line.
    """

    def neighbour_vehicles(self, vehicle, lane_index=None):
        if self.neighbour_vehicles_connected_lanes:
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        off = getattr(lane, "surely_off", None)
        s = lane.local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        for v in self.vehicles + self.objects:
            if v is vehicle or isinstance(v, Landmark):
                continue
            p = v.position
            if off is not None and off(float(p[0]), float(p[1]), 1):
                continue
            s_v, lat_v = lane.local_coordinates(p)
            if not lane.on_lane(p, s_v, lat_v, margin=1):
                continue
            s_v += 0  # highway-env adds the lane's offset (0 without connected lanes)
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front = s_v
                v_front = v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear = s_v
                v_rear = v
        return v_front, v_rear


def accelerate_road(road: Road) -> Road:
    """Switch a freshly built road (and its lanes) to the exact fast classes, in place."""
    if type(road) is Road:
        road.__class__ = FastRoad
    if type(road.network) is RoadNetwork:
        road.network.__class__ = FastRoadNetwork
    for tos in road.network.graph.values():
        for lanes in tos.values():
            for lane in lanes:
                fast = _FAST_LANES.get(type(lane))
                if fast is not None:
                    lane.__class__ = fast
                if hasattr(lane, "_nli_prepare"):
                    lane._nli_prepare()
    road._nli_fast_candidates = fast_candidates(road.network)
    return road


# --- vehicles ------------------------------------------------------------------------------------


def lane_candidates(network) -> dict[tuple[str, str], list[tuple[str, str, int]]]:
    """For each edge of a closed track: the lanes of the previous, this and the next edge (graph order)."""
    order = [(a, b) for a, tos in network.graph.items() for b in tos]
    out = {}
    for edge in order:
        edges = nearby_edges(network, edge, hops=1)
        out[edge] = [(x, y, i) for x, y in order if (x, y) in edges for i in range(len(network.graph[x][y]))]
    return out


class _Candidates:
    """Candidate lanes for an argmin of ``distance_with_heading`` (in their order), measured from ``first``."""

    __slots__ = ("idx", "lanes", "consts", "order")

    def __init__(self, idx, lanes, first: int = 0):
        self.idx = idx
        self.lanes = lanes
        self.consts = [(getattr(lane, "_nli_kind", None), getattr(lane, "_nli_k", None)) for lane in lanes]
        self.order = [first] + [j for j in range(len(idx)) if j != first]


def fast_candidates(network) -> dict:
    """``lane index -> _Candidates`` for every lane of the network (see :func:`lane_candidates`)."""
    out = {}
    for (a, b), idx in lane_candidates(network).items():
        lanes = [network.graph[x][y][i] for x, y, i in idx]
        for i in range(len(network.graph[a][b])):
            out[(a, b, i)] = _Candidates(idx, lanes, idx.index((a, b, i)))
    return out


def lane_bound(kind, kc, px: float, py: float, h: float, cutoff: float = math.inf) -> float | None:
    """``lane.distance_with_heading(position, h)`` in plain floats, for a fast lane's (kind, constants).

    The result is within ``_MARGIN`` of highway-env's value (the same formula: ``|lateral|``, the
    overshoot past either end, ``|wrap_to_pi(h - lane heading)|``; only the rounding differs,
    ~1e-12 here). ``math.inf`` when the lateral term alone exceeds ``cutoff`` (the distance is
    then above ``cutoff`` too); None when only the exact value will do (another lane kind, or a
    position next to ``wrap_to_pi``'s jump on a bend, where ``s`` jumps by a full circle).
    """
    if kind == 0:  # straight
        sx, sy, d0, d1, l0, l1, length, lh, _ = kc
        dx, dy = px - sx, py - sy
        r = abs(dx * l0 + dy * l1)
        if r > cutoff:
            return math.inf
        sl = dx * d0 + dy * d1
        return r + max(sl - length, 0.0) + max(-sl, 0.0) + abs((h - lh + _PI) % _TWO_PI - _PI)
    if kind == 1:  # circular
        cx, cy, radius, sp, direction, length, quarter, _ = kc
        dx, dy = px - cx, py - cy
        r = abs(radius - math.hypot(dx, dy))
        if r > cutoff:
            return math.inf
        w = (math.atan2(dy, dx) - sp + _PI) % _TWO_PI
        if w < _MARGIN or w > _TWO_PI - _MARGIN:
            return None
        sl = direction * (w - _PI) * radius
        psi = direction * sl / radius + sp + quarter
        return r + max(sl - length, 0.0) + max(-sl, 0.0) + abs((h - psi + _PI) % _TWO_PI - _PI)
    return None


def pick_closest(c: _Candidates, position, heading) -> int:
    """``int(np.argmin([lane.distance_with_heading(position, heading) for lane in c.lanes]))``, exactly.

    Why it is exact: every candidate gets a plain-float bound ``A`` (:func:`lane_bound`, within
    ``_MARGIN`` of the exact distance ``D``), from ``c.order[0]`` on. A candidate whose ``A``
    exceeds the smallest ``A`` by more than ``2 * _MARGIN`` has ``D`` strictly above that lane's
    ``D``, so it cannot be the argmin (nor tie with it); a candidate whose lateral term alone
    exceeds the best ``A`` so far by ``2 * _MARGIN`` is dropped the same way without finishing its
    bound. The exact distances of the remaining candidates (usually one, which then needs none)
    decide, in the original order, with np.argmin's first-index rule. A candidate without a bound,
    or a NaN anywhere, is measured exactly.
    """
    if heading is None:
        return int(np.argmin([lane.distance_with_heading(position, heading) for lane in c.lanes]))
    px, py, h = float(position[0]), float(position[1]), float(heading)
    n = len(c.idx)
    bounds: list = [None] * n
    best = math.inf
    consts = c.consts
    for k in c.order:
        kind, kc = consts[k]
        a = lane_bound(kind, kc, px, py, h, best + 2 * _MARGIN)
        if a is None:
            continue
        if a != a:  # NaN: measure everything
            bounds = [None] * n
            break
        bounds[k] = a
        best = min(best, a)
    limit = best + 2 * _MARGIN
    keep = [k for k in range(n) if bounds[k] is None or bounds[k] <= limit]
    if len(keep) == 1:
        return keep[0]
    d = [c.lanes[k].distance_with_heading(position, heading) for k in keep]
    return keep[int(np.argmin(d))]


class FastRoadNetwork(RoadNetwork):
    """highway-env's ``RoadNetwork`` with ``get_closest_lane_index`` pruned by :func:`pick_closest`.

    Same candidates (every lane, in graph order), same argmin; used when a vehicle is created.
    """

    def get_closest_lane_index(self, position, heading=None):
        c = getattr(self, "_nli_all", None)
        count = sum(len(lanes) for tos in self.graph.values() for lanes in tos.values())
        if c is None or len(c.idx) != count:  # (lanes added since: rebuild)
            idx = [(a, b, i) for a, tos in self.graph.items() for b, lanes in tos.items() for i in range(len(lanes))]
            c = self._nli_all = _Candidates(idx, [self.graph[a][b][i] for a, b, i in idx])
        return c.idx[pick_closest(c, position, heading)]


class NeighbourLaneLookup:
    """The vehicle's lane, found among the lanes of this, the previous and the next edge.

    highway-env measures every lane of the network at every physics step; on a closed track the
    lane can only be on this, the previous or the next edge, so only those are measured (the
    argmin of ``distance_with_heading`` over them, first index on ties, as ``np.argmin``).

    The argmin itself is :func:`pick_closest` (exact, pruned), the current lane measured first.
    """

    def on_state_update(self) -> None:
        road = self.road
        if not road:
            return
        fc = getattr(road, "_nli_fast_candidates", None)
        if fc is None:
            fc = road._nli_fast_candidates = fast_candidates(road.network)
        c = fc.get(self.lane_index) if self.lane_index is not None else None
        if c is None:  # not on a closed track's edge: highway-env's search over every lane
            super().on_state_update()
            return
        k = pick_closest(c, self.position, self.heading)
        self.lane_index = c.idx[k]
        self.lane = c.lanes[k]


def kinematic_step(vehicle, dt: float) -> None:
    """highway-env's ``Vehicle.step`` (the kinematic bicycle), with the position update in scalars.

    highway-env computes ``v = speed * np.array([cos, sin])`` and ``position += v * dt``: elementwise
    products and sums, which are the same IEEE operations on scalars, written back into the same
    array. The ``np.tan`` / ``np.arctan`` / ``np.cos`` / ``np.sin`` calls are highway-env's.
    """
    vehicle.clip_actions()
    delta_f = vehicle.action["steering"]
    beta = np.arctan(1 / 2 * np.tan(delta_f))
    hb = vehicle.heading + beta
    speed = vehicle.speed
    p = vehicle.position
    p[0] = p[0] + (speed * np.cos(hb)) * dt
    p[1] = p[1] + (speed * np.sin(hb)) * dt
    if vehicle.impact is not None:
        vehicle.position += vehicle.impact
        vehicle.crashed = True
        vehicle.impact = None
    vehicle.heading += vehicle.speed * np.sin(beta) / (vehicle.LENGTH / 2) * dt
    vehicle.speed += vehicle.action["acceleration"] * dt
    vehicle.on_state_update()


class FastVehicleMixin:
    """For a highway-env ``Vehicle``: ``step`` as :func:`kinematic_step`, and a cheaper collision pre-check."""

    def step(self, dt: float) -> None:
        kinematic_step(self, dt)

    def _is_colliding(self, other, dt):
        """highway-env's spherical pre-check, decided in plain floats when the answer is clear.

        highway-env returns "no collision" when ``norm(other - self) > (diag + diag') / 2 + speed * dt``;
        a plain-float distance beyond that by ``_MARGIN`` is certainly beyond it, and gives the
        same answer. Close pairs go through highway-env's own test.
        """
        p, q = self.position, other.position
        limit = (self.diagonal + other.diagonal) / 2 + self.speed * dt
        if math.hypot(float(q[0]) - float(p[0]), float(q[1]) - float(p[1])) > limit + _MARGIN:
            return False, False, np.zeros(2)
        return super()._is_colliding(other, dt)


class FastIDMMixin(FastVehicleMixin):
    """highway-env's ``IDMVehicle`` decisions with ``np.clip`` on scalars replaced by ``_clip``.

    ``act``, ``steering_control`` and ``acceleration`` are highway-env's code line for line;
    only the clips (pure selections) changed. Every other operation, numpy call and its operand
    order is as in highway-env 1.12 (``highway_env/vehicle/behavior.py``, ``controller.py``).
    """

    def step(self, dt: float) -> None:
        """``IDMVehicle.step``: the decision timer, then the kinematics (:func:`kinematic_step`)."""
        self.timer += dt
        kinematic_step(self, dt)

    def act(self, action=None):
        if self.crashed:
            return
        action = {}
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        action["steering"] = self.steering_control(self.target_lane_index)
        action["steering"] = _clip(action["steering"], -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        action["acceleration"] = self.acceleration(
            ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle
        )
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            target_idm_acceleration = self.acceleration(
                ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle
            )
            action["acceleration"] = min(action["acceleration"], target_idm_acceleration)
        action["acceleration"] = _clip(action["acceleration"], -self.ACC_MAX, self.ACC_MAX)
        Vehicle.act(self, action)

    def steering_control(self, target_lane_index) -> float:
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = target_lane.local_coordinates(self.position)
        lane_next_coords = lane_coords[0] + self.speed * self.TAU_PURSUIT
        lane_future_heading = target_lane.heading_at(lane_next_coords)
        lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
        heading_command = np.arcsin(_clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(_clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1))
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        steering_angle = _clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE)
        return float(steering_angle)

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            ego_target_speed = _clip(ego_target_speed, 0, ego_vehicle.lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - np.power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(ego_target_speed)), self.DELTA)
        )
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            acceleration -= self.COMFORT_ACC_MAX * np.power(
                self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d), 2
            )
        return acceleration
