"""One comparison's configuration as data: :class:`ExperimentConfig`, read from TOML or JSON.

The packaged configurations are files: ``rl_eval/configs/*.toml`` (the presets, e.g. ``paper.toml``), loaded
by name or path with :func:`load_config` / :func:`preset` / :meth:`ExperimentConfig.from_file`. The tuning history
is data, not package code: ``benchmarks/data/rl_tuning/<pass>/<variant>.toml``, run by path
(``--config benchmarks/data/rl_tuning/pass4/bc0.5_start0.toml``). Unknown keys and wrongly typed values are
refused, naming the key (:mod:`nli_taxonomy.config_base`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nli_taxonomy.config_base import ConfigBase, ConfigError, read_config_file
from rl_eval.algos.agent import TEST_POLICIES
from rl_eval.algos.dyna_ppo import RewardModelConfig
from rl_eval.algos.ppo import PPOConfig
from rl_eval.coach import CoachConfig
from rl_eval.methods import get_method

CONFIG_DIR = Path(__file__).with_name("configs")
"""the packaged configurations: ``<name>.toml`` (a bare ``--config NAME``)"""
TUNING_DIR_IN_REPO = "benchmarks/data/rl_tuning"
"""where the tuning passes' variants are, in a checkout (data, not package code: run them by path)"""


