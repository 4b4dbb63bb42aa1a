"""One comparison's configuration as data: :class:`ExperimentConfig`, read from TOML or JSON.

The packaged configurations are files: ``rl_eval/configs/*.toml`` (the presets, e.g. ``paper.toml``)
and ``rl_eval/configs/tuning/`` (the tuning passes), loaded by :func:`load_config` / :func:`preset` /
:meth:`ExperimentConfig.from_file`. Unknown keys and wrongly typed values are refused, naming the key.
"""

from __future__ import annotations

import json
import os
import types
import typing
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from rl_eval.algos.dyna_ppo import RewardModelConfig
from rl_eval.algos.ppo import PPOConfig
from rl_eval.coach import CoachConfig
from rl_eval.methods import get_method

CONFIG_DIR = Path(__file__).with_name("configs")
"""the packaged configurations: ``<name>.toml`` (a bare ``--config NAME``)"""


@dataclass
class ExperimentConfig:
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
    """PPO hyperparameters shared by every PPO-based method (seed, total_timesteps and override_bc_coef are set per run)"""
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
    """how test episodes (and the learning curve) drive: ``deterministic`` (the Gaussian's mean, the tables'
    protocol) or ``sampled`` (actions sampled as in training, seeded: the driver that trained; the mean of a
    policy whose sampling noise, clipped to the action box, brakes now and then can be a faster driver than
    any it was trained as)"""

    def __post_init__(self) -> None:
        _check_types(self, type(self), "ExperimentConfig", skip=("ppo", "reward_model", "coach"))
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
                raise ValueError(f"ExperimentConfig.{key}: listed twice: {', '.join(map(str, dup))} "
                                 "(each would be the same run folder)")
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
            raise ValueError(f"ExperimentConfig.total_timesteps must be a multiple of ppo.num_steps ({n}), got "
                             f"{self.total_timesteps}: training runs whole rollouts, so the budget would not be the "
                             f"env steps trained; use {lo} or {hi}")
        if not 0 < self.steps_target_pct <= 100:
            raise ValueError(f"ExperimentConfig.steps_target_pct must be in (0, 100], got {self.steps_target_pct}")
        if self.lat_s < 0 or self.override_bc_coef < 0:
            bad = "lat_s" if self.lat_s < 0 else "override_bc_coef"
            raise ValueError(f"ExperimentConfig.{bad} must be >= 0, got {getattr(self, bad)}")
        if self.ppo.override_bc_coef != 0:
            raise ValueError(
                f"ExperimentConfig: ppo.override_bc_coef = {self.ppo.override_bc_coef} is not allowed: the BC weight "
                "comes from the method, not from the PPO settings. Set ExperimentConfig.override_bc_coef (the "
                "top-level `override_bc_coef` of a config file) and use a dyna_ppo_nli_bc_* method; every other "
                "method, the paper's dyna_ppo_nli_* included, trains with 0.")
        if self.ppo.takeover_subtypes:
            from nli_taxonomy.taxonomy import load_taxonomy

            known = load_taxonomy().action_ids()
            bad = [x for x in self.ppo.takeover_subtypes if x not in known]
            if bad:
                raise ValueError(f"ExperimentConfig: ppo.takeover_subtypes {bad} are not action subtypes of the taxonomy; "
                                 f"expected some of {list(known)}")
        if self.test_policy not in ("deterministic", "sampled"):
            raise ValueError(f"ExperimentConfig.test_policy: expected deterministic or sampled, got {self.test_policy!r}")
        if self.test_policy == "sampled":
            sb3 = [m for m in self.methods if get_method(m).family.startswith("sb3_")]
            if sb3:
                raise ValueError(f"ExperimentConfig.test_policy = 'sampled' needs our agents' Gaussian policy; {sb3} "
                                 "are tested by SB3's own predict (use test_policy = 'deterministic')")
        if self.observation not in ("kinematic", "front_view"):
            raise ValueError(f"ExperimentConfig.observation: expected kinematic or front_view, got {self.observation!r}")
        if (self.observation == "front_view") != (self.ppo.encoder == "cnn"):
            raise ValueError(f"ExperimentConfig: observation {self.observation!r} needs ppo.encoder "
                             f"{'cnn' if self.observation == 'front_view' else 'mlp'}, got {self.ppo.encoder!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["reward_model"] = self.reward_model.to_dict()
        d["ppo"] = self.ppo.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "config") -> "ExperimentConfig":
        """Build from a (TOML/JSON) dict: unknown keys and wrongly typed values are refused, naming the key."""
        if not isinstance(d, dict):
            raise ValueError(f"{where}: expected a table of ExperimentConfig fields, got {type(d).__name__}")
        _check_keys(d, cls, where, "")
        d = dict(d)
        errors = _type_errors(d, cls, "", skip=_SUBCONFIGS)
        for k, typ in _SUBCONFIGS.items():
            if k in d:
                if not isinstance(d[k], dict):
                    errors.append(f"{k}: expected a table of {typ.__name__} fields, got {type(d[k]).__name__} {d[k]!r}")
                    continue
                sub = dict(d[k])
                _check_keys(sub, typ, where, k)
                errors += _type_errors(sub, typ, f"{k}.")
        if errors:
            raise ValueError(f"{where}: " + "; ".join(errors))
        d = _coerce(d, cls)
        for k, typ in _SUBCONFIGS.items():
            if k in d:
                d[k] = typ(**_coerce(dict(d[k]), typ))
        try:
            return cls(**d)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "ExperimentConfig":
        """Load a TOML (``.toml``) or JSON (``.json``) ExperimentConfig file."""
        p = Path(path)
        d = read_config_file(p)
        if isinstance(d, dict) and "arms" in d:
            raise ValueError(f"{p}: is an ablation (it has [arms.NAME] tables), not one comparison: "
                             "`nli rl compare --config` runs it, rl_eval.ablation.load_ablation reads it")
        return cls.from_dict(d, where=str(p))


