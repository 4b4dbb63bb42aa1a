"""PPO with the clipped objective and GAE, cleanrl-style: read it top to bottom.

One change makes it the paper's policy learner for voice instructions (Sec. 4, "NL Instructions
for Policy Learning"): on a step where a voice action a_h replaced the sampled action (the wrapper's
:class:`~rl_eval.coach_step.CoachStep` says ``overridden``), the probability ratio is
``pi_theta(a_h|s) / max(pi_old(a_h|s), old_prob_floor)`` (the paper's floor: 0.05) instead of
``pi_theta(a|s) / pi_old(a|s)``. Ordinary steps are unchanged. Beyond the paper,
``bc.coef > 0`` (:class:`BCConfig`) also adds a behaviour-cloning term on those steps; the paper's method is
``0``, the default (``rl_eval/README.md``, "Beyond the paper").

The file, in order: the hyperparameters; GAE and the ratio (tested on their own); the rollout
storage; the interface through which Dyna changes a rollout's rewards (:class:`RolloutRewards`,
implemented by :class:`rl_eval.algos.dyna_ppo.DynaRewards`: Algorithm 1, lines 11-16); what one
rollout logs; the update; the training loop. The network is :class:`rl_eval.algos.agent.Agent`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol, Sequence

import numpy as np
import torch
import torch.nn as nn
import torch.optim as optim

from nli_taxonomy.config_base import ConfigBase, ConfigError
from rl_eval.algos.agent import ACTION_DISTS, Agent, AgentConfig
from rl_eval.algos.callbacks import Callback
from rl_eval.coach_step import CoachStep, VoiceRewardEvent, reward_features

log = logging.getLogger("rl_eval")


@dataclass
class BCConfig(ConfigBase):
    """Beyond the paper: a behaviour-cloning term on the voice-overridden steps, ``PPOConfig.bc``."""

    coef: float = 0.0
    """beyond the paper (0 = the paper): weight of a behaviour-cloning term, the mean -log pi_theta(a_h|s)
    over the voice-overridden steps of a minibatch, added to the loss"""
    components: str = "all"
    """which components of a_h the BC term clones: ``all`` (a_h as executed, the agent's own sample in the
    uncommanded components) or ``commanded`` (only those the instruction set: "slow down" teaches the
    throttle, not the steering the agent happened to sample)"""
    weighting: str = "uniform"
    """``uniform`` (every overridden step alike) or ``advantage`` (AWR-style: exp(A / temperature), A the
    normalised advantage, capped at 20: the coach's actions that turned out well count more)"""
    temperature: float = 1.0
    """temperature of the advantage weighting"""

    def validate(self) -> None:
        if self.coef < 0:
            raise self.fail("coef", f"must be >= 0, got {self.coef}")
        if self.components not in ("all", "commanded"):
            raise self.fail("components", f"expected all or commanded, got {self.components!r}")
        if self.weighting not in ("uniform", "advantage"):
            raise self.fail("weighting", f"expected uniform or advantage, got {self.weighting!r}")
        if not self.temperature > 0:
            raise self.fail("temperature", f"must be > 0, got {self.temperature}")


OLD_BC_KEYS = {
    "override_bc_coef": "coef",
    "bc_components": "components",
    "bc_weighting": "weighting",
    "bc_temperature": "temperature",
}
"""PPOConfig's flat BC fields before issue 22 (3) -> their :class:`BCConfig` field (:meth:`PPOConfig.migrate`)"""


@dataclass
class PPOConfig(ConfigBase):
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
    action_dist: str = "tanh_gaussian"
    """the policy's distribution over [steer, throttle, brake] (:class:`rl_eval.algos.agent.AgentConfig`):
    ``tanh_gaussian`` (the default since issue 23: squashed onto the env's action box, so the deterministic action
    tanh(mean) drives like the samples that trained; rl_eval/README.md, "The action distribution") or ``gaussian``
    (every result before it, and the presets that reproduce them: the env clips the samples, the deterministic
    action is the unclipped mean); a stored run without the key was made with ``gaussian``"""
    old_prob_floor: float = 0.05
    """the paper's floor on pi_old(a_h|s) for voice-overridden steps"""
    bc: BCConfig = field(default_factory=BCConfig)
    """beyond the paper: the behaviour-cloning term on the voice-overridden steps (:class:`BCConfig`; its
    ``coef`` 0 = the paper); a ``[ppo.bc]`` table in a config file"""
    critic_warmup_epochs: int = 0
    """issue 15's ablation (0 = the paper): for the first this many rollouts only the critic learns (the actor is
    frozen while the coach overrides), so that when the policy starts learning, the advantages of the coach's
    actions come from a critic bootstrapped on the overridden steps, not from an untrained one. The rollouts
    count against the budget: the policy gets that many fewer updates"""
    takeover_cost: float = 0.0
    """beyond the paper (0 = the paper; HG-DAgger / PVP-style): a takeover is a cost. The step before an override
    begins, the agent's own action that made the coach step in, gets this much less reward (reward units: a
    perfect step earns 1) in GAE, so the agent learns to avoid what the coach had to prevent, not only to copy
    what the coach did"""
    takeover_subtypes: tuple[str, ...] = ()
    """the instructions whose takeovers cost (taxonomy subtype ids, e.g. ``["stop", "slow_down"]``: the coach had to
    prevent a collision); empty = every override"""
    reward_scale: float = 1.0
    """multiply rewards by this before GAE (terminal penalties are -50/-100)"""
    torch_threads: int = 1
    """torch intra-op threads (the experiment runner parallelises over processes)"""
    seed: int = 1
    """seeds torch, numpy and the env"""

    def validate(self) -> None:
        if self.num_steps % self.num_minibatches:
            raise ValueError(
                f"PPOConfig: num_steps ({self.num_steps}) must be divisible by num_minibatches ({self.num_minibatches})"
            )
        if self.encoder not in ("mlp", "cnn"):
            raise ValueError(f"PPOConfig.encoder: expected mlp or cnn, got {self.encoder!r}")
        if self.action_dist not in ACTION_DISTS:
            raise ValueError(f"PPOConfig.action_dist: expected one of {ACTION_DISTS}, got {self.action_dist!r}")
        if not 0 < self.old_prob_floor < 1:
            raise ValueError(f"PPOConfig.old_prob_floor must be in (0, 1), got {self.old_prob_floor}")
        if self.takeover_cost < 0:
            raise ValueError(f"PPOConfig.takeover_cost must be >= 0, got {self.takeover_cost}")
        if self.critic_warmup_epochs < 0:
            raise ValueError(f"PPOConfig.critic_warmup_epochs must be >= 0, got {self.critic_warmup_epochs}")

    @property
    def minibatch_size(self) -> int:
        return self.num_steps // self.num_minibatches

    @classmethod
    def migrate(cls, d: dict[str, Any]) -> dict[str, Any]:
        """The BC settings were four flat fields until issue 22 (3): ``override_bc_coef``, ``bc_components``,
        ``bc_weighting``, ``bc_temperature`` (the tuning history's files, every stored run's config.json) are
        read into ``bc``; a table that gives an old key and ``bc`` both is refused (which one would count?)."""
        old = {k: d.pop(k) for k in list(d) if k in OLD_BC_KEYS}
        if not old:
            return d
        if "bc" in d:
            given = ", ".join(f"{k} (= bc.{OLD_BC_KEYS[k]})" for k in old)
            raise ConfigError(
                f"PPOConfig: both the old flat key(s) {given} and the bc table are given; the BC settings are "
                "one table now: move them into [ppo.bc] (coef, components, weighting, temperature)"
            )
        d["bc"] = {OLD_BC_KEYS[k]: v for k, v in old.items()}
        return d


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
    floor = torch.full_like(oldlogprob, float(np.log(old_prob_floor)))
    old = torch.where(overridden.bool(), torch.maximum(oldlogprob, floor), oldlogprob)
    return torch.exp(newlogprob - old)


# ------------------------------------------------------------------------------------------------
# Rollout storage, and how Dyna changes its rewards
# ------------------------------------------------------------------------------------------------
@dataclass
class Rollout:
    """One rollout of ``num_steps`` transitions, as numpy arrays indexed by step."""

    obs: np.ndarray
    actions: np.ndarray
    """the sampled action, or a_h where the coach overrode it"""
    logprobs: np.ndarray
    """log pi_old of ``actions``"""
    rewards: np.ndarray
    """the env's reward; a :class:`RolloutRewards` may relabel it"""
    dones: np.ndarray
    """1 = this state starts a new episode"""
    values: np.ndarray
    overridden: np.ndarray
    """1 = a voice action replaced the sampled one (the ratio change applies)"""
    commanded: np.ndarray
    """(n, act_dim) 1 where the instruction set that component of a_h (for the BC term's ``commanded`` mode)"""
    features: np.ndarray
    """the env's reward factors (r_s, r_d, r_o), for the reward model"""
    terminal: np.ndarray
    """terminal transition: its reward is r_T and is never relabelled"""
    bootstrap: np.ndarray
    """gamma * V(final obs) for truncated episodes"""
    takeover: np.ndarray
    """1 = the agent's own action here made the coach take over at the next step (``takeover_cost``)"""

    @classmethod
    def empty(cls, n: int, obs_dim: int, act_dim: int) -> "Rollout":
        return cls(
            obs=np.zeros((n, obs_dim), dtype=np.float32),
            actions=np.zeros((n, act_dim), dtype=np.float32),
            logprobs=np.zeros(n, dtype=np.float32),
            rewards=np.zeros(n, dtype=np.float64),
            dones=np.zeros(n, dtype=np.float32),
            values=np.zeros(n, dtype=np.float32),
            overridden=np.zeros(n, dtype=np.float32),
            commanded=np.zeros((n, act_dim), dtype=np.float32),
            features=np.zeros((n, 3), dtype=np.float64),
            terminal=np.zeros(n, dtype=bool),
            bootstrap=np.zeros(n, dtype=np.float64),
            takeover=np.zeros(n, dtype=np.float64),
        )


class RolloutRewards(Protocol):
    """How a learner's rewards differ from the env's: Dyna's model learning (Algorithm 1, lines 11-16).

    ``on_step`` runs after step ``step`` is stored (its env reward in ``rollout.rewards[step]``), with
    the voice rewards that landed there; it may rewrite ``rollout.rewards[: step + 1]``.
    ``on_rollout_end`` runs before GAE.
    """

    def on_step(self, rollout: Rollout, step: int, voice_rewards: Sequence[VoiceRewardEvent]) -> None: ...

    def on_rollout_end(self) -> None: ...


# ------------------------------------------------------------------------------------------------
# What one rollout + update logs (cleanrl metric names)
# ------------------------------------------------------------------------------------------------
@dataclass
class RolloutLog:
    """What one rollout and its update log."""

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

    @classmethod
    def progress(
        cls, global_step: int, epoch: int, sps: float, episodic_return: float | None = None, voice_rewards: int = 0
    ) -> "RolloutLog":
        """The log of a learner with no PPO update to report (Deep COACH, SB3's callbacks): its losses, KL, clip
        fraction and explained variance are 0."""
        return cls(
            global_step=global_step,
            epoch=epoch,
            sps=sps,
            episodic_return=episodic_return,
            episodic_length=None,
            value_loss=0.0,
            policy_loss=0.0,
            entropy=0.0,
            approx_kl=0.0,
            clipfrac=0.0,
            explained_variance=0.0,
            overridden_frac=0.0,
            voice_rewards=voice_rewards,
        )


# ------------------------------------------------------------------------------------------------
# The update: clipped surrogate with the paper's ratio, value loss, optional BC on a_h
# ------------------------------------------------------------------------------------------------
@dataclass
class UpdateStats:
    value_loss: float
    policy_loss: float
    entropy: float
    approx_kl: float
    clipfrac: float


def update(
    agent: Agent,
    optimizer: optim.Optimizer,
    rollout: Rollout,
    advantages: np.ndarray,
    returns: np.ndarray,
    cfg: PPOConfig,
    rng: np.random.Generator,
    train_policy: bool = True,
) -> UpdateStats:
    """``update_epochs`` passes of minibatch SGD over one rollout (cleanrl's update).

    ``train_policy=False`` (the critic warm-up): the loss is the value loss alone, so the actor does not move.
    """
    n = len(rollout.rewards)
    b_obs = torch.as_tensor(rollout.obs)
    b_act = torch.as_tensor(rollout.actions)
    b_logp = torch.as_tensor(rollout.logprobs)
    b_adv = torch.as_tensor(advantages, dtype=torch.float32)
    b_ret = torch.as_tensor(returns, dtype=torch.float32)
    b_val = torch.as_tensor(rollout.values)
    b_over = torch.as_tensor(rollout.overridden)
    b_cmd = torch.as_tensor(rollout.commanded)
    over = rollout.overridden > 0
    bc = train_policy and cfg.bc.coef > 0 and bool(over.any())  # not in the paper: imitate the coach's a_h
    clipfracs = []  # 0-d tensors, read once at the end: no .item() per minibatch
    approx_kl = torch.tensor(0.0)
    params = list(agent.parameters())  # once: nn.Module walks its tree on every parameters() call
    for _ in range(cfg.update_epochs):
        inds = rng.permutation(n)
        for s0 in range(0, n, cfg.minibatch_size):
            mb_inds = inds[s0 : s0 + cfg.minibatch_size]
            mb = torch.as_tensor(mb_inds)
            _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb], b_act[mb])
            logratio = newlogprob - b_logp[mb]
            ratio = ppo_ratio(newlogprob, b_logp[mb], b_over[mb], cfg.old_prob_floor)
            with torch.no_grad():
                approx_kl = ((torch.exp(logratio) - 1) - logratio).mean()
                clipfracs.append(((ratio - 1.0).abs() > cfg.clip_coef).float().mean())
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
            if not train_policy:
                loss = v_loss * cfg.vf_coef
            if bc and over[mb_inds].any():
                loss = loss - cfg.bc.coef * bc_log_likelihood(
                    agent, b_obs[mb], b_act[mb], newlogprob, b_over[mb], b_cmd[mb], mb_adv, cfg
                )
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
        if cfg.target_kl is not None and approx_kl > cfg.target_kl:
            break
    return UpdateStats(
        value_loss=float(v_loss.item()),
        policy_loss=float(pg_loss.item()),
        entropy=float(entropy_loss.item()),
        approx_kl=float(approx_kl.item()),
        clipfrac=float(np.mean(torch.stack(clipfracs).tolist())),
    )


