"""PPO with the clipped objective and GAE, cleanrl-style: read it top to bottom.

One change makes it the paper's policy learner for voice instructions (Sec. 4, "NL Instructions
for Policy Learning"): on a step where a voice action a_h replaced the sampled action
(``overridden``), the probability ratio is ``pi_theta(a_h|s) / max(pi_old(a_h|s), old_prob_floor)``
(the paper's floor: 0.05) instead of ``pi_theta(a|s) / pi_old(a|s)``. Ordinary steps are unchanged.
Beyond the paper, ``override_bc_coef > 0`` also adds a behaviour-cloning term on those steps; the
paper's method is ``0``, the default (``rl_eval/README.md``, "Beyond the paper").

The rollout loop reads two optional collaborators, so PPO, Dyna-PPO and Dyna-PPO+NLI share it:
* the env's ``info`` may carry ``overridden`` / ``executed_action`` (from
  :class:`rl_eval.wrappers.VoiceInstructionWrapper`) and ``voice_rewards``;
* a ``reward_model`` (Dyna, :mod:`rl_eval.algos.dyna_ppo`) relabels the rollout's rewards and
  applies voice rewards g steps back (Algorithm 1, lines 12-16).
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable

import numpy as np

log = logging.getLogger("rl_eval")


@dataclass
class PPOConfig:
    """Hyperparameters (cleanrl names)."""

    total_timesteps: int = 60_000
    """env steps to train for"""
    learning_rate: float = 3e-4
    """Adam step size"""
    num_steps: int = 1024
    """steps per rollout (one 'epoch' of the paper's Algorithm 1)"""
    anneal_lr: bool = False
    """linearly anneal the learning rate to 0"""
    gamma: float = 0.99
    """discount factor"""
    gae_lambda: float = 0.95
    """GAE lambda"""
    num_minibatches: int = 8
    """minibatches per update epoch"""
    update_epochs: int = 8
    """passes over each rollout"""
    norm_adv: bool = True
    """normalise advantages per minibatch"""
    clip_coef: float = 0.2
    """surrogate clipping epsilon"""
    clip_vloss: bool = True
    """clip the value loss like the policy"""
    ent_coef: float = 0.0
    """entropy bonus"""
    vf_coef: float = 0.5
    """value loss weight"""
    max_grad_norm: float = 0.5
    """gradient norm clip"""
    target_kl: float | None = None
    """early-stop an update when the approx KL exceeds this"""
    hidden_size: int = 64
    """width of the two hidden layers of actor and critic"""
    encoder: str = "mlp"
    """mlp (kinematic observation) or cnn (front-view image + speed: the paper's 5-layer residual CNN)"""
    init_logstd: float = -0.5
    """initial log standard deviation of the Gaussian policy"""
    old_prob_floor: float = 0.05
    """the paper's floor on pi_old(a_h|s) for voice-overridden steps"""
    override_bc_coef: float = 0.0
    """beyond the paper (0 = the paper): weight of a behaviour-cloning term, the mean -log pi_theta(a_h|s)
    over the voice-overridden steps of a minibatch, added to the loss"""
    reward_scale: float = 1.0
    """multiply rewards by this before GAE (terminal penalties are -50/-100)"""
    torch_threads: int = 1
    """torch intra-op threads (the experiment runner parallelises over processes)"""
    seed: int = 1
    """seeds torch, numpy and the env"""

    def __post_init__(self) -> None:
        if self.num_steps % self.num_minibatches:
            raise ValueError(
                f"PPOConfig: num_steps ({self.num_steps}) must be divisible by num_minibatches ({self.num_minibatches})"
            )
        if self.encoder not in ("mlp", "cnn"):
            raise ValueError(f"PPOConfig.encoder: expected mlp or cnn, got {self.encoder!r}")
        if not 0 < self.old_prob_floor < 1:
            raise ValueError(f"PPOConfig.old_prob_floor must be in (0, 1), got {self.old_prob_floor}")
        if self.override_bc_coef < 0:
            raise ValueError(f"PPOConfig.override_bc_coef must be >= 0, got {self.override_bc_coef}")

    @property
    def minibatch_size(self) -> int:
        return self.num_steps // self.num_minibatches

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ------------------------------------------------------------------------------------------------
# Pieces tested on their own: GAE and the (modified) ratio
# ------------------------------------------------------------------------------------------------
def compute_gae(
    rewards: np.ndarray,
    values: np.ndarray,
    dones: np.ndarray,
    next_value: float,
    next_done: float,
    gamma: float,
    gae_lambda: float,
    timeouts_value: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over one rollout (cleanrl's loop).

    ``dones[t]`` is 1 when the state at t begins a new episode (the episode ended after t-1).
    ``timeouts_value[t]`` (optional) is the bootstrap value ``gamma * V(s_final)`` already folded
    into ``rewards`` for truncated episodes. Returns (advantages, returns).
    """
    n = len(rewards)
    adv = np.zeros(n, dtype=np.float64)
    lastgaelam = 0.0
    for t in reversed(range(n)):
        if t == n - 1:
            nextnonterminal = 1.0 - next_done
            nextvalues = next_value
        else:
            nextnonterminal = 1.0 - dones[t + 1]
            nextvalues = values[t + 1]
        delta = rewards[t] + gamma * nextvalues * nextnonterminal - values[t]
        lastgaelam = delta + gamma * gae_lambda * nextnonterminal * lastgaelam
        adv[t] = lastgaelam
    return adv, adv + values


def ppo_ratio(newlogprob, oldlogprob, overridden, old_prob_floor: float = 0.05):
    """The probability ratio eta(theta) per step (torch tensors).

    Sampled steps: ``exp(new - old)``. Voice-overridden steps (the paper's change):
    ``exp(new) / max(exp(old), old_prob_floor)``, i.e. ``exp(new - max(old, log floor))``.
    """
    import torch

    floor = torch.full_like(oldlogprob, float(np.log(old_prob_floor)))
    old = torch.where(overridden.bool(), torch.maximum(oldlogprob, floor), oldlogprob)
    return torch.exp(newlogprob - old)


# ------------------------------------------------------------------------------------------------
# The agent
# ------------------------------------------------------------------------------------------------
LOG_SQRT_2PI = 0.5 * float(np.log(2 * np.pi))


def make_agent(obs_dim: int, act_dim: int, hidden: int, init_logstd: float, encoder: str = "mlp"):
    import torch
    import torch.nn as nn

    def encoders() -> list:
        """[] for the kinematic MLP; [the paper's residual CNN] for images (one per head, not shared)."""
        if encoder == "cnn":
            from rl_eval.algos.cnn import make_residual_cnn

            return [make_residual_cnn(out_dim=hidden)]
        return []

    enc_dim = hidden if encoder == "cnn" else obs_dim

    def layer(i, o, std=np.sqrt(2), bias=0.0):
        lin = nn.Linear(i, o)
        nn.init.orthogonal_(lin.weight, std)
        nn.init.constant_(lin.bias, bias)
        return lin

    class Agent(nn.Module):
        """Gaussian actor (tanh MLP) and a critic; actions are [steer, throttle, brake]."""

        def __init__(self) -> None:
            super().__init__()
            self.critic = nn.Sequential(*encoders(), layer(enc_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(), layer(hidden, 1, 1.0))
            self.actor_mean = nn.Sequential(
                *encoders(), layer(enc_dim, hidden), nn.Tanh(), layer(hidden, hidden), nn.Tanh(), layer(hidden, act_dim, 0.01)
            )
            # start near "drive gently forward": throttle 0.5, no brake
            with torch.no_grad():
                self.actor_mean[-1].bias.copy_(torch.tensor([0.0, 0.5, 0.0][:act_dim]))
            self.actor_logstd = nn.Parameter(torch.full((1, act_dim), float(init_logstd)))

        def get_value(self, x):
            return self.critic(x)

        def dist(self, x):
            mean = self.actor_mean(x)
            std = torch.exp(self.actor_logstd.expand_as(mean))
            return torch.distributions.Normal(mean, std)

        def act(self, x):
            """Rollout fast path: (sampled action, its log-prob, value) without building a distribution."""
            mean = self.actor_mean(x)
            std = torch.exp(self.actor_logstd)
            a = mean + std * torch.randn_like(mean)
            logp = (-((a - mean) ** 2) / (2 * std**2) - self.actor_logstd - LOG_SQRT_2PI).sum(1)
            return a, logp, self.critic(x)

        def log_prob(self, x, action):
            mean = self.actor_mean(x)
            std = torch.exp(self.actor_logstd)
            return (-((action - mean) ** 2) / (2 * std**2) - self.actor_logstd - LOG_SQRT_2PI).sum(1)

        def get_action_and_value(self, x, action=None):
            d = self.dist(x)
            if action is None:
                action = d.sample()
            return action, d.log_prob(action).sum(1), d.entropy().sum(1), self.critic(x)

    return Agent()


# ------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------
@dataclass
class EpochLog:
    """What one rollout + update logs (cleanrl metric names)."""

    global_step: int
    epoch: int
    sps: float
    episodic_return: float | None
    episodic_length: float | None
    value_loss: float
    policy_loss: float
    entropy: float
    approx_kl: float
    clipfrac: float
    explained_variance: float
    overridden_frac: float
    voice_rewards: int
    override_advantage: float | None = None
    """mean advantage of the voice-overridden steps, in units of the rollout's advantage std (> 0: the
    coach's actions did better than the policy expected; PPO reinforces them only then)"""
    override_logp_gain: float | None = None
    """mean log pi_new(a_h|s) - log pi_old(a_h|s) over the overridden steps after the update (> 0: the
    policy moved towards the coach's actions)"""
    override_floor_frac: float | None = None
    """share of the overridden steps whose pi_old(a_h|s) was below the paper's floor (old_prob_floor)"""


def train(
    env,
    cfg: PPOConfig,
    reward_model=None,
    on_epoch: Callable[[int, Any], None] | None = None,
    on_log: Callable[[EpochLog], None] | None = None,
):
    """Train a PPO agent on ``env`` (a gymnasium env with the [steer, throttle, brake] action box).

    ``reward_model`` (Dyna, :class:`rl_eval.algos.dyna_ppo.LinearRewardModel`): ``observe``, ``predict``,
    ``fit`` and ``voice``; ``on_epoch(epoch, agent)`` runs before each
    rollout (the coach schedule hooks in here). Returns the trained agent (a torch module).
    """
    import torch
    import torch.nn as nn
    import torch.optim as optim

    torch.set_num_threads(cfg.torch_threads)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)

    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    agent = make_agent(obs_dim, act_dim, cfg.hidden_size, cfg.init_logstd, cfg.encoder)
    optimizer = optim.Adam(agent.parameters(), lr=cfg.learning_rate, eps=1e-5)

    # ---- storage ------------------------------------------------------------------------------
    N = cfg.num_steps
    obs_buf = np.zeros((N, obs_dim), dtype=np.float32)
    act_buf = np.zeros((N, act_dim), dtype=np.float32)
    logp_buf = np.zeros(N, dtype=np.float32)
    rew_buf = np.zeros(N, dtype=np.float64)
    done_buf = np.zeros(N, dtype=np.float32)  # 1 = this state starts a new episode
    val_buf = np.zeros(N, dtype=np.float32)
    over_buf = np.zeros(N, dtype=np.float32)  # the per-step "overridden" flag
    feat_buf = np.zeros((N, 3), dtype=np.float64)  # reward factors (r_s, r_d, r_o) for the reward model
    term_buf = np.zeros(N, dtype=bool)  # terminal transition: reward is r_T, never relabeled
    boot_buf = np.zeros(N, dtype=np.float64)  # gamma * V(final obs) for truncated episodes

    global_step = 0
    start = time.time()
    next_obs, _ = env.reset(seed=cfg.seed)
    next_done = 0.0
    num_epochs = max(cfg.total_timesteps // N, 1)
    ep_ret, ep_len = 0.0, 0
    for epoch in range(num_epochs):
        if on_epoch is not None:
            on_epoch(epoch, agent)
        if cfg.anneal_lr:
            optimizer.param_groups[0]["lr"] = (1.0 - epoch / num_epochs) * cfg.learning_rate
        finished_returns, finished_lengths = [], []
        n_voice = 0
        # ---- rollout ------------------------------------------------------------------------
        for step in range(N):
            global_step += 1
            obs_buf[step] = next_obs
            done_buf[step] = next_done
            with torch.no_grad():
                x = torch.as_tensor(next_obs, dtype=torch.float32).unsqueeze(0)
                action, logprob, value = agent.act(x)
            a = action[0].numpy()
            next_obs, reward, terminated, truncated, info = env.step(a)
            # Algorithm 1 lines 8-10: a voice action replaced the sampled one -> learn from a_h
            if info.get("overridden", False):
                a_h = np.asarray(info["executed_action"], dtype=np.float32)
                with torch.no_grad():
                    logprob = agent.log_prob(x, torch.as_tensor(a_h).unsqueeze(0))
                a = a_h
                over_buf[step] = 1.0
            else:
                over_buf[step] = 0.0
            act_buf[step] = a
            logp_buf[step] = float(logprob)
            val_buf[step] = float(value)
            rew_buf[step] = reward
            feat_buf[step] = info.get("reward_features", np.zeros(3))
            term_buf[step] = bool(terminated)
            boot_buf[step] = 0.0
            if reward_model is not None:
                # Dyna model learning: policy learning sees the learned reward model's reward
                reward_model.observe(feat_buf[step], reward, bool(terminated))
                if not terminated:
                    rew_buf[step] = reward_model.predict(feat_buf[step])
                # Algorithm 1 lines 12-16: r_h updates beta at step t-g and relabels t-g..t-1
                for r_h, back in info.get("voice_rewards", ()):
                    n_voice += 1
                    i0 = step - int(back)
                    if i0 < 0:
                        continue  # the state it refers to is in the previous rollout, already learned from
                    # the episode the coach reacted to must be the current one
                    if np.any(done_buf[i0 + 1 : step + 1]):
                        continue
                    new = reward_model.voice(feat_buf[i0], float(r_h), feat_buf[i0 : step + 1], term_buf[i0 : step + 1])
                    rew_buf[i0 : step + 1] = np.where(term_buf[i0 : step + 1], rew_buf[i0 : step + 1], new)
            ep_ret += reward
            ep_len += 1
            if terminated or truncated:
                if truncated and not terminated:
                    with torch.no_grad():
                        boot_buf[step] = cfg.gamma * float(
                            agent.get_value(torch.as_tensor(next_obs, dtype=torch.float32).unsqueeze(0))
                        )
                finished_returns.append(ep_ret)
                finished_lengths.append(ep_len)
                ep_ret, ep_len = 0.0, 0
                next_obs, _ = env.reset()
                next_done = 1.0
            else:
                next_done = 0.0

        # ---- Dyna model learning: refit beta on the replay buffer for the next rollout -------
        if reward_model is not None:
            reward_model.fit()
        rewards = rew_buf * cfg.reward_scale + boot_buf

        # ---- GAE ----------------------------------------------------------------------------
        with torch.no_grad():
            next_value = float(agent.get_value(torch.as_tensor(next_obs, dtype=torch.float32).unsqueeze(0)))
        advantages, returns = compute_gae(
            rewards, val_buf.astype(np.float64), done_buf, next_value, next_done, cfg.gamma, cfg.gae_lambda
        )

        # ---- optimise policy and value ------------------------------------------------------
        b_obs = torch.as_tensor(obs_buf)
        b_act = torch.as_tensor(act_buf)
        b_logp = torch.as_tensor(logp_buf)
        b_adv = torch.as_tensor(advantages, dtype=torch.float32)
        b_ret = torch.as_tensor(returns, dtype=torch.float32)
        b_val = torch.as_tensor(val_buf)
        b_over = torch.as_tensor(over_buf)
        rng = np.random.default_rng(cfg.seed * 100_003 + epoch)
        clipfracs = []
        approx_kl = torch.tensor(0.0)
        for _ in range(cfg.update_epochs):
            inds = rng.permutation(N)
            for s0 in range(0, N, cfg.minibatch_size):
                mb = torch.as_tensor(inds[s0 : s0 + cfg.minibatch_size])
                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb], b_act[mb])
                logratio = newlogprob - b_logp[mb]
                ratio = ppo_ratio(newlogprob, b_logp[mb], b_over[mb], cfg.old_prob_floor)
                with torch.no_grad():
                    approx_kl = ((torch.exp(logratio) - 1) - logratio).mean()
                    clipfracs.append(((ratio - 1.0).abs() > cfg.clip_coef).float().mean().item())
                mb_adv = b_adv[mb]
                if cfg.norm_adv:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                pg_loss1 = -mb_adv * ratio
                pg_loss2 = -mb_adv * torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)
                pg_loss = torch.max(pg_loss1, pg_loss2).mean()
                newvalue = newvalue.view(-1)
                if cfg.clip_vloss:
                    v_unclipped = (newvalue - b_ret[mb]) ** 2
                    v_clipped = b_val[mb] + torch.clamp(newvalue - b_val[mb], -cfg.clip_coef, cfg.clip_coef)
                    v_loss = 0.5 * torch.max(v_unclipped, (v_clipped - b_ret[mb]) ** 2).mean()
                else:
                    v_loss = 0.5 * ((newvalue - b_ret[mb]) ** 2).mean()
                entropy_loss = entropy.mean()
                loss = pg_loss - cfg.ent_coef * entropy_loss + v_loss * cfg.vf_coef
                n_over = b_over[mb].sum()
                if cfg.override_bc_coef > 0 and n_over > 0:  # not in the paper: imitate the coach's a_h
                    loss = loss - cfg.override_bc_coef * (newlogprob * b_over[mb]).sum() / n_over
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), cfg.max_grad_norm)
                optimizer.step()
            if cfg.target_kl is not None and approx_kl > cfg.target_kl:
                break

        over = over_buf > 0
        over_stats: dict[str, float | None] = {}
        if over.any():  # is PPO reinforcing the coach's actions or pushing away from them?
            with torch.no_grad():
                gain = agent.log_prob(b_obs[over], b_act[over]) - b_logp[over]
            over_stats = {
                "override_advantage": float((advantages[over].mean() - advantages.mean()) / (advantages.std() + 1e-8)),
                "override_logp_gain": float(gain.mean()),
                "override_floor_frac": float((logp_buf[over] < np.log(cfg.old_prob_floor)).mean()),
            }
        y_pred, y_true = val_buf.astype(np.float64), returns
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
        if on_log is not None:
            on_log(
                EpochLog(
                    global_step=global_step,
                    epoch=epoch,
                    sps=global_step / (time.time() - start),
                    episodic_return=float(np.mean(finished_returns)) if finished_returns else None,
                    episodic_length=float(np.mean(finished_lengths)) if finished_lengths else None,
                    value_loss=float(v_loss.item()),
                    policy_loss=float(pg_loss.item()),
                    entropy=float(entropy_loss.item()),
                    approx_kl=float(approx_kl.item()),
                    clipfrac=float(np.mean(clipfracs)),
                    explained_variance=float(explained_var),
                    overridden_frac=float(over_buf.mean()),
                    voice_rewards=n_voice,
                    **over_stats,
                )
            )
    return agent


def policy_fn(agent, deterministic: bool = True, seed: int = 0) -> Callable[[np.ndarray], np.ndarray]:
    """obs -> action for evaluation: the Gaussian mean when deterministic."""
    import torch

    gen = torch.Generator().manual_seed(seed)

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            x = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
            mean = agent.actor_mean(x)
            if deterministic:
                return mean[0].numpy()
            std = torch.exp(agent.actor_logstd)
            return (mean + std * torch.randn(mean.shape, generator=gen))[0].numpy()

    return act
