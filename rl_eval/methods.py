"""The methods of a comparison as registered objects, not names matched by ``if``.

A :class:`Method` carries its id (its results folder), its label (its row in the tables), its trainer,
its coach channel (oracle, text, voice, or none) and whether it trains with the BC term.
:func:`register_method` adds one (a new learner needs nothing else), :func:`get_method` finds one, and
:data:`METHODS` lists them. A trainer takes a :class:`TrainContext` and returns a :class:`Trained`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterator, Protocol

import numpy as np

from rl_eval.algos.callbacks import Callback
from rl_eval.coach import CoachConfig

if TYPE_CHECKING:  # pragma: no cover
    from rl_eval.algos.dyna_ppo import RewardModelConfig
    from rl_eval.algos.ppo import PPOConfig


class ComparisonSettings(Protocol):
    """What a method reads from its comparison's settings; :class:`rl_eval.config.ExperimentConfig` is one.

    Named here rather than imported: the config checks its method ids against this registry, so the
    registry cannot depend on the config (one direction, no cycle)."""

    ppo: PPOConfig
    coach: CoachConfig
    reward_model: RewardModelConfig
    total_timesteps: int
    override_bc_coef: float


@dataclass
class TrainContext:
    """What a trainer gets: the (wrapped) env, the settings, and the harness's hooks."""

    env: Any
    """the env wrapped in :class:`~rl_eval.wrappers.InstructionWrapper` (the coach, if any, speaks through it)"""
    cfg: ComparisonSettings
    method: "Method"
    seed: int
    ppo: PPOConfig
    """the PPO settings this run trains with: seed, budget and the method's BC weight filled in"""
    callback: Callback
    """the harness's hooks (:mod:`rl_eval.algos.callbacks`): the coach's schedule and the learning curve"""


@dataclass
class Trained:
    policy: Callable[[np.ndarray], np.ndarray]
    """the deterministic test policy"""
    agent: Any = None
    """the :class:`~rl_eval.algos.agent.Agent`, saved as the run's ``agent/`` (None: nothing to save)"""
    extra: dict[str, Any] = field(default_factory=dict)
    """added to result.json"""


@dataclass(frozen=True)
class Method:
    """One method of the comparison. ``id`` names its results folder; ``label`` its row in the tables."""

    id: str
    label: str
    trainer: Callable[[TrainContext], Trained]
    family: str
    """methods that differ only by channel share a family: ``dyna_ppo_nli``, ``dyna_ppo_nli_bc``, ``deep_coach``, ..."""
    channel: str | None = None
    """how the coach's words reach the agent (oracle, text, voice); None = no coach"""
    bc: bool = False
    """trains with the behaviour-cloning term, weight ExperimentConfig.override_bc_coef (beyond the paper)"""
    reward_model: bool = False
    """Dyna: the learned reward model relabels the rewards"""
    ppo_overrides: tuple[tuple[str, Any], ...] = ()
    """PPOConfig fields this method always trains with"""
    bc_overrides: tuple[tuple[str, Any], ...] = ()
    """:class:`~rl_eval.algos.ppo.BCConfig` fields (``PPOConfig.bc``) this method always trains with: how its BC
    term clones the coach (``components``, ``weighting``)"""
    coach_overrides: tuple[tuple[str, Any], ...] = ()
    """CoachConfig fields this method's coach always uses (Deep COACH: evaluative feedback only, more of it)"""
    nli: bool = False
    """the paper's NLI mechanism (``nli rl compare --channel`` switches these methods' channel)"""

    @property
    def coached(self) -> bool:
        return self.channel is not None

    @property
    def needs_classifier(self) -> bool:
        return self.channel in ("text", "voice")

    def bc_coef(self, cfg: ComparisonSettings) -> float:
        """The BC weight this method trains with: ExperimentConfig.override_bc_coef for BC methods, else 0."""
        return float(cfg.override_bc_coef) if self.bc else 0.0

    def with_channel(self, channel: str) -> "Method":
        """The same family on another channel (``dyna_ppo_nli_text`` -> ``dyna_ppo_nli_oracle``)."""
        if not self.coached:
            return self
        return get_method(f"{self.family}_{channel}")

    def ppo_config(self, cfg: ComparisonSettings, seed: int) -> PPOConfig:
        """The PPO settings of one run: the config's, with the run's seed and budget and this method's BC
        (``bc.coef`` its weight, :meth:`bc_coef`, and its :attr:`bc_overrides`)."""
        return replace(
            cfg.ppo,
            seed=seed,
            total_timesteps=cfg.total_timesteps,
            bc=replace(cfg.ppo.bc, coef=self.bc_coef(cfg), **dict(self.bc_overrides)),
            **dict(self.ppo_overrides),
        )

    def coach_config(self, cfg: ComparisonSettings, seed: int, root: Path) -> CoachConfig:
        c = replace(
            cfg.coach, channel=self.channel, seed=seed, cache_dir=cfg.coach.cache_dir or str(Path(root) / "voice_cache")
        )
        return replace(c, **dict(self.coach_overrides)) if self.coach_overrides else c

    def train(self, ctx: TrainContext) -> Trained:
        return self.trainer(ctx)


METHODS: dict[str, Method] = {}
"""every known method by id (:func:`register_method` adds one)"""


def register_method(method: Method) -> Method:
    """Add ``method`` to :data:`METHODS` (an id can be registered once)."""
    if method.id in METHODS:
        raise ValueError(f"method {method.id!r} is already registered")
    if method.channel not in (None, "oracle", "text", "voice"):
        raise ValueError(f"method {method.id!r}: unknown channel {method.channel!r}")
    METHODS[method.id] = method
    return method


def get_method(name: str) -> Method:
    """The registered method ``name``; a clear error lists the known ids."""
    m = METHODS.get(name)
    if m is None:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}")
    return m