def bc_log_likelihood(
    agent: Agent,
    obs: torch.Tensor,
    actions: torch.Tensor,
    logprob: torch.Tensor,
    overridden: torch.Tensor,
    commanded: torch.Tensor,
    adv: torch.Tensor,
    cfg: PPOConfig,
) -> torch.Tensor:
    """The BC term's log pi_theta(a_h|s), averaged over a minibatch's overridden steps (beyond the paper).

    ``bc.components="commanded"`` sums only the components the instruction set; ``bc.weighting="advantage"``
    weights each step by exp(A / T) (capped at 20). With ``all`` and ``uniform`` it is the mean of ``logprob``.
    """
    lp = logprob
    if cfg.bc.components == "commanded":
        lp = (agent.log_prob_components(obs, actions) * commanded).sum(1)
    w = overridden
    if cfg.bc.weighting == "advantage":
        w = w * torch.clamp(torch.exp(adv.detach() / cfg.bc.temperature), max=20.0)
    return (lp * w).sum() / w.sum().clamp_min(1e-8)


def override_stats(agent: Agent, rollout: Rollout, advantages: np.ndarray, cfg: PPOConfig) -> dict[str, float]:
    """Is PPO reinforcing the coach's actions or pushing away from them? (:class:`RolloutLog`'s override_*)"""
    over = rollout.overridden > 0
    if not over.any():
        return {}
    with torch.no_grad():
        gain = agent.log_prob(torch.as_tensor(rollout.obs[over]), torch.as_tensor(rollout.actions[over]))
        gain = gain - torch.as_tensor(rollout.logprobs[over])
    return {
        "override_advantage": float((advantages[over].mean() - advantages.mean()) / (advantages.std() + 1e-8)),
        "override_logp_gain": float(gain.mean()),
        "override_floor_frac": float((rollout.logprobs[over] < np.log(cfg.old_prob_floor)).mean()),
    }


