"""Dyna-PPO: PPO policy learning plus model learning of the reward function's coefficients beta.

The paper's model-based agent learns the reward part of the environment model (the simulator gives
the transitions: "it is not in the interest of this paper"). Our reward model is the paper's
reward with learned weights, ``r_hat = prod_i r_i ** beta_i`` (see :mod:`rl_eval.reward`), i.e.
``log r_hat = beta . log r_i``: beta is fitted by (ridge) least squares in log space on the replay
buffer B of observed (factors, reward) pairs. Policy learning uses the model's rewards; terminal
penalties pass through unchanged.

Voice rewards (Dyna-PPO+NLI, Algorithm 1 lines 12-16): a voice reward r_h heard at step t refers to
the state g = lat * fps steps earlier. It joins the regression as a target for that state's
factors, ``beta* = argmin_beta sum ||r^{t-g} - r_h||`` (with the buffer and a ridge prior, so one
remark tilts beta rather than replaces it; a product of factors cannot go below 0, so negative
targets are floored at ``voice_floor``). The reward at t-g becomes the (scaled) r_h itself, the
rewards from t-g+1 to t are relabeled with beta*, and beta* then holds "until updated by another
human input".

:class:`DynaRewards` is that piece, plugged into PPO's rollout through
:class:`rl_eval.algos.ppo.RolloutRewards`; :func:`train_dyna_ppo` puts the two together.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from nli_taxonomy.config_base import ConfigBase

from rl_eval.algos.agent import Agent
from rl_eval.algos.ppo import PPOConfig, Rollout, train
from rl_eval.coach_step import VoiceRewardEvent


@dataclass
class RewardModelConfig(ConfigBase):
    """The learned reward model."""

    beta_init: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """prior / initial exponent weights of (speed, deviation, orientation)"""
    ridge: float = 0.05
    """strength of the pull towards beta_init"""
    buffer_size: int = 20_000
    """replay buffer B of (factors, reward) pairs"""
    voice_weight: float = 0.2
    """total weight of the voice targets relative to the whole env buffer in the regression"""
    voice_scale: float = 1.0 / 30.0
    """r_h -> reward units: the taxonomy's r_h = +-30 becomes +-1, a perfect step's reward"""
    voice_floor: float = 0.01
    """negative / tiny voice targets become this before the log (the model's reward is >= 0)"""
    voice_direct: bool = True
    """set the reward at t-g to the scaled r_h itself (the regression's target for that state)"""


class LinearRewardModel:
    """r_hat(s) = prod_i r_i ** beta_i, beta by weighted ridge regression of log r on log r_i."""

    EPS = 1e-3  # factors below this carry no information about beta (log -> -inf): skip the sample

    def __init__(self, cfg: RewardModelConfig | None = None) -> None:
        self.cfg = cfg or RewardModelConfig()
        self.beta0 = np.asarray(self.cfg.beta_init, dtype=np.float64)
        self.beta = self.beta0.copy()
        self._X = np.zeros((self.cfg.buffer_size, 3))
        self._y = np.zeros(self.cfg.buffer_size)
        self._n = 0
        self._i = 0
        self._vX: list[np.ndarray] = []
        self._vy: list[float] = []
        self.beta_history: list[list[float]] = [self.beta.tolist()]

    def observe(self, features: np.ndarray, reward: float, terminal: bool) -> None:
        """Add an env transition's (factors, reward) to B (terminal rewards are r_T, not modelled)."""
        f = np.asarray(features, dtype=np.float64)
        if terminal or f.min() < self.EPS or reward < self.EPS:
            return
        self._X[self._i] = np.log(f)
        self._y[self._i] = np.log(reward)
        self._i = (self._i + 1) % self.cfg.buffer_size
        self._n = min(self._n + 1, self.cfg.buffer_size)

    def predict(self, features: np.ndarray) -> np.ndarray | float:
        from rl_eval.reward import combine

        f = np.asarray(features, dtype=np.float64)
        if f.ndim == 1:
            return combine(f, self.beta)
        return np.array([combine(x, self.beta) for x in f])

    def fit(self) -> np.ndarray:
        """beta = argmin mean_B (beta.log x - log r)^2 + w_v mean_voice (...)^2 + ridge |beta - beta0|^2."""
        A = self.cfg.ridge * np.eye(3)
        b = self.cfg.ridge * self.beta0
        if self._n:
            X, y = self._X[: self._n], self._y[: self._n]
            A = A + X.T @ X / self._n
            b = b + X.T @ y / self._n
        if self._vX:
            V, vy = np.asarray(self._vX), np.asarray(self._vy)
            w = self.cfg.voice_weight / len(vy)
            A = A + w * V.T @ V
            b = b + w * V.T @ vy
        # a negative exponent would reward leaving the lane: keep beta >= 0
        self.beta = np.maximum(np.linalg.solve(A, b), 0.0)
        self.beta_history.append(self.beta.tolist())
        return self.beta

    def voice(
        self, features_prev: np.ndarray, r_h: float, window_features: np.ndarray, window_terminal: np.ndarray
    ) -> np.ndarray:
        """Apply a voice reward to the state t-g: refit beta, return relabeled rewards for t-g..t."""
        target = float(r_h) * self.cfg.voice_scale
        f = np.clip(np.asarray(features_prev, dtype=np.float64), self.EPS, None)
        self._vX.append(np.log(f))
        self._vy.append(float(np.log(max(target, self.cfg.voice_floor))))
        self.fit()
        new = np.asarray(self.predict(np.asarray(window_features, dtype=np.float64)), dtype=np.float64)
        if self.cfg.voice_direct:
            new[0] = target
        return new


class DynaRewards:
    """Dyna's model learning inside PPO's rollout (Algorithm 1, lines 11-16; a :class:`RolloutRewards`).

    Every step: the transition joins the buffer B and its reward becomes the model's (terminal
    rewards pass through). A voice reward r_h that lands at step t refers to step ``t - g``: it
    refits beta with r_h as that state's target, and the rewards of ``t - g .. t`` are relabelled
    with the new beta. A voice reward whose state lies in the previous rollout (already learned
    from) or in a previous episode changes nothing in this rollout. After each rollout beta is
    refitted on B for the next one.
    """

    def __init__(self, model: LinearRewardModel) -> None:
        self.model = model

    def on_step(self, rollout: Rollout, step: int, voice_rewards: Sequence[VoiceRewardEvent]) -> None:
        feats, term, rew = rollout.features, rollout.terminal, rollout.rewards
        self.model.observe(feats[step], rew[step], bool(term[step]))
        if not term[step]:
            rew[step] = self.model.predict(feats[step])
        for event in voice_rewards:
            i0 = step - int(event.steps_back)
            if i0 < 0:
                continue  # the state it refers to is in the previous rollout, already learned from
            if np.any(rollout.dones[i0 + 1 : step + 1]):
                continue  # the episode the coach reacted to must be the current one
            new = self.model.voice(feats[i0], float(event.reward), feats[i0 : step + 1], term[i0 : step + 1])
            rew[i0 : step + 1] = np.where(term[i0 : step + 1], rew[i0 : step + 1], new)

    def on_rollout_end(self) -> None:
        self.model.fit()


def train_dyna_ppo(
    env, cfg: PPOConfig, rm_cfg: RewardModelConfig | None = None, **kwargs
) -> tuple[Agent, LinearRewardModel]:
    """Train Dyna-PPO (Dyna-PPO+NLI when ``env`` is wrapped with a coach); returns (agent, reward model)."""
    model = LinearRewardModel(rm_cfg)
    agent = train(env, cfg, rewards=DynaRewards(model), **kwargs)
    return agent, model
