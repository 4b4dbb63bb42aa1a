"""Training hooks in the style of stable-baselines3's ``BaseCallback``: what runs beside a trainer.

A trainer (PPO, Deep COACH, the SB3 baselines) calls one :class:`Callback` at three points:

* ``on_training_start(learner)``: once, before the first rollout; ``learner`` has
  ``policy(deterministic, seed)`` (an :class:`~rl_eval.algos.agent.Agent`, which also has ``mean_policy()``, or
  the SB3 adapter);
* ``on_rollout_start(epoch)``: before each rollout of ``num_steps`` env steps (the coach's schedule);
* ``on_update_end(log)``: after each rollout's update, with its :class:`~rl_eval.algos.ppo.RolloutLog`
  (the learning curve). SB3's ``on_rollout_end`` comes before the update; this one after it, so a callback
  sees the updated policy and the update's statistics.

Every hook does nothing by default; :class:`CallbackList` calls several in order. The coach's on/off schedule
is one (:class:`rl_eval.coach.CoachSchedule`), the harness's learning curve another
(:class:`rl_eval.experiment.LearningCurve`).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any


class Callback:
    """Hooks a trainer calls; subclass and override the ones you need."""

    def on_training_start(self, learner: Any) -> None:
        """Once, before the first rollout."""

    def on_rollout_start(self, epoch: int) -> None:
        """Before rollout ``epoch`` (0-based) collects its env steps."""

    def on_update_end(self, log: Any) -> None:
        """After rollout ``log.epoch``'s update, with its statistics."""


class CallbackList(Callback):
    """Several callbacks, called in the order given (the schedule before the curve that reads it)."""

    def __init__(self, callbacks: Iterable[Callback | None]) -> None:
        self.callbacks = [c for c in callbacks if c is not None]

    def on_training_start(self, learner: Any) -> None:
        for c in self.callbacks:
            c.on_training_start(learner)

    def on_rollout_start(self, epoch: int) -> None:
        for c in self.callbacks:
            c.on_rollout_start(epoch)

    def on_update_end(self, log: Any) -> None:
        for c in self.callbacks:
            c.on_update_end(log)