def read_config_file(path: str | os.PathLike) -> Any:
    """The data of a ``.toml`` or ``.json`` config file; every error names the file."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: config file not found")
    text = p.read_text(encoding="utf-8")
    if p.suffix == ".toml":
        import tomllib

        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"{p}: not valid TOML: {e}") from None
    if p.suffix == ".json":
        try:
            return json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: not valid JSON: {e}") from None
    raise ValueError(f"{p}: a config file must end in .toml or .json")


_SUBCONFIGS = {"ppo": PPOConfig, "reward_model": RewardModelConfig, "coach": CoachConfig}


def _check_keys(d: dict, typ: type, where: str, prefix: str) -> None:
    known = {f.name for f in fields(typ)}
    bad = set(d) - known
    if bad:
        inside = f" in {prefix!r}" if prefix else ""
        raise ValueError(f"{where}: unknown key(s) {sorted(bad)}{inside}; allowed: {sorted(known)}")


def _type_name(t: Any) -> str:
    origin = typing.get_origin(t)
    if origin in (typing.Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _type_name(a) for a in typing.get_args(t))
    if origin in (list, tuple):
        args = typing.get_args(t)
        inner = _type_name(args[0]) if args else "value"
        return f"a list of {inner}" + (f" ({len(args)} values)" if origin is tuple and Ellipsis not in args else "")
    return getattr(t, "__name__", str(t))


def _type_ok(v: Any, t: Any) -> bool:
    origin = typing.get_origin(t)
    if t is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(v, a) for a in typing.get_args(t))
    if t is type(None):
        return v is None
    if t is bool:
        return isinstance(v, bool)
    if t is int:
        return isinstance(v, int) and not isinstance(v, bool)
    if t is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if t is str:
        return isinstance(v, str)
    if origin is list:
        (a,) = typing.get_args(t) or (Any,)
        return isinstance(v, list) and all(_type_ok(x, a) for x in v)
    if origin is tuple:
        args = typing.get_args(t)
        if not isinstance(v, (list, tuple)):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_type_ok(x, args[0]) for x in v)
        return len(v) == len(args) and all(_type_ok(x, a) for x, a in zip(v, args))
    if origin is dict or t is dict:
        return isinstance(v, dict)
    if isinstance(t, type):
        return isinstance(v, t)
    return True  # a hint we do not model: the dataclass's own checks decide


def _type_errors(d: dict, typ: type, prefix: str, skip=()) -> list[str]:
    hints = typing.get_type_hints(typ)
    out = []
    for k, v in d.items():
        if k in skip or k not in hints:
            continue
        if not _type_ok(v, hints[k]):
            out.append(f"{prefix}{k}: expected {_type_name(hints[k])}, got {type(v).__name__} {v!r}")
    return out


def _check_types(obj: Any, typ: type, where: str, skip=()) -> None:
    errors = _type_errors({f.name: getattr(obj, f.name) for f in fields(typ)}, typ, f"{where}.", skip=skip)
    if errors:
        raise ValueError("; ".join(errors))


def _coerce(d: dict, typ: type) -> dict:
    """ints where floats are declared -> float; lists where tuples are declared -> tuple."""
    hints = typing.get_type_hints(typ)
    for k, v in list(d.items()):
        t = hints.get(k)
        args = [a for a in typing.get_args(t) if a is not type(None)] if typing.get_args(t) else []
        if (t is float or (float in args and len(args) == 1)) and isinstance(v, int) and not isinstance(v, bool):
            d[k] = float(v)
        elif typing.get_origin(t) is tuple and isinstance(v, list):
            d[k] = tuple(float(x) if typing.get_args(t)[0] is float else x for x in v)
    return d


# ------------------------------------------------------------------------------------------------
# Named configurations: rl_eval/configs/*.toml
# ------------------------------------------------------------------------------------------------
def config_names() -> list[str]:
    """Every packaged config: ``smoke``, ``paper``, ..., ``tuning/pass4_bc_seeds0-9/bc0.5_start0``, ..."""
    return sorted(str(p.relative_to(CONFIG_DIR).with_suffix("")) for p in CONFIG_DIR.rglob("*.toml"))


def config_path(name: str) -> Path:
    """The packaged file of config ``name`` (``paper`` -> ``rl_eval/configs/paper.toml``)."""
    p = CONFIG_DIR / f"{name}.toml"
    if ".." in Path(name).parts or not p.is_file():
        top = [n for n in config_names() if "/" not in n]
        raise ValueError(f"unknown config {name!r}; packaged: {', '.join(top)} (and tuning/...: `nli rl configs` "
                         "lists them all), or a path to a .toml/.json ExperimentConfig file")
    return p


def preset(name: str) -> ExperimentConfig:
    """A packaged config by name: ``smoke`` (tests, < 1 min), ``demo`` (<= 5 min), ``full`` (all methods),
    ``paper`` (the README comparison), ``reference`` (SB3), ``tuning/...`` (the tuning passes)."""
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
