"""The three driving tasks on highway-env's racetrack, with the paper's reward and action space.

* ``lane_following``: the empty track, a short episode (20 s) through the first bends; success =
  the episode ends without leaving the road.
* ``full_lap``: the empty track, one lap (348 m); the episode ends when the lap is done or after
  ``1.4 x`` the time a lap takes at the target speed. Lap completion % is the paper's P.
* ``avoidance``: the full lap with other (IDM) vehicles; success = no collision.

Actions are the paper's ``[steer, throttle, brake]`` (:mod:`rl_eval.actions`), the reward is the
paper's (:mod:`rl_eval.reward`), the observation is a numpy kinematic vector
(:mod:`rl_eval.envs.observation`). The control rate is the paper's 10 Hz.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import numpy as np
from highway_env.envs.racetrack_env import RacetrackEnv
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from nli_taxonomy.config_base import ConfigBase
from rl_eval.actions import ACTION_HIGH, ACTION_LOW, ActionMap
from rl_eval.envs.fast_observation import FastLaneObservation
from rl_eval.envs.fast_road import (
    FastIDMMixin,
    FastVehicleMixin,
    NeighbourLaneLookup,
    accelerate_road,
    matches_stock,
)
from rl_eval.envs.fast_track import FastTrack
from rl_eval.envs.observation import LaneObservation
from rl_eval.envs.track import Track
from rl_eval.reward import RewardFunction, RewardParams

TASKS = ("lane_following", "full_lap", "avoidance")


def _no_observation() -> None:
    return None


class PlainTrackVehicle(NeighbourLaneLookup, Vehicle):
    """The ego car (highway-env's kinematic bicycle) with the cheap lane lookup."""


class PlainTrackIDMVehicle(NeighbourLaneLookup, IDMVehicle):
    """Other traffic (highway-env's IDM + MOBIL driver) with the cheap lane lookup."""


class TrackVehicle(FastVehicleMixin, PlainTrackVehicle):
    """:class:`PlainTrackVehicle` with :mod:`rl_eval.envs.fast_road`'s exact fast step and collision check."""


class TrackIDMVehicle(FastIDMMixin, PlainTrackIDMVehicle):
    """:class:`PlainTrackIDMVehicle` with :mod:`rl_eval.envs.fast_road`'s exact fast decisions and step."""


@dataclass(frozen=True)
class TaskConfig(ConfigBase):
    """Everything that defines a task; recorded with every run."""

    task: str = "full_lap"
    """one of lane_following, full_lap, avoidance"""
    policy_hz: int = 10
    """control rate (the paper: 10 Hz)"""
    simulation_hz: int = 20
    """physics rate (an integer multiple of policy_hz)"""
    episode_s: float | None = None
    """episode time limit; None = the task default (20 s lane following, 1.4 laps-at-target-speed otherwise)"""
    other_vehicles: int | None = None
    """other vehicles on the track; None = task default (0, or 3 for avoidance)"""
    start_speed_mps: float = 4.0
    """initial speed of the ego car"""
    reward: RewardParams = field(default_factory=RewardParams)
    actions: ActionMap = field(default_factory=ActionMap)

    def validate(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"TaskConfig.task: unknown task {self.task!r}; expected one of {TASKS}")
        if self.simulation_hz % self.policy_hz:
            raise ValueError(
                f"TaskConfig: simulation_hz ({self.simulation_hz}) must be a multiple of policy_hz ({self.policy_hz})"
            )

    @property
    def n_other(self) -> int:
        if self.other_vehicles is not None:
            return self.other_vehicles
        return 3 if self.task == "avoidance" else 0


class RacetrackTaskEnv(RacetrackEnv):
    """highway-env's racetrack with the paper's action space, reward, terminals and a numpy observation.

    ``info`` carries what the coach and the metrics need: ``speed``, ``lateral_m``, ``heading_error_rad``,
    ``progress`` (fraction of a lap), ``reward_features`` (r_s, r_d, r_o), ``terminal`` (reason or None),
    ``crashed``, ``on_road``.

    >>> env = RacetrackTaskEnv(TaskConfig(task="lane_following"))
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape == env.observation_space.shape
    True
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    fast_paths: bool | None = None
    """the exact fast paths (same numbers, bit for bit, checked by tests/test_env_speed_identity.py):
    the road, its lanes and the vehicles as :mod:`rl_eval.envs.fast_road`'s classes,
    :mod:`rl_eval.envs.fast_observation`'s observation, :mod:`rl_eval.envs.fast_track`'s track, no
    throw-away highway-env observation in ``reset``. False = the plain objects. None (default) =
    on while the code they replicate is the checked one (:func:`~rl_eval.envs.fast_road.matches_stock`)."""
    ego_class: type[Vehicle] | None = None
    """the ego's class; None = TrackVehicle (PlainTrackVehicle without the fast paths)"""
    traffic_class: type[IDMVehicle] | None = None
    """the other vehicles' class; None = TrackIDMVehicle (PlainTrackIDMVehicle without the fast paths)"""

    def __init__(self, task: TaskConfig | str | None = None, render_mode: str | None = None, **overrides: Any) -> None:
        if task is None or isinstance(task, str):
            task = TaskConfig(task=task or "full_lap")
        if overrides:
            task = replace(task, **overrides)
        self.task = task
        if self.fast_paths is None:
            self.fast_paths = matches_stock()
        self.reward_fn = RewardFunction(task.reward)
        obs_class = FastLaneObservation if self.fast_paths else LaneObservation
        self.obs_builder = obs_class(d_max_m=task.reward.d_max_m, speed_scale_mps=task.reward.s_max_mps)
        config = {
            "observation": {"type": "Kinematics", "vehicles_count": 3},
            "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
            "simulation_frequency": task.simulation_hz,
            "policy_frequency": task.policy_hz,
            "other_vehicles": task.n_other,
            "duration": 10_000,
            "render_agent": True,
            "offscreen_rendering": True,
        }
        self.track: Track | None = None
        self._stopped_steps = 0
        self._last_action = np.zeros(3)
        self._progress_total = 0.0
        self._last_progress_m = 0.0
        self.t = 0
        self._skip_stock_observation = False
        super().__init__(config=config, render_mode=render_mode)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(self.obs_builder.size,), dtype=np.float32)
        self.action_space = gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)

    # --- spaces: highway-env redefines them on reset; ours are fixed -----------------------------
    def define_spaces(self) -> None:
        super().define_spaces()
        if hasattr(self, "obs_builder"):
            self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(self.obs_builder.size,), dtype=np.float32)
            self.action_space = gym.spaces.Box(ACTION_LOW, ACTION_HIGH, dtype=np.float32)
        if getattr(self, "_skip_stock_observation", False):
            # highway-env's reset builds its (pandas) Kinematics observation only to hand it to
            # _info, which ignores it; ours comes from obs_builder. Observing has no side effect
            # (no RNG draw for the "sorted" order), so skipping it changes nothing but the time.
            self.observation_type.observe = _no_observation

    @property
    def episode_steps(self) -> int:
        """Steps in one episode (time limit)."""
        if self.task.episode_s is not None:
            s = self.task.episode_s
        elif self.task.task == "lane_following":
            s = 20.0
        else:
            s = 1.4 * 348.3 / self.task.reward.s_target_mps  # a lap at target speed, with margin
        return int(round(s * self.task.policy_hz))

    def _make_road(self) -> None:
        super()._make_road()
        if self.fast_paths:
            accelerate_road(self.road)

    def _make_vehicles(self) -> None:
        rng = self.np_random
        lane_index = ("a", "b", int(rng.integers(2)))
        ego_class = self.ego_class or (TrackVehicle if self.fast_paths else PlainTrackVehicle)
        traffic_class = self.traffic_class or (TrackIDMVehicle if self.fast_paths else PlainTrackIDMVehicle)
        ego = ego_class.make_on_lane(
            self.road, lane_index, longitudinal=float(rng.uniform(20, 50)), speed=self.task.start_speed_mps
        )
        ego.MAX_SPEED = 15.0
        self.controlled_vehicles = [ego]
        self.road.vehicles.append(ego)
        placed = 0
        tries = 0
        while placed < self.task.n_other and tries < 50:
            tries += 1
            idx = self.road.network.random_lane_index(rng)
            lane = self.road.network.get_lane(idx)
            v = traffic_class.make_on_lane(
                self.road, idx, longitudinal=float(rng.uniform(0, lane.length)), speed=3.0 + float(rng.uniform(0, 2.0))
            )
            v.target_speed = 3.0 + float(
                rng.uniform(0, 2.0)
            )  # slower than the ego's target: it must be passed or followed
            if all(np.linalg.norm(v.position - o.position) > 20 for o in self.road.vehicles):
                self.road.vehicles.append(v)
                placed += 1

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._skip_stock_observation = self.fast_paths
        try:
            super().reset(seed=seed, options=options)
        finally:
            self._skip_stock_observation = False
            self.observation_type.__dict__.pop("observe", None)  # observe() works again after reset
        if self.track is None:
            self.track = (FastTrack if self.fast_paths else Track).from_network(self.road.network)
        self.track.reset()
        self.obs_builder.features_range = None
        self._stopped_steps = 0
        self._last_action = np.zeros(3)
        self.t = 0
        pose = self.track.pose(self.vehicle.position, self.vehicle.heading)
        self._pose = pose
        self._start_progress_m = pose.progress_m
        self._last_progress_m = pose.progress_m
        self._progress_total = 0.0
        obs = self.obs_builder.observe(self, pose, self._last_action)
        return obs, self._make_info(pose, None, np.zeros(3))

    def step(self, action):
        a = self.task.actions.clip(np.asarray(action, dtype=np.float64).reshape(3))
        ego = self.vehicle
        frames = self.task.simulation_hz // self.task.policy_hz
        dt = 1.0 / self.task.simulation_hz
        for _ in range(frames):
            accel, steering = self.task.actions.controls(a, ego.speed)
            ego.act({"acceleration": accel, "steering": steering})
            self.road.act()
            self.road.step(dt)
            if ego.speed < 0:
                ego.speed = 0.0
            self.steps += 1
        self.time += 1.0 / self.task.policy_hz
        self.t += 1
        self._last_action = a
        pose = self.track.pose(ego.position, ego.heading)
        self._pose = pose
        dp = pose.progress_m - self._last_progress_m
        if dp < -self.track.length_m / 2:
            dp += self.track.length_m
        elif dp > self.track.length_m / 2:
            dp -= self.track.length_m
        self._progress_total += dp
        self._last_progress_m = pose.progress_m

        self._stopped_steps = self._stopped_steps + 1 if ego.speed < self.task.reward.stopped_speed_mps else 0
        terminal = None
        if ego.crashed:
            terminal = "collision"
        elif not ego.on_road:
            terminal = "offroad"
        elif self._stopped_steps >= self.task.reward.stopped_timeout_s * self.task.policy_hz:
            terminal = "stopped"
        lap_done = self.task.task != "lane_following" and self._progress_total >= self.track.length_m
        reward, feats = self.reward_fn(ego.speed, pose.lateral_m, pose.heading_error_rad, terminal)
        truncated = terminal is None and (lap_done or self.t >= self.episode_steps)
        obs = self.obs_builder.observe(self, pose, a)
        info = self._make_info(pose, terminal, feats)
        info["lap_done"] = bool(lap_done)
        return obs, float(reward), terminal is not None, bool(truncated), info

    def _make_info(self, pose, terminal, feats) -> dict:
        return {
            "speed": float(self.vehicle.speed),
            "lateral_m": float(pose.lateral_m),
            "heading_error_rad": float(pose.heading_error_rad),
            "progress": float(max(self._progress_total, 0.0) / self.track.length_m),
            "reward_features": np.asarray(feats, dtype=np.float64),
            "terminal": terminal,
            "crashed": bool(self.vehicle.crashed),
            "on_road": bool(self.vehicle.on_road),
        }

    def road_ahead(self, distances_m=(5.0, 10.0, 20.0)) -> np.ndarray:
        """The road's heading change (rad) at each distance ahead: the coach's 'upcoming curvature'."""
        return self.track.heading_ahead(self._pose, np.asarray(distances_m))

    def lead_vehicle(self) -> tuple[float, float]:
        """(gap m, closing speed m/s) to the nearest vehicle ahead in the ego's lane; (inf, 0) when none within 40 m.

        The closing speed is the ego's speed minus the lead's along the ego's heading (> 0: catching up),
        what a coach judges a time to collision by: ``gap / closing``.
        """
        best, closing = np.inf, 0.0
        ego = self.vehicle
        fwd_dir = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        for v in self.road.vehicles:
            if v is ego:
                continue
            d = v.position - ego.position
            dist = float(np.hypot(*d))
            if dist > 40:
                continue
            fwd = d @ fwd_dir
            lat = abs(-d[0] * np.sin(ego.heading) + d[1] * np.cos(ego.heading))
            if fwd > 0 and lat < 3.0 and fwd < best:
                best = float(fwd)
                closing = float(ego.speed - v.speed * np.cos(v.heading - ego.heading))
        return best, closing
