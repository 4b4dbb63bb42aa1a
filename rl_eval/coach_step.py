"""The typed contract between the coach's wrapper and the learners: what the coach did at one step.

Gymnasium's ``step`` returns ``info`` as a dict, so the record travels in it under one key,
``info[CoachStep.KEY]``, written by :class:`rl_eval.wrappers.InstructionWrapper` and read with
:meth:`CoachStep.of` by PPO (the ratio change), Dyna (the voice reward at t-g) and Deep COACH::

    obs, reward, terminated, truncated, info = env.step(action)
    coach = CoachStep.of(info)          # CoachStep.NONE when no wrapper is present
    if coach.overridden:                # Algorithm 1, lines 8-10: learn from a_h
        action = coach.human_action
    for r in coach.voice_rewards:       # lines 12-16: r_h refers to the state g steps back
        relabel(step - r.steps_back, r.reward)

The environment's own per-step fields (``speed``, ``lateral_m``, ``reward_features`` ...) stay
plain ``info`` keys, as every gymnasium env has them; :func:`reward_features` reads the one the
reward model needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Mapping

import numpy as np

REWARD_FEATURES_KEY = "reward_features"
"""``info`` key of the env's reward factors (r_s, r_d, r_o) (:mod:`rl_eval.reward`)."""


@dataclass(frozen=True)
class VoiceRewardEvent:
    """One voice reward r_h, meant for the state the coach reacted to, ``steps_back`` steps ago."""

    reward: float
    """r_h in the taxonomy's units (+-30 for great/terrible)"""
    steps_back: int
    """g = lat * fps: measured (speech end to applied) when the instruction is stamped, else the preset"""
    latency_s: float | None
    """the measured latency behind ``steps_back``; ``None`` when the preset was used"""
    text: str = ""
    """what was said"""


@dataclass(frozen=True)
class CoachStep:
    """What the coach did to one env step."""

    overridden: bool = False
    """a voice action replaced the agent's sampled action at this step"""
    human_action: np.ndarray | None = None
    """a_h as the agent learns from it (:meth:`ActionOverride.human_action`); the car executed it clipped"""
    override_subtype: str | None = None
    """the taxonomy subtype whose command is running (``turn_left``, ``stop`` ...)"""
    commanded: tuple[bool, bool, bool] = (False, False, False)
    """which components of ``human_action`` the command set (:attr:`ActionOverride.commanded`); the others
    are the agent's own sample"""
    voice_rewards: tuple[VoiceRewardEvent, ...] = ()
    """voice rewards that landed at this step"""

    KEY: ClassVar[str] = "coach"
    NONE: ClassVar["CoachStep"]

    @classmethod
    def of(cls, info: Mapping[str, Any]) -> "CoachStep":
        """The record in ``info``, or :attr:`NONE` (nothing said) when the env is not wrapped."""
        rec = info.get(cls.KEY)
        if rec is None:
            return cls.NONE
        if not isinstance(rec, CoachStep):
            raise TypeError(f"info[{cls.KEY!r}] must be a CoachStep, got {type(rec).__name__}")
        return rec


CoachStep.NONE = CoachStep()


def reward_features(info: Mapping[str, Any]) -> np.ndarray:
    """The env's reward factors (r_s, r_d, r_o) for this step; zeros when the env has none."""
    f = info.get(REWARD_FEATURES_KEY)
    return np.zeros(3) if f is None else np.asarray(f, dtype=np.float64)
