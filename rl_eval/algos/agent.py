"""The agent every learner here trains: a Gaussian actor and a critic over ``[steer, throttle, brake]``.

The actor's distribution is ``AgentConfig.action_dist``: ``gaussian`` (the default; the env clips its samples, so
the mean, the deterministic action, can lie outside the box and never brakes while clipped samples do) or
``tanh_gaussian`` (the Gaussian squashed by tanh onto each action's range: every sample and the deterministic
action ``center + half * tanh(mean)`` lie inside the box, so the test driver is the one that trained).

Saved and loaded as a plain directory, like Hugging Face models::

    agent.save_pretrained("runs/x/agent")        # config.json + model.safetensors
    agent = Agent.from_pretrained("runs/x/agent")
    act = agent.policy()                           # obs -> action (the env action of the Gaussian's mean)
    act = agent.mean_policy()                      # obs -> the mean of its sampled env actions (deterministic)
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from nli_taxonomy.atomic import atomic_write_json, atomic_write_bytes
from nli_taxonomy.config_base import ConfigBase

LOG_SQRT_2PI = 0.5 * float(np.log(2 * np.pi))
LOG_2 = float(np.log(2.0))
ACTION_DISTS = ("gaussian", "tanh_gaussian")
SQUASH_EPS = 1e-3
"""tanh_gaussian: an action on the box edge (the coach's brake = 1, throttle = 0) is scored as the point this
fraction of the half-range inside it (brake 0.9995 of [0, 1]): atanh(1) is infinite"""
_F32_LOG_SQRT_2PI, _F32_LOG_2, _F32_2, _F32_MINUS_2 = (np.float32(v) for v in (LOG_SQRT_2PI, LOG_2, 2.0, -2.0))
"""the constants as torch's float32 kernels apply a Python scalar to a float32 tensor: rounded to float32"""
TEST_POLICIES = ("deterministic", "sampled", "mean")
"""the test protocols (:meth:`Agent.test_policy`; ``ExperimentConfig.test_policy``)"""
MEAN_ACTION_NODES = 16
"""Gauss-Hermite nodes per action component for :meth:`Agent.mean_policy`"""
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


def default_box(act_dim: int) -> tuple[list[float], list[float]]:
    """The action box's (low, high) bounds: the taxonomy's [steer, throttle, brake] box for 3 actions, else [-1, 1]."""
    from nli_taxonomy.instruction import ACTION_HIGH, ACTION_LOW

    if act_dim == len(ACTION_LOW):
        return ACTION_LOW.tolist(), ACTION_HIGH.tolist()
    return [-1.0] * act_dim, [1.0] * act_dim


@dataclass(frozen=True)
class AgentConfig(ConfigBase):
    """What defines the network (everything :meth:`Agent.from_pretrained` needs)."""

    obs_dim: int
    act_dim: int = 3
    hidden_size: int = 64
    """width of the two hidden layers of actor and critic"""
    init_logstd: float = -0.5
    """initial log standard deviation of the Gaussian policy"""
    encoder: str = "mlp"
    """mlp (kinematic observation) or cnn (front-view image + speed: the paper's residual CNN, one per head)"""
    action_dist: str = "gaussian"
    """gaussian (samples clipped by the env; an agent folder without this key is one) or tanh_gaussian (squashed
    onto the box [action_low, action_high]: the deterministic action is inside it)"""
    action_low: tuple[float, ...] | None = None
    """tanh_gaussian: the box's lower bounds (default: the taxonomy's [steer, throttle, brake] box for 3
    actions, -1 otherwise); unused by gaussian"""
    action_high: tuple[float, ...] | None = None
    """tanh_gaussian: the box's upper bounds (default: 1)"""

    def validate(self) -> None:
        if self.encoder not in ("mlp", "cnn"):
            raise ValueError(f"AgentConfig.encoder: expected mlp or cnn, got {self.encoder!r}")
        if self.action_dist not in ACTION_DISTS:
            raise ValueError(f"AgentConfig.action_dist: expected one of {ACTION_DISTS}, got {self.action_dist!r}")
        if self.action_dist == "tanh_gaussian":
            default_low, default_high = default_box(self.act_dim)
            low = self.action_low if self.action_low is not None else default_low
            high = self.action_high if self.action_high is not None else default_high
            low, high = tuple(float(v) for v in low), tuple(float(v) for v in high)
            if len(low) != self.act_dim or len(high) != self.act_dim or not all(lo < hi for lo, hi in zip(low, high)):
                raise ValueError(
                    f"AgentConfig: action_low / action_high must be {self.act_dim} bounds with low < high, "
                    f"got {low} / {high}"
                )
            object.__setattr__(self, "action_low", low)
            object.__setattr__(self, "action_high", high)
        if self.obs_dim < 1 or self.act_dim < 1 or self.hidden_size < 1:
            raise ValueError(f"AgentConfig: obs_dim, act_dim and hidden_size must be >= 1, got {self}")


def _layer(i: int, o: int, std: float = float(np.sqrt(2)), bias: float = 0.0) -> nn.Linear:
    """cleanrl's orthogonal initialisation."""
    lin = nn.Linear(i, o)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.constant_(lin.bias, bias)
    return lin


class Agent(nn.Module):
    """Gaussian actor (tanh MLP, state-independent std; optionally tanh-squashed onto the box) and critic;
    actions are [steer, throttle, brake]."""

    def __init__(self, config: AgentConfig) -> None:
        super().__init__()
        self.config = config
        h = config.hidden_size
        enc_dim = h if config.encoder == "cnn" else config.obs_dim

        def encoders() -> list[nn.Module]:
            if config.encoder == "cnn":
                from rl_eval.algos.cnn import ResidualCNN

                return [ResidualCNN(out_dim=h)]
            return []

        self.critic = nn.Sequential(
            *encoders(), _layer(enc_dim, h), nn.Tanh(), _layer(h, h), nn.Tanh(), _layer(h, 1, 1.0)
        )
        self.actor_mean = nn.Sequential(
            *encoders(), _layer(enc_dim, h), nn.Tanh(), _layer(h, h), nn.Tanh(), _layer(h, config.act_dim, 0.01)
        )
        # start near "drive gently forward": throttle 0.5, no brake (tanh_gaussian: raw [0, 0, -1] is throttle 0.5,
        # brake 0.12, where tanh is not yet flat, so braking can still be learned; raw brake 0 would be brake 0.5)
        start = [0.0, 0.0, -1.0] if config.action_dist == "tanh_gaussian" else [0.0, 0.5, 0.0]
        with torch.no_grad():
            self.actor_mean[-1].bias.copy_(torch.tensor(start[: config.act_dim]))
        self.actor_logstd = nn.Parameter(torch.full((1, config.act_dim), float(config.init_logstd)))
        # not parameters nor buffers: a gaussian agent's state_dict (and its saved weights) is what it always was
        self._squash = config.action_dist == "tanh_gaussian"
        if self._squash:
            low, high = (
                torch.tensor(b, dtype=torch.float32).unsqueeze(0) for b in (config.action_low, config.action_high)
            )
            self._center, self._half = (high + low) / 2, (high - low) / 2
            self._log_half = torch.log(self._half)
            self._log_half_np = self._log_half.numpy()

        def linears(seq: nn.Sequential):  # (weight, bias) per layer of a plain MLP head: the rollout's fast path
            mods = list(seq)
            if len(mods) != 5 or not all(isinstance(m, nn.Linear) for m in mods[::2]):
                return None
            return tuple((m.weight, m.bias) for m in mods[::2])

        self._actor_layers, self._critic_layers = linears(self.actor_mean), linears(self.critic)
        self._std_cache = None

    # ---- the action distribution -----------------------------------------------------------------
    # Every learner stores and scores the distribution's *raw* sample u (the Gaussian's draw): for
    # ``gaussian`` the env gets u itself and clips it; for ``tanh_gaussian`` it gets
    # ``env_action(u) = center + half * tanh(u)``, inside the box. ``raw_action`` maps an action of the
    # box (the coach's a_h) back to u. Log-probabilities are densities of the action the env got.
    def _mlp(self, layers: tuple, seq: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        """``seq(x)`` without nn.Module's call overhead: the same kernels on the same tensors, so the same bits."""
        if layers is None:  # a CNN encoder: the modules themselves
            return seq(x)
        (w1, b1), (w2, b2), (w3, b3) = layers
        return F.linear(torch.tanh(F.linear(torch.tanh(F.linear(x, w1, b1)), w2, b2)), w3, b3)

    def _std_terms(self) -> tuple[torch.Tensor, torch.Tensor, np.ndarray, np.ndarray, np.ndarray]:
        """(std, 2 var) of the actor's current log-std, and numpy float32 copies of std, 2 var and the log-std for
        :meth:`act`, cached until the parameter changes (its version). 2 var is computed as the distribution's own
        log-density computes it (gaussian: 2 std^2; tanh_gaussian: 2 exp(2 logstd))."""
        version = self.actor_logstd._version
        if self._std_cache is None or self._std_cache[0] != version:
            with torch.no_grad():
                std = torch.exp(self.actor_logstd)
                two_var = 2 * torch.exp(2 * self.actor_logstd) if self._squash else 2 * std**2
                arrays = (t.detach().numpy().copy() for t in (std, two_var, self.actor_logstd))
                self._std_cache = (version, std, two_var, *arrays)
        return self._std_cache[1:]

    def _squash_correction(self, u: torch.Tensor) -> torch.Tensor:
        """Per component log |d env_action / du| = log(half) + log(1 - tanh(u)^2), in the stable form
        ``2 (log 2 - u - softplus(-2u))`` (no cancellation for large |u|)."""
        return self._log_half + 2.0 * (LOG_2 - u - F.softplus(-2.0 * u))

    def _log_prob_components_of(
        self, mean: torch.Tensor, u: torch.Tensor, two_var: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The tanh_gaussian's per-component log density of ``env_action(u)`` (one formula for rollout and update;
        the rollout passes its cached ``two_var``, the same bits)."""
        logstd = self.actor_logstd
        if two_var is None:
            two_var = 2 * torch.exp(2 * logstd)
        normal = -((u - mean) ** 2) / two_var - logstd - LOG_SQRT_2PI
        return normal - self._squash_correction(u)

    def env_action(self, u: torch.Tensor) -> torch.Tensor:
        """What the env gets for the raw sample ``u``: u itself (gaussian: the env clips it) or the box point."""
        if not self._squash:
            return u
        return self._center + self._half * torch.tanh(u)

    def raw_action(
        self, action: torch.Tensor, raw: torch.Tensor | None = None, executed: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The raw sample that gives ``action`` (the coach's a_h): the inverse of :meth:`env_action`.

        tanh_gaussian: an action on the box edge (brake = 1, throttle = 0) has no finite pre-image, so it is
        clamped to ``(-1 + SQUASH_EPS, 1 - SQUASH_EPS)`` of the range before atanh. With the agent's own raw
        sample ``raw`` and the action it ``executed``, the components of ``action`` the coach left alone
        (equal to ``executed``) keep ``raw`` exactly. gaussian: ``action`` itself.
        """
        if not self._squash:
            return action
        y = torch.clamp((action - self._center) / self._half, -1.0 + SQUASH_EPS, 1.0 - SQUASH_EPS)
        u = torch.atanh(y)
        if raw is not None and executed is not None:
            u = torch.where(action == executed, raw, u)
        return u

    # ---- what the learners call ------------------------------------------------------------
    def get_value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(x)

    def dist(self, x: torch.Tensor) -> torch.distributions.Normal:
        """The Gaussian over the raw sample u (for tanh_gaussian: before the squashing)."""
        mean = self.actor_mean(x)
        return torch.distributions.Normal(mean, torch.exp(self.actor_logstd.expand_as(mean)), validate_args=False)

    def act(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rollout fast path: (raw sample u, its log-prob, value), no gradients, no distribution object.

        The env gets :meth:`env_action` of u. Bit for bit what the plain module calls give: the networks, the
        draw, softplus and the sum are torch's kernels; the log-density's arithmetic on the (1, act_dim) rows is
        numpy's, because torch's dispatch (5-10 us an op) costs more than the arithmetic, and numpy rounds the same
        float32 additions, products and quotients the same way (IEEE; ``test_action_dist`` checks the bits).
        """
        with torch.inference_mode():
            mean = self._mlp(self._actor_layers, self.actor_mean, x)
            noise = torch.randn_like(mean)
            value = self._mlp(self._critic_layers, self.critic, x)
        _, _, std, two_var, logstd = self._std_terms()
        m = mean.numpy()
        a = m + std * noise.numpy()
        d = a - m
        logp = -(d * d) / two_var - logstd - _F32_LOG_SQRT_2PI
        if self._squash:  # _log_prob_components_of: normal - (log half + 2 (log 2 - u - softplus(-2u)))
            with torch.inference_mode():
                softplus = F.softplus(torch.from_numpy(a * _F32_MINUS_2)).numpy()
            logp -= ((_F32_LOG_2 - a) - softplus) * _F32_2 + self._log_half_np
        with torch.inference_mode():
            return torch.from_numpy(a), torch.from_numpy(logp).sum(1), value

    def log_prob_components(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """(n, act_dim) log densities per component of the action ``env_action(u)`` (they sum to the log-prob)."""
        if self._squash:
            return self._log_prob_components_of(self.actor_mean(x), u)
        return self.dist(x).log_prob(u)

    def log_prob(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(action | x) for a raw sample ``action`` (u; :meth:`raw_action` maps a box action to it)."""
        if self._squash:
            return self.log_prob_components(x, action).sum(1)
        mean = self.actor_mean(x)
        std = torch.exp(self.actor_logstd)
        return (-((action - mean) ** 2) / (2 * std**2) - self.actor_logstd - LOG_SQRT_2PI).sum(1)

    def get_action_and_value(self, x: torch.Tensor, action: torch.Tensor | None = None):
        """cleanrl's (raw action, log-prob, entropy, value) for the update.

        The entropy is the Gaussian's over u (for tanh_gaussian the squashed density has no closed form).
        """
        d = self.dist(x)
        if action is None:
            action = d.sample()
        if self._squash:
            logp = self._log_prob_components_of(d.loc, action).sum(1)
        else:
            logp = d.log_prob(action).sum(1)
        return action, logp, d.entropy().sum(1), self.critic(x)

    def policy(self, deterministic: bool = True, seed: int = 0) -> Callable[[np.ndarray], np.ndarray]:
        """obs -> action for evaluation: the env action of the Gaussian's mean when deterministic (gaussian: the
        mean, which the env clips; tanh_gaussian: ``center + half * tanh(mean)``, inside the box), else of a
        seeded sample."""
        gen = torch.Generator().manual_seed(seed)

        def act(obs: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                x = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
                mean = self.actor_mean(x)
                if deterministic:
                    return self.env_action(mean)[0].numpy()
                std = torch.exp(self.actor_logstd)
                return self.env_action(mean + std * torch.randn(mean.shape, generator=gen))[0].numpy()

        return act

    def mean_policy(self, nodes: int = MEAN_ACTION_NODES) -> Callable[[np.ndarray], np.ndarray]:
        """obs -> the mean of the env actions the policy samples, E[env_action(u)], u ~ N(mean, std^2) per component:
        deterministic, and the average of what the sampled driver does. tanh_gaussian: ``center + half * tanh(mean)``
        is the median, which throttles harder and brakes less than the samples do where tanh bends; its mean is
        computed by Gauss-Hermite quadrature with ``nodes`` nodes per component (error ~1e-6 here). gaussian: the env
        clips the samples, and the mean of a clipped normal has a closed form."""
        z, w = np.polynomial.hermite.hermgauss(nodes)
        z = torch.tensor(np.sqrt(2.0) * z, dtype=torch.float32)
        w = torch.tensor(w / np.sqrt(np.pi), dtype=torch.float32)
        if not self._squash:  # the box the env clips to
            low, high = (torch.tensor(b, dtype=torch.float64) for b in default_box(self.config.act_dim))

        def act(obs: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                x = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
                mean = self.actor_mean(x)
                std = torch.exp(self.actor_logstd)
                if self._squash:
                    u = mean.unsqueeze(-1) + std.unsqueeze(-1) * z  # (1, act_dim, nodes)
                    a = self._center.unsqueeze(-1) + self._half.unsqueeze(-1) * torch.tanh(u)
                    return (a * w).sum(-1)[0].numpy()
                m, s = mean.double()[0], std.double()[0]  # E[clip(u, lo, hi)] of u ~ N(m, s^2)
                al, be = (low - m) / s, (high - m) / s
                pdf = lambda t: torch.exp(-0.5 * t * t) / np.sqrt(2 * np.pi)  # noqa: E731
                cdf_a, cdf_b = torch.special.ndtr(al), torch.special.ndtr(be)
                e = low * cdf_a + high * (1 - cdf_b) + m * (cdf_b - cdf_a) + s * (pdf(al) - pdf(be))
                return e.float().numpy()

        return act

    def test_policy(self, protocol: str, seed: int = 0) -> Callable[[np.ndarray], np.ndarray]:
        """The policy a test protocol drives by (:data:`TEST_POLICIES`): ``deterministic`` (:meth:`policy`),
        ``sampled`` (:meth:`policy` with seeded samples) or ``mean`` (:meth:`mean_policy`)."""
        if protocol not in TEST_POLICIES:
            raise ValueError(f"test policy {protocol!r}: expected one of {', '.join(TEST_POLICIES)}")
        if protocol == "mean":
            return self.mean_policy()
        return self.policy(deterministic=protocol == "deterministic", seed=seed)

    # ---- a plain directory: config.json + model.safetensors ------------------------------------
    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json`` and ``model.safetensors`` into ``directory`` (atomically, each)."""
        from safetensors.torch import save

        d = Path(directory)
        atomic_write_bytes(d / WEIGHTS_NAME, save({k: v.detach().contiguous() for k, v in self.state_dict().items()}))
        atomic_write_json(d / CONFIG_NAME, asdict(self.config))
        return d

    @classmethod
    def from_pretrained(cls, directory: str | Path) -> "Agent":
        """Load what :meth:`save_pretrained` wrote; errors name the file and the problem."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        d = Path(directory)
        cfg_path, w_path = d / CONFIG_NAME, d / WEIGHTS_NAME
        for p in (cfg_path, w_path):
            if not p.is_file():
                raise FileNotFoundError(f"{p}: missing; an agent directory holds {CONFIG_NAME} and {WEIGHTS_NAME}")
        try:
            raw = json.loads(cfg_path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise ValueError(f"{cfg_path}: not valid JSON ({e})") from None
        known = {f.name for f in fields(AgentConfig)}
        if not isinstance(raw, dict) or set(raw) - known or "obs_dim" not in raw:
            raise ValueError(f"{cfg_path}: expected an object with keys {sorted(known)}, got {raw!r:.200}")
        try:
            agent = cls(AgentConfig(**raw))
            agent.load_state_dict(load_file(str(w_path)))
        except (SafetensorError, RuntimeError, TypeError, ValueError) as e:
            raise ValueError(f"{w_path}: does not fit {cfg_path} ({e})") from None
        return agent