class _Labels(Mapping):
    """``METHOD_LABELS[id]`` -> the table label, a live view of :data:`METHODS`."""

    def __getitem__(self, k: str) -> str:
        return METHODS[k].label

    def __iter__(self) -> Iterator[str]:
        return iter(METHODS)

    def __len__(self) -> int:
        return len(METHODS)


METHOD_LABELS: Mapping[str, str] = _Labels()


def _train_ppo(ctx: TrainContext) -> Trained:
    # looked up at call time (rl_eval.algos.ppo.train, not a reference taken at import): tests spy on it
    from rl_eval.algos import ppo

    rm = rewards = None
    if ctx.method.reward_model:
        from rl_eval.algos.dyna_ppo import DynaRewards, LinearRewardModel

        rm = LinearRewardModel(ctx.cfg.reward_model)
        rewards = DynaRewards(rm)
    agent = ppo.train(ctx.env, ctx.ppo, rewards=rewards, callback=ctx.callback)
    return Trained(agent.policy(), agent, {"beta": rm.beta.tolist() if rm is not None else None})


def _train_deep_coach(ctx: TrainContext) -> Trained:
    from rl_eval.baselines.deep_coach import DeepCoachConfig, train_deep_coach

    dc = DeepCoachConfig(
        total_timesteps=ctx.cfg.total_timesteps,
        seed=ctx.seed,
        hidden_size=ctx.cfg.ppo.hidden_size,
        num_steps=ctx.cfg.ppo.num_steps,
    )
    agent = train_deep_coach(ctx.env, dc, callback=ctx.callback)
    return Trained(agent.policy(), agent)


def _sb3_trainer(algo: str) -> Callable[[TrainContext], Trained]:
    def train(ctx: TrainContext) -> Trained:
        from rl_eval.baselines.sb3 import train_sb3

        # the same rollouts and minibatches as our PPO (the defaults: 1024 x 8 epochs x 128, SB3's reference run)
        model = train_sb3(
            algo,
            ctx.env,
            ctx.cfg.total_timesteps,
            ctx.seed,
            callback=ctx.callback,
            log_every=ctx.ppo.num_steps,
            n_steps=ctx.ppo.num_steps,
            batch_size=ctx.ppo.minibatch_size,
            n_epochs=ctx.ppo.update_epochs,
        )
        return Trained(lambda o: model.predict(o, deterministic=True)[0])

    train.__name__ = f"train_{algo}"
    return train


def _register_builtin_methods() -> None:
    register_method(Method("ppo", "PPO", _train_ppo, family="ppo"))
    register_method(Method("dyna_ppo", "DynaPPO", _train_ppo, family="dyna_ppo", reward_model=True))
    for ch in ("oracle", "text", "voice"):
        register_method(
            Method(
                f"dyna_ppo_nli_{ch}",
                f"DynaPPO+NLI ({ch})",
                _train_ppo,
                family="dyna_ppo_nli",
                channel=ch,
                reward_model=True,
                nli=True,
            )
        )
    for ch in ("oracle", "text", "voice"):
        register_method(
            Method(
                f"dyna_ppo_nli_bc_{ch}",
                f"DynaPPO+NLI+BC ({ch})",
                _train_ppo,
                family="dyna_ppo_nli_bc",
                channel=ch,
                bc=True,
                reward_model=True,
                nli=True,
            )
        )
    # issue 15: BC on the commanded components only, and weighted by advantage (AWR-style)
    masked = (("components", "commanded"),)
    for ch in ("oracle", "text", "voice"):
        register_method(
            Method(
                f"dyna_ppo_nli_bcc_{ch}",
                f"DynaPPO+NLI+BC commanded ({ch})",
                _train_ppo,
                family="dyna_ppo_nli_bcc",
                channel=ch,
                bc=True,
                reward_model=True,
                nli=True,
                bc_overrides=masked,
            )
        )
        register_method(
            Method(
                f"dyna_ppo_nli_awbc_{ch}",
                f"DynaPPO+NLI+AW-BC commanded ({ch})",
                _train_ppo,
                family="dyna_ppo_nli_awbc",
                channel=ch,
                bc=True,
                reward_model=True,
                nli=True,
                bc_overrides=masked + (("weighting", "advantage"),),
            )
        )
    # the bare family names ran (and still run) on the text channel, in their own results folders
    register_method(
        Method(
            "dyna_ppo_nli",
            "dyna_ppo_nli",
            _train_ppo,
            family="dyna_ppo_nli",
            channel="text",
            reward_model=True,
            nli=True,
        )
    )
    register_method(
        Method(
            "dyna_ppo_nli_bc",
            "dyna_ppo_nli_bc",
            _train_ppo,
            family="dyna_ppo_nli_bc",
            channel="text",
            bc=True,
            reward_model=True,
            nli=True,
        )
    )
    deep = (("kinds", "rewards"), ("praise_every_s", 1.0))  # evaluative feedback only, and more of it
    register_method(
        Method(
            "deep_coach",
            "Deep COACH (text)",
            _train_deep_coach,
            family="deep_coach",
            channel="text",
            coach_overrides=deep,
        )
    )
    for ch in ("text", "oracle", "voice"):
        register_method(
            Method(
                f"deep_coach_{ch}",
                f"Deep COACH ({ch})",
                _train_deep_coach,
                family="deep_coach",
                channel=ch,
                coach_overrides=deep,
            )
        )
    register_method(Method("sb3_ppo", "SB3 PPO", _sb3_trainer("sb3_ppo"), family="sb3_ppo"))
    register_method(Method("sb3_sac", "SB3 SAC", _sb3_trainer("sb3_sac"), family="sb3_sac"))


_register_builtin_methods()
