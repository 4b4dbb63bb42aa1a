"""A numpy kinematic observation: highway-env's ``Kinematics`` features without pandas, plus lane features.

highway-env builds its ``KinematicObservation`` through pandas DataFrames, which is most of a
racetrack step's cost (the issue measured 87%). :func:`kinematics_features` computes the same
numbers (same vehicles, same order, same normalisation and clipping) with numpy arrays; a test
checks equality on the same state. :class:`LaneObservation` appends what a driver needs on a
track and highway-env does not expose: lane offset, heading error, speed and the bends ahead.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

KINEMATIC_FEATURES = ("presence", "x", "y", "vx", "vy", "cos_h", "sin_h")
LOOKAHEAD_M = (5.0, 10.0, 15.0, 20.0, 30.0)


def _vehicle_row(v, features: tuple[str, ...]) -> list[float]:
    vals = {
        "presence": 1.0,
        "x": v.position[0],
        "y": v.position[1],
        "vx": v.velocity[0],
        "vy": v.velocity[1],
        "heading": v.heading,
        "cos_h": np.cos(v.heading),
        "sin_h": np.sin(v.heading),
    }
    try:
        return [float(vals[f]) for f in features]
    except KeyError as e:
        raise ValueError(f"kinematics_features: unsupported feature {e.args[0]!r}; supported: {sorted(vals)}") from None


def default_features_range(env) -> dict[str, list[float]]:
    """highway-env's default normalisation ranges (``KinematicObservation.normalize_obs``)."""
    from highway_env.road.lane import AbstractLane
    from highway_env.vehicle.kinematics import Vehicle

    side_lanes = env.road.network.all_side_lanes(env.vehicle.lane_index)
    return {
        "x": [-5.0 * Vehicle.MAX_SPEED, 5.0 * Vehicle.MAX_SPEED],
        "y": [-AbstractLane.DEFAULT_WIDTH * len(side_lanes), AbstractLane.DEFAULT_WIDTH * len(side_lanes)],
        "vx": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
        "vy": [-2 * Vehicle.MAX_SPEED, 2 * Vehicle.MAX_SPEED],
    }


def kinematics_features(
    env,
    features: tuple[str, ...] = KINEMATIC_FEATURES,
    vehicles_count: int = 3,
    features_range: dict[str, list[float]] | None = None,
    see_behind: bool = False,
    clip: bool = True,
) -> np.ndarray:
    """Same array as ``KinematicObservation(env, features, vehicles_count, absolute=False,
    order="sorted", normalize=True).observe()``, shape ``(vehicles_count, len(features))``."""
    ego = env.vehicle
    rows = [_vehicle_row(ego, features)]
    others = env.road.close_objects_to(
        ego, env.PERCEPTION_DISTANCE, count=vehicles_count - 1, see_behind=see_behind, sort=True
    )
    if others:
        origin = np.array(_vehicle_row(ego, features))
        rel = np.array([f in ("x", "y", "vx", "vy") for f in features])
        for v in others[-vehicles_count + 1 :]:
            r = np.array(_vehicle_row(v, features))
            r[rel] -= origin[rel]
            rows.append(list(r))
    obs = np.asarray(rows, dtype=np.float64)
    fr = features_range if features_range is not None else default_features_range(env)
    for name, (lo, hi) in fr.items():
        if name in features:
            c = features.index(name)
            obs[:, c] = -1.0 + 2.0 * (obs[:, c] - lo) / (hi - lo)
            if clip:
                obs[:, c] = np.clip(obs[:, c], -1.0, 1.0)
    if obs.shape[0] < vehicles_count:
        obs = np.vstack([obs, np.zeros((vehicles_count - obs.shape[0], len(features)))])
    return obs.astype(np.float32)


@dataclass
class LaneObservation:
    """Flat observation: Kinematics block (vehicles_count x features) + lane features.

    Lane features: lateral offset / d_max, sin and cos of the heading error, speed / s_max,
    sin of the road's heading change at each of ``lookahead_m``, last steer and throttle.
    """

    vehicles_count: int = 3
    features: tuple[str, ...] = KINEMATIC_FEATURES
    lookahead_m: tuple[float, ...] = LOOKAHEAD_M
    d_max_m: float = 2.5
    speed_scale_mps: float = 8.0
    features_range: dict[str, list[float]] | None = field(default=None)

    @property
    def size(self) -> int:
        return self.vehicles_count * len(self.features) + 4 + len(self.lookahead_m) + 2

    def observe(self, env, pose, last_action: np.ndarray) -> np.ndarray:
        if self.features_range is None:
            self.features_range = default_features_range(env)
        kin = kinematics_features(env, self.features, self.vehicles_count, self.features_range)
        ahead = env.track.heading_ahead(pose, np.asarray(self.lookahead_m))
        lane = np.concatenate(
            [
                [
                    np.clip(pose.lateral_m / self.d_max_m, -3.0, 3.0),
                    np.sin(pose.heading_error_rad),
                    np.cos(pose.heading_error_rad),
                    env.vehicle.speed / self.speed_scale_mps,
                ],
                np.sin(ahead),
                np.asarray(last_action[:2], dtype=np.float64),
            ]
        )
        return np.concatenate([kin.ravel(), lane]).astype(np.float32)
