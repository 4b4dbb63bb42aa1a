"""The paper's action ``[steer, throttle, brake]`` mapped onto highway-env's vehicle controls.

highway-env's kinematic bicycle takes an acceleration (m/s^2) and a front-wheel angle (rad). A car
with no throttle should coast down, so the map adds a linear drag: at a steady throttle ``u`` the
speed settles at ``u * accel_max / drag`` (10 m/s at full throttle with the defaults, so the
reward's target 6 m/s sits at throttle 0.6 and the coach's ``throttle += 0.15`` is +1.5 m/s).
Full steer is CARLA's 70 degree wheel angle, so the taxonomy's ``steer = 0.3`` (racetrack profile)
is 21 degrees: enough for the racetrack's 15 m bends at the target speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nli_taxonomy import instruction
from nli_taxonomy.config_base import ConfigBase
from rl_eval.exact_clip import clip_elementwise

ACTION_LOW = instruction.ACTION_LOW.astype(np.float32)
"""the taxonomy's action box as the env's float32 ``Box`` bounds"""
ACTION_HIGH = instruction.ACTION_HIGH.astype(np.float32)
_BOX = tuple(zip(ACTION_LOW.tolist(), ACTION_HIGH.tolist()))
"""(low, high) per component, as floats"""


def _in_box(action) -> tuple[float, float, float]:
    """``np.clip(action, ACTION_LOW, ACTION_HIGH)`` for one action, in scalars (clip_elementwise picks what np.clip
    picks): the env clips once a step and the action map at every physics frame, where np.clip's machinery costs
    more than the rest of the work."""
    (s_lo, s_hi), (t_lo, t_hi), (b_lo, b_hi) = _BOX
    steer, throttle, brake = action
    return (
        clip_elementwise(float(steer), s_lo, s_hi),
        clip_elementwise(float(throttle), t_lo, t_hi),
        clip_elementwise(float(brake), b_lo, b_hi),
    )


@dataclass(frozen=True)
class ActionMap(ConfigBase):
    """How ``[steer, throttle, brake]`` becomes (acceleration m/s^2, steering rad)."""

    steer_max_rad: float = math.radians(70.0)
    """wheel angle at steer = +-1: CARLA's default car (the paper's simulator) turns its wheels 70 degrees"""
    accel_max_mps2: float = 4.0
    """acceleration at full throttle, standing still"""
    brake_max_mps2: float = 6.0
    """deceleration at full brake"""
    drag_per_s: float = 0.4
    """linear drag coefficient: deceleration = drag * speed"""

    def clip(self, action: np.ndarray) -> np.ndarray:
        """Clip to the valid box: steer in [-1, 1], throttle and brake in [0, 1] (float64)."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape == (len(_BOX),):  # one action, as the env steps it
            return np.array(_in_box(a.tolist()))
        return np.clip(a, ACTION_LOW, ACTION_HIGH)

    def controls(self, action: np.ndarray, speed_mps: float) -> tuple[float, float]:
        """(acceleration, steering) for a (clipped) action at the current speed.

        >>> ActionMap().controls(np.array([0.0, 0.6, 0.0]), 6.0)
        (0.0, 0.0)
        """
        steer, throttle, brake = _in_box(action)  # = self.clip(action)
        accel = throttle * self.accel_max_mps2 - self.drag_per_s * speed_mps
        if speed_mps > 0:  # the env clamps the speed at 0: brakes never drive the car backwards
            accel -= brake * self.brake_max_mps2
        accel = round(accel, 12)
        return accel, round(steer * self.steer_max_rad, 12)
