"""The agent every learner here trains: a Gaussian actor and a critic over ``[steer, throttle, brake]``.

Saved and loaded as a plain directory, like Hugging Face models::

    agent.save_pretrained("runs/x/agent")        # config.json + model.safetensors
    agent = Agent.from_pretrained("runs/x/agent")
    act = agent.policy()                           # obs -> action (the Gaussian mean)
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn as nn

from nli_taxonomy.atomic import atomic_write_json, atomic_write_bytes
from nli_taxonomy.config_base import ConfigBase

LOG_SQRT_2PI = 0.5 * float(np.log(2 * np.pi))
CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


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

    def validate(self) -> None:
        if self.encoder not in ("mlp", "cnn"):
            raise ValueError(f"AgentConfig.encoder: expected mlp or cnn, got {self.encoder!r}")
        if self.obs_dim < 1 or self.act_dim < 1 or self.hidden_size < 1:
            raise ValueError(f"AgentConfig: obs_dim, act_dim and hidden_size must be >= 1, got {self}")


def _layer(i: int, o: int, std: float = float(np.sqrt(2)), bias: float = 0.0) -> nn.Linear:
    """cleanrl's orthogonal initialisation."""
    lin = nn.Linear(i, o)
    nn.init.orthogonal_(lin.weight, std)
    nn.init.constant_(lin.bias, bias)
    return lin


class Agent(nn.Module):
    """Gaussian actor (tanh MLP, state-independent std) and critic; actions are [steer, throttle, brake]."""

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

        self.critic = nn.Sequential(*encoders(), _layer(enc_dim, h), nn.Tanh(), _layer(h, h), nn.Tanh(), _layer(h, 1, 1.0))
        self.actor_mean = nn.Sequential(
            *encoders(), _layer(enc_dim, h), nn.Tanh(), _layer(h, h), nn.Tanh(), _layer(h, config.act_dim, 0.01)
        )
        # start near "drive gently forward": throttle 0.5, no brake
        with torch.no_grad():
            self.actor_mean[-1].bias.copy_(torch.tensor([0.0, 0.5, 0.0][: config.act_dim]))
        self.actor_logstd = nn.Parameter(torch.full((1, config.act_dim), float(config.init_logstd)))

    # ---- what the learners call ------------------------------------------------------------
    def get_value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(x)

    def dist(self, x: torch.Tensor) -> torch.distributions.Normal:
        mean = self.actor_mean(x)
        return torch.distributions.Normal(mean, torch.exp(self.actor_logstd.expand_as(mean)))

    def act(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Rollout fast path: (sampled action, its log-prob, value) without building a distribution."""
        mean = self.actor_mean(x)
        std = torch.exp(self.actor_logstd)
        a = mean + std * torch.randn_like(mean)
        logp = (-((a - mean) ** 2) / (2 * std**2) - self.actor_logstd - LOG_SQRT_2PI).sum(1)
        return a, logp, self.critic(x)

    def log_prob(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        mean = self.actor_mean(x)
        std = torch.exp(self.actor_logstd)
        return (-((action - mean) ** 2) / (2 * std**2) - self.actor_logstd - LOG_SQRT_2PI).sum(1)

    def get_action_and_value(self, x: torch.Tensor, action: torch.Tensor | None = None):
        """cleanrl's (action, log-prob, entropy, value) for the update."""
        d = self.dist(x)
        if action is None:
            action = d.sample()
        return action, d.log_prob(action).sum(1), d.entropy().sum(1), self.critic(x)

    def policy(self, deterministic: bool = True, seed: int = 0) -> Callable[[np.ndarray], np.ndarray]:
        """obs -> action for evaluation: the Gaussian mean when deterministic, else a seeded sample."""
        gen = torch.Generator().manual_seed(seed)

        def act(obs: np.ndarray) -> np.ndarray:
            with torch.inference_mode():
                x = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
                mean = self.actor_mean(x)
                if deterministic:
                    return mean[0].numpy()
                std = torch.exp(self.actor_logstd)
                return (mean + std * torch.randn(mean.shape, generator=gen))[0].numpy()

        return act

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
