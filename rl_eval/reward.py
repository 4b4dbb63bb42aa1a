"""The paper's reward (Sec. 4, "NL Instructions for Model Learning"), scaled to highway-env's racetrack.

Non-terminal states combine the speed, deviation and orientation factors r_i with weights beta;
terminal states get a penalty ``r_T``: off the road -50, a collision -100, stopped too long 0.

How the factors combine. The paper's text says the reward "is defined as the multiplication of all
three factors" (following Carla-PPO, whose reward is the product r_s * r_d * r_o), while its
equation prints ``log exp sum beta_i r_i``. We read the two together as the weighted product
``r = exp(sum_i beta_i log r_i) = prod_i r_i ** beta_i``: with beta = (1, 1, 1) it is exactly the
product the text describes, and beta are still "the weights to each reward component" (as
exponents). It also matters in practice: with a weighted *sum*, standing still on the lane centre
earns 2/3 of a perfect step forever, and agents learn to stop before the first bend rather than
risk the -50 off-road penalty (we saw it); with the product a stopped car earns 0.

Speed scaling. The paper's ``s_min, s_target, s_max = 10, 15, 20 km/h`` (2.8, 4.2, 5.6 m/s) suit
CARLA's Town02 streets. highway-env's racetrack has 5 m lanes, bends of 15-25 m radius and a posted
limit of 10 m/s, so we keep the paper's ratios 2 : 3 : 4 and map 10 km/h -> 4 m/s:
``s_min = 4``, ``s_target = 6``, ``s_max = 8`` m/s (a lap of 348 m takes 58 s at the target speed).
``d_max = 2.5 m`` is kept: it is exactly half a racetrack lane. ``a_max = 20 degrees`` is kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from nli_taxonomy.config_base import ConfigBase


@dataclass(frozen=True)
class RewardParams(ConfigBase):
    """Parameters of the paper's reward; speeds in m/s, distances in m, angles in degrees."""

    s_min_mps: float = 4.0
    """below this the speed factor ramps linearly from 0 (paper: 10 km/h, scaled, see module doc)"""
    s_target_mps: float = 6.0
    """the speed factor is 1 between s_min and s_target (paper: 15 km/h)"""
    s_max_mps: float = 8.0
    """the speed factor falls linearly to 0 at s_max and below 0 beyond (paper: 20 km/h)"""
    d_max_m: float = 2.5
    """deviation from the lane centre at which the deviation factor reaches 0 (paper: 2.5 m)"""
    a_max_deg: float = 20.0
    """heading error at which the orientation factor reaches 0 (paper: 20 degrees)"""
    beta: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """exponent weights of (speed, deviation, orientation); the reward model (Dyna) learns them"""
    offroad_penalty: float = -50.0
    """r_T when the car leaves the road"""
    collision_penalty: float = -100.0
    """r_T when the car collides with another vehicle"""
    stopped_penalty: float = 0.0
    """r_T when the car has stood still for ``stopped_timeout_s``"""
    stopped_speed_mps: float = 0.5
    """below this speed the car counts as stopped"""
    stopped_timeout_s: float = 3.0
    """how long the car may stand still before the episode ends"""

    def validate(self) -> None:
        if not 0 < self.s_min_mps < self.s_target_mps < self.s_max_mps:
            raise ValueError(
                f"RewardParams: need 0 < s_min < s_target < s_max, got "
                f"{self.s_min_mps}, {self.s_target_mps}, {self.s_max_mps}"
            )
        if self.d_max_m <= 0 or self.a_max_deg <= 0:
            raise ValueError(f"RewardParams: d_max_m and a_max_deg must be > 0, got {self.d_max_m}, {self.a_max_deg}")
        if len(self.beta) != 3:
            raise ValueError(f"RewardParams.beta: expected 3 weights (speed, deviation, orientation), got {self.beta}")


def speed_factor(speed_mps: float, p: RewardParams) -> float:
    """r_s(s): s/s_min below s_min, 1 up to s_target, then 1 - (s - s_target)/(s_max - s_target).

    >>> speed_factor(6.0, RewardParams())
    1.0
    """
    s = max(float(speed_mps), 0.0)
    if s < p.s_min_mps:
        return s / p.s_min_mps
    if s < p.s_target_mps:
        return 1.0
    return 1.0 - (s - p.s_target_mps) / (p.s_max_mps - p.s_target_mps)


def deviation_factor(deviation_m: float, p: RewardParams) -> float:
    """r_d(d) = max(1 - d/d_max, 0), d the distance from the lane centre."""
    return max(1.0 - abs(float(deviation_m)) / p.d_max_m, 0.0)


def orientation_factor(angle_rad: float, p: RewardParams) -> float:
    """r_o(a) = max(1 - a/a_max, 0), a the angle between car and road (radians in, a_max in degrees)."""
    return max(1.0 - abs(math.degrees(float(angle_rad))) / p.a_max_deg, 0.0)


def reward_features(speed_mps: float, deviation_m: float, angle_rad: float, p: RewardParams) -> np.ndarray:
    """The factor vector (r_s, r_d, r_o) the weights beta combine; the reward model's input."""
    return np.array(
        [speed_factor(speed_mps, p), deviation_factor(deviation_m, p), orientation_factor(angle_rad, p)],
        dtype=np.float64,
    )


def combine(features: np.ndarray, beta: np.ndarray | tuple[float, ...]) -> float:
    """Non-terminal reward ``exp(sum_i beta_i log r_i) = prod_i r_i ** beta_i`` (0 when a factor is 0).

    >>> combine(np.array([1.0, 0.5, 0.5]), (1.0, 1.0, 1.0))
    0.25
    """
    f = np.clip(np.asarray(features, dtype=np.float64), 0.0, None)
    return float(np.prod(np.power(f, np.asarray(beta, dtype=np.float64))))


TERMINAL_REASONS = ("offroad", "collision", "stopped")


def terminal_reward(reason: str, p: RewardParams) -> float:
    """r_T for a terminal reason: ``offroad`` -50, ``collision`` -100, ``stopped`` 0."""
    table = {"offroad": p.offroad_penalty, "collision": p.collision_penalty, "stopped": p.stopped_penalty}
    if reason not in table:
        raise ValueError(f"unknown terminal reason {reason!r}; expected one of {TERMINAL_REASONS}")
    return table[reason]


@dataclass
class RewardFunction:
    """The paper's reward with its parameters; ``__call__`` returns (reward, features)."""

    params: RewardParams = field(default_factory=RewardParams)

    def __call__(
        self, speed_mps: float, deviation_m: float, angle_rad: float, terminal: str | None = None
    ) -> tuple[float, np.ndarray]:
        f = reward_features(speed_mps, deviation_m, angle_rad, self.params)
        if terminal is not None:
            return terminal_reward(terminal, self.params), f
        return combine(f, self.params.beta), f