# ------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------
def _tensor(obs) -> torch.Tensor:
    return torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)


def train(
    env,
    cfg: PPOConfig,
    rewards: RolloutRewards | None = None,
    callback: Callback | None = None,
) -> Agent:
    """Train a PPO agent on ``env`` (a gymnasium env with the [steer, throttle, brake] action box).

    ``rewards``: Dyna's relabelling (:class:`rl_eval.algos.dyna_ppo.DynaRewards`); ``None`` = plain PPO.
    ``callback`` (:mod:`rl_eval.algos.callbacks`): ``on_rollout_start(epoch)`` before each rollout (the
    coach's schedule), ``on_update_end`` with a :class:`RolloutLog` after each update (the learning curve).
    Returns the trained :class:`Agent`.
    """
    torch.set_num_threads(cfg.torch_threads)
    np.random.seed(cfg.seed)
    torch.manual_seed(cfg.seed)

    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    box = {}
    if cfg.action_dist == "tanh_gaussian":  # squashed onto the env's own action box
        box = {
            "action_low": tuple(env.action_space.low.reshape(-1).tolist()),
            "action_high": tuple(env.action_space.high.reshape(-1).tolist()),
        }
    agent = Agent(
        AgentConfig(
            obs_dim=obs_dim,
            act_dim=act_dim,
            hidden_size=cfg.hidden_size,
            init_logstd=cfg.init_logstd,
            encoder=cfg.encoder,
            action_dist=cfg.action_dist,
            **box,
        )
    )
    # foreach: one multi-tensor kernel per step instead of a Python loop over the parameters; on the CPU it is the
    # same arithmetic in the same order as the default single-tensor loop (the same weights, bit for bit)
    optimizer = optim.Adam(agent.parameters(), lr=cfg.learning_rate, eps=1e-5, foreach=True)
    N = cfg.num_steps
    ro = Rollout.empty(N, obs_dim, act_dim)
    obs_t = torch.from_numpy(ro.obs)  # the rollout's observations as a tensor: step t's input is a view, no copy

    global_step = 0
    start = time.time()
    next_obs, _ = env.reset(seed=cfg.seed)
    next_done = 0.0
    num_epochs = max(cfg.total_timesteps // N, 1)
    ep_ret, ep_len = 0.0, 0
    callback = callback or Callback()
    callback.on_training_start(agent)
    for epoch in range(num_epochs):
        callback.on_rollout_start(epoch)
        if cfg.anneal_lr:
            optimizer.param_groups[0]["lr"] = (1.0 - epoch / num_epochs) * cfg.learning_rate
        finished_returns, finished_lengths = [], []
        n_voice = 0
        # ---- rollout ------------------------------------------------------------------------
        for step in range(N):
            global_step += 1
            ro.obs[step] = next_obs
            ro.dones[step] = next_done
            x = obs_t[step : step + 1]
            raw, logprob, value = agent.act(x)  # the distribution's raw sample; the env gets env_action(raw)
            executed = agent.env_action(raw)
            a_env = executed.numpy()[0]
            next_obs, reward, terminated, truncated, info = env.step(a_env)
            coach = CoachStep.of(info)
            if coach.overridden:  # Algorithm 1 lines 8-10: a voice action replaced the sampled one -> learn from a_h
                a_h = torch.as_tensor(np.asarray(coach.human_action, dtype=np.float32)).unsqueeze(0)
                raw = agent.raw_action(a_h, raw, executed)  # gaussian: a_h itself; tanh_gaussian: its pre-image
                with torch.no_grad():
                    logprob = agent.log_prob(x, raw)
            a = a_env if raw is executed else raw.numpy()[0]
            ro.takeover[step] = 0.0
            if (
                coach.overridden
                and step > 0
                and not ro.overridden[step - 1]
                and not ro.dones[step]
                and (not cfg.takeover_subtypes or coach.override_subtype in cfg.takeover_subtypes)
            ):
                ro.takeover[step - 1] = 1.0  # the coach stepped in after the agent's own action at step - 1
            ro.overridden[step] = float(coach.overridden)
            ro.commanded[step] = coach.commanded[:act_dim]
            ro.actions[step] = a
            ro.logprobs[step] = float(logprob)
            ro.values[step] = float(value)
            ro.rewards[step] = reward
            ro.features[step] = reward_features(info)
            ro.terminal[step] = bool(terminated)
            ro.bootstrap[step] = 0.0
            n_voice += len(coach.voice_rewards)
            if rewards is not None:  # Dyna: the reward model's reward, voice rewards at t-g (lines 11-16)
                rewards.on_step(ro, step, coach.voice_rewards)
            ep_ret += reward
            ep_len += 1
            if terminated or truncated:
                if truncated and not terminated:
                    with torch.no_grad():
                        ro.bootstrap[step] = cfg.gamma * float(agent.get_value(_tensor(next_obs)))
                finished_returns.append(ep_ret)
                finished_lengths.append(ep_len)
                ep_ret, ep_len = 0.0, 0
                next_obs, _ = env.reset()
                next_done = 1.0
            else:
                next_done = 0.0
        if rewards is not None:
            rewards.on_rollout_end()

        # ---- GAE ----------------------------------------------------------------------------
        with torch.no_grad():
            next_value = float(agent.get_value(_tensor(next_obs)))
        gae_rewards = ro.rewards * cfg.reward_scale + ro.bootstrap
        if cfg.takeover_cost > 0:  # beyond the paper: what the coach had to prevent costs the agent
            gae_rewards = gae_rewards - cfg.takeover_cost * cfg.reward_scale * ro.takeover
        advantages, returns = compute_gae(
            gae_rewards,
            ro.values.astype(np.float64),
            ro.dones,
            next_value,
            next_done,
            cfg.gamma,
            cfg.gae_lambda,
        )

        # ---- optimise policy and value ------------------------------------------------------
        stats = update(
            agent,
            optimizer,
            ro,
            advantages,
            returns,
            cfg,
            np.random.default_rng(cfg.seed * 100_003 + epoch),
            train_policy=epoch >= cfg.critic_warmup_epochs,
        )

        y_pred, var_y = ro.values.astype(np.float64), np.var(returns)
        callback.on_update_end(
            RolloutLog(
                global_step=global_step,
                epoch=epoch,
                sps=global_step / (time.time() - start),
                episodic_return=float(np.mean(finished_returns)) if finished_returns else None,
                episodic_length=float(np.mean(finished_lengths)) if finished_lengths else None,
                **asdict(stats),
                explained_variance=float(np.nan if var_y == 0 else 1 - np.var(returns - y_pred) / var_y),
                overridden_frac=float(ro.overridden.mean()),
                voice_rewards=n_voice,
                **override_stats(agent, ro, advantages, cfg),
            )
        )
    return agent
