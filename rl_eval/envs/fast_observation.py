"""The task observation (:class:`~rl_eval.envs.observation.LaneObservation`), bit for bit, in less time.

:func:`~rl_eval.envs.observation.kinematics_features` builds a dict of eight features per vehicle
(two ``cos`` and two ``sin`` calls each), numpy rows, masks and a column loop; the same float64
numbers come out of one ``cos`` / ``sin`` per vehicle and plain float arithmetic, because every
step there is an elementwise IEEE operation (``-``, ``*``, ``/``, a clip), which numpy and Python
round the same way. What numpy computes beyond that (``np.cos``, ``np.sin``, the track's heading
lookahead) stays numpy's; the lookahead depends only on the pose's (lane, sample), so it is
memoised on those. ``tests/test_env_speed_identity.py`` compares the result with
``LaneObservation`` on every step.
"""

from __future__ import annotations

import math

import numpy as np

from rl_eval.envs.fast_road import _clip
from rl_eval.envs.observation import KINEMATIC_FEATURES, LaneObservation, default_features_range

_MARGIN = 1e-6


def _close(q: np.ndarray, p: np.ndarray, px: float, py: float, limit: float) -> bool:
    """``np.linalg.norm(q - p) < limit``; decided in plain floats unless within ``_MARGIN`` of the limit."""
    d = math.hypot(float(q[0]) - px, float(q[1]) - py)
    if d < limit - _MARGIN:
        return True
    if d > limit + _MARGIN:
        return False
    return bool(np.linalg.norm(q - p) < limit)


def close_objects_to(road, vehicle, distance: float, count: int | None, see_behind: bool) -> list:
    """highway-env's ``Road.close_objects_to(vehicle, distance, count, see_behind, sort=True)``, same list.

    The distance test is decided in plain floats when it is clear by ``_MARGIN`` (else by
    ``np.linalg.norm`` as highway-env); the filters, the stable sort and its key are highway-env's.
    """
    p = vehicle.position
    px, py = float(p[0]), float(p[1])
    out = []
    for v in road.vehicles:
        if v is vehicle:
            continue
        if not _close(v.position, p, px, py, distance):
            continue
        if see_behind or -2 * vehicle.LENGTH < vehicle.lane_distance_to(v):
            out.append(v)
    for o in road.objects:
        if _close(o.position, p, px, py, distance) and -2 * vehicle.LENGTH < vehicle.lane_distance_to(o):
            out.append(o)
    out = sorted(out, key=lambda o: abs(vehicle.lane_distance_to(o)))
    if count is not None:
        out = out[:count]
    return out


class FastLaneObservation(LaneObservation):
    """:class:`LaneObservation` with the same output array, computed with less overhead.

    Only the default kinematic features and normalisation ranges take the fast path; anything
    else is :class:`LaneObservation`'s own code.
    """

    def observe(self, env, pose, last_action: np.ndarray) -> np.ndarray:
        if self.features_range is None:
            self.features_range = default_features_range(env)
        if tuple(self.features) != KINEMATIC_FEATURES or set(self.features_range) != {"x", "y", "vx", "vy"}:
            return super().observe(env, pose, last_action)
        # one cast of the float64 values: the same float32s as LaneObservation's two (float64 -> float32 -> float64 is exact)
        return np.array(self.values(env, pose, last_action), dtype=np.float64).astype(np.float32)

    def values(self, env, pose, last_action: np.ndarray) -> list[float]:
        """The observation's float64 values (before the float32 cast), default features only."""
        if self.features_range is None:
            self.features_range = default_features_range(env)
        kin = self._kinematics(env, self.features_range)
        owner = (env.track, tuple(self.lookahead_m))
        if getattr(self, "_ahead_owner", None) != owner:
            self._ahead, self._ahead_owner = {}, owner  # sin(heading ahead) per (lane, sample) of this track
        key = (pose.lane, pose.index)
        sin_ahead = self._ahead.get(key)
        if sin_ahead is None:
            sin_ahead = self._ahead[key] = np.sin(env.track.heading_ahead(pose, np.asarray(self.lookahead_m))).tolist()
        la = np.asarray(last_action[:2], dtype=np.float64)
        lane = [
            _clip(pose.lateral_m / self.d_max_m, -3.0, 3.0),
            np.sin(pose.heading_error_rad),
            np.cos(pose.heading_error_rad),
            env.vehicle.speed / self.speed_scale_mps,
        ]
        return kin + lane + sin_ahead + la.tolist()

    def _kinematics(self, env, fr) -> list[float]:
        """``kinematics_features(env, KINEMATIC_FEATURES, vehicles_count, fr).ravel()`` as float64 values."""
        ego = env.vehicle
        n = self.vehicles_count
        others = close_objects_to(env.road, ego, env.PERCEPTION_DISTANCE, n - 1, see_behind=False)
        rows = [_row(ego)]
        if others:
            o = rows[0]
            for v in others[-n + 1 :]:
                r = _row(v)
                rows.append([r[0], r[1] - o[1], r[2] - o[2], r[3] - o[3], r[4] - o[4], r[5], r[6]])
        cols = ((1, fr["x"]), (2, fr["y"]), (3, fr["vx"]), (4, fr["vy"]))
        out = []
        for r in rows:
            for c, (lo, hi) in cols:
                r[c] = _clip(-1.0 + 2.0 * (r[c] - lo) / (hi - lo), -1.0, 1.0)
            out.extend(r)
        out.extend([0.0] * (len(KINEMATIC_FEATURES) * (n - len(rows))))
        return out


def _row(v) -> list[float]:
    """``presence, x, y, vx, vy, cos_h, sin_h`` as highway-env's ``Vehicle`` defines them.

    ``velocity = speed * [cos h, sin h]`` elementwise: the same products as ``speed * cos``.
    """
    c, s = np.cos(v.heading), np.sin(v.heading)
    p = v.position
    return [1.0, float(p[0]), float(p[1]), float(v.speed * c), float(v.speed * s), float(c), float(s)]