@dataclass
class ExperimentConfig(ConfigBase):
    """One comparison: which methods on which tasks with which seeds, for how many env steps."""

    name: str = "compare"
    """the comparison's name (REPORT.md's title)"""
    methods: list[str] = field(default_factory=lambda: ["dyna_ppo", "dyna_ppo_nli_text"])
    """method ids, e.g. ppo, dyna_ppo, dyna_ppo_nli_{oracle,text,voice}, dyna_ppo_nli_bc_{oracle,text,voice}, deep_coach, sb3_ppo, sb3_sac"""
    tasks: list[str] = field(default_factory=lambda: ["full_lap"])
    """lane_following, full_lap, avoidance"""
    seeds: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5])
    """training seeds (one run per method x task x seed)"""
    total_timesteps: int = 12_288
    """env-step budget per run (the same for every method; a multiple of ppo.num_steps)"""
    eval_episodes: int = 100
    """test episodes per run for lane following (the paper: 100 for the success rate)"""
    lap_eval_episodes: int | None = 30
    """test episodes for the lap tasks (full_lap, avoidance: up to 813 steps each); None = eval_episodes"""
    curve_every_epochs: int = 1
    """evaluate for the learning curve every this many epochs"""
    curve_episodes: int = 3
    """test episodes per learning-curve point"""
    steps_target_pct: float = 90.0
    """lap completion the 'env steps to target' metric waits for"""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """PPO hyperparameters shared by every PPO-based method (seed, total_timesteps and bc.coef are set per run)"""
    reward_model: RewardModelConfig = field(default_factory=RewardModelConfig)
    """the Dyna methods' learned reward model"""
    coach: CoachConfig = field(default_factory=CoachConfig)
    """the simulated coach of the coached methods (the method sets the channel)"""
    override_bc_coef: float = 0.5
    """not in the paper: the behaviour-cloning weight of the ``dyna_ppo_nli_bc_*`` methods (every other method
    trains with 0); on seeds 0-9 of the paper preset, coach from rollout 0: lap 100.0% at 0.5, 98.0% at 1.0, the
    paper's method 32.6% (benchmarks/results/rl_compare/TUNING.md, fourth pass)"""
    lat_s: float = 0.5
    """the agent's preset latency: a voice reward applies g = lat * fps steps back"""
    observation: str = "kinematic"
    """kinematic (numpy features, fast) or front_view (image + speed; needs ppo.encoder = cnn)"""
    save_video: bool = True
    """render one test episode per method (first seed, full-lap-type task) in the report"""
    test_policy: str = "deterministic"
    """how test episodes (and the learning curve) drive: ``deterministic`` (the env action of the Gaussian's mean,
    the tables' protocol), ``sampled`` (actions sampled as in training, seeded: the driver that trained; the mean of
    a policy whose sampling noise, clipped to the action box, brakes now and then can be a faster driver than any it
    was trained as) or ``mean`` (the mean of the sampled env actions, :meth:`rl_eval.algos.agent.Agent.mean_policy`:
    deterministic, and on average the driver that trained; tanh(mean), the deterministic action of a tanh_gaussian
    policy, is the median)"""

    def validate(self) -> None:
        self.check_types(skip=("ppo", "reward_model", "coach"))
        for m in self.methods:
            get_method(m)
        from rl_eval.envs.racetrack import TASKS

        for t in self.tasks:
            if t not in TASKS:
                raise ValueError(f"ExperimentConfig.tasks: unknown task {t!r}; expected one of {TASKS}")
        if not self.seeds:
            raise ValueError("ExperimentConfig.seeds: need at least one seed")
        if not self.methods or not self.tasks:
            raise ValueError(f"ExperimentConfig.{'methods' if not self.methods else 'tasks'}: need at least one")
        for key in ("methods", "tasks", "seeds"):
            dup = sorted({x for x in getattr(self, key) if getattr(self, key).count(x) > 1}, key=str)
            if dup:
                raise ValueError(
                    f"ExperimentConfig.{key}: listed twice: {', '.join(map(str, dup))} "
                    "(each would be the same run folder)"
                )
        if any(s < 0 for s in self.seeds):
            raise ValueError(f"ExperimentConfig.seeds: seeds must be >= 0, got {[s for s in self.seeds if s < 0]}")
        for key in ("total_timesteps", "eval_episodes", "curve_every_epochs", "curve_episodes"):
            if getattr(self, key) < 1:
                raise ValueError(f"ExperimentConfig.{key} must be >= 1, got {getattr(self, key)}")
        if self.lap_eval_episodes is not None and self.lap_eval_episodes < 1:
            raise ValueError(f"ExperimentConfig.lap_eval_episodes must be >= 1 or None, got {self.lap_eval_episodes}")
        n = self.ppo.num_steps
        if self.total_timesteps % n:
            lo, hi = max(self.total_timesteps // n, 1) * n, (self.total_timesteps // n + 1) * n
            raise ValueError(
                f"ExperimentConfig.total_timesteps must be a multiple of ppo.num_steps ({n}), got "
                f"{self.total_timesteps}: training runs whole rollouts, so the budget would not be the "
                f"env steps trained; use {lo} or {hi}"
            )
        if not 0 < self.steps_target_pct <= 100:
            raise ValueError(f"ExperimentConfig.steps_target_pct must be in (0, 100], got {self.steps_target_pct}")
        if self.lat_s < 0 or self.override_bc_coef < 0:
            bad = "lat_s" if self.lat_s < 0 else "override_bc_coef"
            raise ValueError(f"ExperimentConfig.{bad} must be >= 0, got {getattr(self, bad)}")
        if self.ppo.bc.coef != 0:
            raise ValueError(
                f"ExperimentConfig: ppo.bc.coef = {self.ppo.bc.coef} (an older file's ppo.override_bc_coef) is not "
                "allowed: the BC weight comes from the method, not from the PPO settings. Set "
                "ExperimentConfig.override_bc_coef (the top-level `override_bc_coef` of a config file) and use a "
                "dyna_ppo_nli_bc_* method; every other method, the paper's dyna_ppo_nli_* included, trains with 0."
            )
        if self.ppo.takeover_subtypes:
            from nli_taxonomy.taxonomy import load_taxonomy

            known = load_taxonomy().action_ids()
            bad = [x for x in self.ppo.takeover_subtypes if x not in known]
            if bad:
                raise ValueError(
                    f"ExperimentConfig: ppo.takeover_subtypes {bad} are not action subtypes of the taxonomy; "
                    f"expected some of {list(known)}"
                )
        if self.test_policy not in TEST_POLICIES:
            raise ValueError(
                f"ExperimentConfig.test_policy: expected one of {', '.join(TEST_POLICIES)}, got {self.test_policy!r}"
            )
        if self.test_policy != "deterministic":
            sb3 = [m for m in self.methods if get_method(m).family.startswith("sb3_")]
            if sb3:
                raise ValueError(
                    f"ExperimentConfig.test_policy = {self.test_policy!r} needs our agents' Gaussian policy; {sb3} "
                    "are tested by SB3's own predict (use test_policy = 'deterministic')"
                )
        if self.observation not in ("kinematic", "front_view"):
            raise ValueError(
                f"ExperimentConfig.observation: expected kinematic or front_view, got {self.observation!r}"
            )
        if (self.observation == "front_view") != (self.ppo.encoder == "cnn"):
            raise ValueError(
                f"ExperimentConfig: observation {self.observation!r} needs ppo.encoder "
                f"{'cnn' if self.observation == 'front_view' else 'mlp'}, got {self.ppo.encoder!r}"
            )

    @classmethod
    def from_dict(cls, d: Any, where: str | None = "config") -> "ExperimentConfig":
        """Build from a (TOML/JSON) dict: unknown keys and wrongly typed values are refused, naming the key
        (:meth:`nli_taxonomy.config_base.ConfigBase.from_dict`, with ``where`` = ``config`` by default). An older
        file's keys are read as today's (:meth:`PPOConfig.migrate`: the flat BC keys into ``[ppo.bc]``)."""
        try:
            return super().from_dict(d, where=where)
        except ConfigError as e:  # a migrate hook's refusal does not know the file: name it
            if where and not str(e).startswith(f"{where}:"):
                raise ConfigError(f"{where}: {e}") from None
            raise

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "ExperimentConfig":
        """Load a TOML (``.toml``) or JSON (``.json``) ExperimentConfig file."""
        p = Path(path)
        d = read_config_file(p)
        if isinstance(d, dict) and "arms" in d:
            raise ValueError(
                f"{p}: is an ablation (it has [arms.NAME] tables), not one comparison: "
                "`nli rl compare --config` runs it, rl_eval.ablation.load_ablation reads it"
            )
        return cls.from_dict(d, where=str(p))

    load = from_file  # ConfigBase.load, with the ablation check


# ------------------------------------------------------------------------------------------------
# Named configurations: rl_eval/configs/*.toml
# ------------------------------------------------------------------------------------------------
def config_names() -> list[str]:
    """Every packaged config: ``ablation``, ``demo``, ``full``, ``paper``, ..."""
    return sorted(str(p.relative_to(CONFIG_DIR).with_suffix("")) for p in CONFIG_DIR.rglob("*.toml"))


def config_path(name: str) -> Path:
    """The packaged file of config ``name`` (``paper`` -> ``rl_eval/configs/paper.toml``)."""
    p = CONFIG_DIR / f"{name}.toml"
    if ".." in Path(name).parts or not p.is_file():
        top = [n for n in config_names() if "/" not in n]
        moved = ""
        if Path(name).parts[:1] == ("tuning",):  # the tuning passes were packaged configs until issue 22 (3)
            moved = (
                f"; the tuning passes moved out of the package: --config "
                f"{TUNING_DIR_IN_REPO}/{Path(name).relative_to('tuning')}.toml (a path)"
            )
        raise ValueError(
            f"unknown config {name!r}; packaged: {', '.join(top)} (`nli rl configs` lists them), or a "
            f"path to a .toml/.json ExperimentConfig file{moved}"
        )
    return p


def preset(name: str) -> ExperimentConfig:
    """A packaged config by name: ``smoke`` (tests, < 1 min), ``demo`` (<= 5 min), ``full`` (all methods),
    ``paper`` (the README comparison), ``reference`` (SB3), ``traffic``, ``ablation``; a tuning pass's
    variant is a file: :func:`load_config` with its path."""
    return ExperimentConfig.from_file(config_path(name))


def config_file(name_or_path: str | os.PathLike) -> Path:
    """The file of a packaged config name (``paper``) or of a path to a TOML/JSON file."""
    p = Path(name_or_path)
    if p.is_file() or p.suffix in (".toml", ".json"):
        return p
    return config_path(str(name_or_path))


def load_config(name_or_path: str | os.PathLike) -> ExperimentConfig:
    """A packaged config name (``paper``) or a path to a TOML/JSON ExperimentConfig file."""
    return ExperimentConfig.from_file(config_file(name_or_path))


def config_description(name: str) -> str:
    """The first comment line of a packaged config file."""
    for line in config_path(name).read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""
