"""Deep COACH (Arumugam et al., 2019), the paper's human-in-the-loop baseline.

The human's evaluative feedback ``f`` replaces the advantage in an actor-only policy gradient:
each feedback is credited to the window of the last ``window`` (state, action) pairs through an
eligibility trace with decay ``trace_decay``, ``e = sum_k lambda^k grad log pi(a_{t-k}|s_{t-k})``,
and ``theta += lr * f * e``; windows go to a replay buffer and are replayed in minibatches. The
environment's reward is not used. Feedback comes from the same simulated coach, speaking only
reward subtypes (great/good/bad/terrible/...), through the same channel (text by default), as
``f = r_h / 30``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from nli_taxonomy.config_base import ConfigBase

from rl_eval.algos.agent import Agent, AgentConfig
from rl_eval.algos.callbacks import Callback
from rl_eval.algos.ppo import RolloutLog
from rl_eval.coach_step import CoachStep


@dataclass
class DeepCoachConfig(ConfigBase):
    total_timesteps: int = 12_288
    learning_rate: float = 3e-4
    """Adam step size"""
    window: int = 10
    """steps of history a feedback is credited to"""
    trace_decay: float = 0.35
    """eligibility decay lambda (Deep COACH's 0.35)"""
    minibatch: int = 16
    """windows replayed per feedback"""
    buffer_windows: int = 1000
    ent_coef: float = 1e-3
    feedback_scale: float = 1.0 / 30.0
    hidden_size: int = 64
    init_logstd: float = -0.5
    num_steps: int = 1024
    """steps per 'epoch' (for the coach schedule and logging)"""
    seed: int = 1


def train_deep_coach(env, cfg: DeepCoachConfig, callback: Callback | None = None) -> Agent:
    """Train the actor from the coach's evaluative feedback only (the env reward is not used).

    ``callback``: the hooks of :mod:`rl_eval.algos.callbacks`, at the same points as PPO's."""
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    agent = Agent(
        AgentConfig(obs_dim=obs_dim, act_dim=act_dim, hidden_size=cfg.hidden_size, init_logstd=cfg.init_logstd)
    )
    opt = torch.optim.Adam(list(agent.actor_mean.parameters()) + [agent.actor_logstd], lr=cfg.learning_rate)
    weights = cfg.trace_decay ** np.arange(cfg.window)[::-1]  # newest step has weight 1
    replay: list[tuple[np.ndarray, np.ndarray, np.ndarray, float]] = []
    obs, _ = env.reset(seed=cfg.seed)
    hist_o: list[np.ndarray] = []
    hist_a: list[np.ndarray] = []
    start = time.time()
    step = 0
    n_epochs = max(cfg.total_timesteps // cfg.num_steps, 1)
    callback = callback or Callback()
    callback.on_training_start(agent)
    for epoch in range(n_epochs):
        callback.on_rollout_start(epoch)
        n_fb, rets, ep_ret = 0, [], 0.0
        for _ in range(cfg.num_steps):
            step += 1
            with torch.no_grad():
                a = agent.dist(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)).sample()[0].numpy()
            hist_o.append(obs)
            hist_a.append(a)
            obs, r, term, trunc, info = env.step(a)
            ep_ret += r
            for event in CoachStep.of(info).voice_rewards:
                r_h = event.reward
                n_fb += 1
                o = np.asarray(hist_o[-cfg.window :], dtype=np.float32)
                aa = np.asarray(hist_a[-cfg.window :], dtype=np.float32)
                replay.append((o, aa, weights[-len(o) :].astype(np.float32), float(r_h) * cfg.feedback_scale))
                replay = replay[-cfg.buffer_windows :]
                idx = [len(replay) - 1] + list(rng.integers(0, len(replay), size=min(cfg.minibatch, len(replay)) - 1))
                loss = 0.0
                for i in idx:
                    wo, wa, ww, f = replay[i]
                    d = agent.dist(torch.as_tensor(wo))
                    logp = d.log_prob(torch.as_tensor(wa)).sum(1)
                    loss = loss - f * (torch.as_tensor(ww) * logp).sum() - cfg.ent_coef * d.entropy().sum(1).mean()
                opt.zero_grad()
                (loss / len(idx)).backward()
                torch.nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
                opt.step()
            if term or trunc:
                obs, _ = env.reset()
                hist_o, hist_a = [], []
                rets.append(ep_ret)
                ep_ret = 0.0
        callback.on_update_end(
            RolloutLog.progress(
                step, epoch, step / (time.time() - start), float(np.mean(rets)) if rets else None, voice_rewards=n_fb
            )
        )
    return agent
