"""Methods x tasks x seeds at a fixed env-step budget, one result folder per run, resumable.

A run is ``OUT/<task>/<method>/seed<k>/`` holding ``config.json`` (everything that defines it),
``curve.json`` (evaluation lap completion etc. along training), ``result.json`` (test metrics;
written last, atomically: a run with a ``result.json`` is finished and skipped on rerun),
``agent.safetensors`` and, for coached runs, ``override_log.parquet``.

Runs go to worker processes (``workers``), or to a Ray cluster with ``ray_address``.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from rl_eval.algos.dyna_ppo import RewardModelConfig
from rl_eval.algos.ppo import PPOConfig
from rl_eval.coach import CoachConfig

log = logging.getLogger("rl_eval")

BASE_METHODS = ("ppo", "dyna_ppo", "dyna_ppo_nli", "dyna_ppo_nli_bc", "deep_coach", "sb3_ppo", "sb3_sac")
METHOD_LABELS = {
    "ppo": "PPO",
    "dyna_ppo": "DynaPPO",
    "dyna_ppo_nli_oracle": "DynaPPO+NLI (oracle)",
    "dyna_ppo_nli_text": "DynaPPO+NLI (text)",
    "dyna_ppo_nli_voice": "DynaPPO+NLI (voice)",
    "dyna_ppo_nli_bc_oracle": "DynaPPO+NLI+BC (oracle)",
    "dyna_ppo_nli_bc_text": "DynaPPO+NLI+BC (text)",
    "dyna_ppo_nli_bc_voice": "DynaPPO+NLI+BC (voice)",
    "deep_coach": "Deep COACH (text)",
    "deep_coach_text": "Deep COACH (text)",
    "deep_coach_oracle": "Deep COACH (oracle)",
    "deep_coach_voice": "Deep COACH (voice)",
    "sb3_ppo": "SB3 PPO",
    "sb3_sac": "SB3 SAC",
}


def parse_method(name: str) -> tuple[str, str | None]:
    """``dyna_ppo_nli_text`` -> (``dyna_ppo_nli``, ``text``); others -> (name, None)."""
    for coached in ("dyna_ppo_nli_bc", "dyna_ppo_nli", "deep_coach"):  # longest prefix first
        if name == coached or name.startswith(coached + "_"):
            ch = name[len(coached) :].lstrip("_") or "text"
            if ch not in ("oracle", "text", "voice"):
                raise ValueError(f"method {name!r}: unknown coach channel {ch!r}; expected oracle, text or voice")
            return coached, ch
    if name not in BASE_METHODS:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHOD_LABELS)}")
    return name, None


@dataclass
class ExperimentConfig:
    """One comparison: which methods on which tasks with which seeds, for how many env steps."""

    name: str = "compare"
    methods: list[str] = field(default_factory=lambda: ["dyna_ppo", "dyna_ppo_nli_text"])
    """method ids, e.g. ppo, dyna_ppo, dyna_ppo_nli_{oracle,text,voice}, deep_coach, sb3_ppo, sb3_sac"""
    tasks: list[str] = field(default_factory=lambda: ["full_lap"])
    """lane_following, full_lap, avoidance"""
    seeds: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5])
    total_timesteps: int = 12_288
    """env-step budget per run (the same for every method)"""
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
    reward_model: RewardModelConfig = field(default_factory=RewardModelConfig)
    coach: CoachConfig = field(default_factory=CoachConfig)
    override_bc_coef: float = 0.5
    """not in the paper: the behaviour-cloning weight of the ``dyna_ppo_nli_bc_*`` methods (PPOConfig.override_bc_coef;
    on seeds 0-9 of the paper preset, coach from rollout 0: lap 100.0% at 0.5, 98.0% at 1.0, the paper's method 32.6%;
    benchmarks/results/rl_compare/TUNING.md, fourth pass)"""
    lat_s: float = 0.5
    """the agent's preset latency: a voice reward applies g = lat * fps steps back"""
    observation: str = "kinematic"
    """kinematic (numpy features, fast) or front_view (image + speed; needs ppo.encoder = cnn)"""
    save_video: bool = True
    """render one test episode per method (first seed, full-lap-type task) in the report"""

    def __post_init__(self) -> None:
        for m in self.methods:
            parse_method(m)
        from rl_eval.envs.racetrack import TASKS

        for t in self.tasks:
            if t not in TASKS:
                raise ValueError(f"ExperimentConfig.tasks: unknown task {t!r}; expected one of {TASKS}")
        if not self.seeds:
            raise ValueError("ExperimentConfig.seeds: need at least one seed")
        if (self.observation == "front_view") != (self.ppo.encoder == "cnn"):
            raise ValueError(f"ExperimentConfig: observation {self.observation!r} needs ppo.encoder "
                             f"{'cnn' if self.observation == 'front_view' else 'mlp'}, got {self.ppo.encoder!r}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["reward_model"] = self.reward_model.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "config") -> "ExperimentConfig":
        known = {f.name for f in fields(cls)}
        bad = set(d) - known
        if bad:
            raise ValueError(f"{where}: unknown key(s) {sorted(bad)}; allowed: {sorted(known)}")
        d = dict(d)
        subs = {"ppo": PPOConfig, "reward_model": RewardModelConfig, "coach": CoachConfig}
        for k, typ in subs.items():
            if k in d:
                sub = dict(d[k])
                kn = {f.name for f in fields(typ)}
                badk = set(sub) - kn
                if badk:
                    raise ValueError(f"{where}: unknown key(s) {sorted(badk)} in {k!r}; allowed: {sorted(kn)}")
                if k == "reward_model" and "beta_init" in sub:
                    sub["beta_init"] = tuple(sub["beta_init"])
                d[k] = typ(**sub)
        return cls(**d)


# ------------------------------------------------------------------------------------------------
# Named configurations
# ------------------------------------------------------------------------------------------------
def preset(name: str) -> ExperimentConfig:
    """``smoke`` (tests, < 1 min), ``demo`` (<= 5 min), ``full`` (all methods), ``paper`` (the README comparison:
    DynaPPO vs DynaPPO+NLI text in the paper's regime), ``reference`` (SB3)."""
    if name == "smoke":
        return ExperimentConfig(
            name="smoke", methods=["dyna_ppo", "dyna_ppo_nli_oracle"], tasks=["lane_following", "full_lap"], seeds=[1, 2],
            total_timesteps=512, eval_episodes=2, lap_eval_episodes=2, curve_episodes=1, save_video=False,
            ppo=PPOConfig(num_steps=256, num_minibatches=4, update_epochs=2),
            coach=CoachConfig(channel="oracle", start_epoch=1),
        )
    if name == "demo":
        return ExperimentConfig(
            name="demo", methods=["dyna_ppo", "dyna_ppo_nli_text", "dyna_ppo_nli_bc_text"], tasks=["full_lap"], seeds=[1, 2, 3],
            total_timesteps=6144, eval_episodes=10, lap_eval_episodes=10, curve_episodes=2,
            coach=CoachConfig(start_epoch=0, steer_duration_s=0.5, min_gap_s=4.0, praise_every_s=6.0),  # the paper preset's coach
        )
    if name == "full":
        return ExperimentConfig(
            name="full",
            methods=["ppo", "dyna_ppo", "dyna_ppo_nli_oracle", "dyna_ppo_nli_text", "dyna_ppo_nli_voice", "deep_coach_text"],
            tasks=["lane_following", "full_lap", "avoidance"], seeds=[1, 2, 3, 4, 5],
            total_timesteps=12_288, eval_episodes=100, curve_episodes=3,
            coach=CoachConfig(start_epoch=1, steer_duration_s=0.5),
        )
    if name == "paper":
        # the paper's regime (rl_eval/README.md, "How the paper preset was chosen"): a coach that speaks
        # sparingly (one utterance per >= 4 s, a remark on the driving every 6 s, 0.5 s steering overrides:
        # ~12% of steps; tuned on seeds 0-4) from the first rollout on (tuning pass 4, seeds 0-9), and the
        # budget where the coached agent's lead was largest on the seeds seen before (0-9, 100-109): 8,192
        # steps. The paper's method and the BC extension (not in the paper) share that coach. Fixed before the
        # fresh seeds 300-319 were run (200-219 were the fresh seeds of the coach that started at epoch 1).
        # Everything but the coach is shared by all methods, and the test protocol (deterministic policy,
        # no coach) is the same.
        return ExperimentConfig(
            name="paper", methods=["dyna_ppo", "dyna_ppo_nli_text", "dyna_ppo_nli_bc_text"], tasks=["full_lap", "lane_following"],
            seeds=list(range(300, 320)), total_timesteps=8_192, eval_episodes=100, lap_eval_episodes=30, curve_episodes=3,
            coach=CoachConfig(start_epoch=0, steer_duration_s=0.5, min_gap_s=4.0, praise_every_s=6.0),
        )
    if name == "reference":
        return ExperimentConfig(
            name="reference", methods=["ppo", "sb3_ppo", "sb3_sac"], tasks=["full_lap"], seeds=[1, 2, 3],
            total_timesteps=12_288, eval_episodes=100, curve_episodes=2, save_video=False,
        )
    raise ValueError(f"unknown preset {name!r}; known: smoke, demo, full, paper, reference (or a path to a JSON config)")


def load_config(name_or_path: str) -> ExperimentConfig:
    p = Path(name_or_path)
    if p.suffix == ".json" or p.is_file():
        if not p.is_file():
            raise ValueError(f"{p}: config file not found")
        try:
            d = json.loads(p.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: not valid JSON: {e}") from None
        return ExperimentConfig.from_dict(d, where=str(p))
    return preset(name_or_path)


# ------------------------------------------------------------------------------------------------
# One run
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSpec:
    method: str
    task: str
    seed: int

    def dir(self, root: Path) -> Path:
        return Path(root) / self.task / self.method / f"seed{self.seed}"


def atomic_write_json(path: Path, obj: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=_json_default), encoding="utf-8")
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def save_agent(agent, path: Path) -> None:
    from safetensors.torch import save_file

    tmp = Path(str(path) + ".tmp")
    save_file({k: v.detach().contiguous() for k, v in agent.state_dict().items()}, str(tmp))
    os.replace(tmp, path)


def load_agent(path: Path, obs_dim: int, act_dim: int, cfg: PPOConfig):
    from safetensors.torch import load_file

    from rl_eval.algos.ppo import make_agent

    agent = make_agent(obs_dim, act_dim, cfg.hidden_size, cfg.init_logstd, cfg.encoder)
    agent.load_state_dict(load_file(str(path)))
    return agent


def run_one(spec: RunSpec, cfg: ExperimentConfig, root: str | Path, interpreter=None) -> dict[str, Any]:
    """Train one method on one task with one seed, evaluate, write the run folder; returns result."""
    import torch

    from rl_eval.algos.ppo import policy_fn
    from rl_eval.commands import CommandChannel
    from rl_eval.envs import make_env
    from rl_eval.metrics import evaluate, steps_to_target
    from rl_eval.wrappers import VoiceInstructionWrapper, save_override_log

    out = spec.dir(Path(root))
    if (out / "result.json").is_file():
        return json.loads((out / "result.json").read_text())
    out.mkdir(parents=True, exist_ok=True)
    base, channel = parse_method(spec.method)
    ppo_cfg = replace(cfg.ppo, seed=spec.seed, total_timesteps=cfg.total_timesteps)
    if base == "dyna_ppo_nli_bc":
        ppo_cfg = replace(ppo_cfg, override_bc_coef=cfg.override_bc_coef)
    run_cfg = {"method": spec.method, "task": spec.task, "seed": spec.seed, "experiment": cfg.to_dict()}
    env = make_env(spec.task, observation=cfg.observation)
    run_cfg["task_config"] = env.unwrapped.task.to_dict()
    atomic_write_json(out / "config.json", run_cfg)
    eval_env = make_env(spec.task, observation=cfg.observation)
    coach = None
    chan = CommandChannel()
    if channel is not None:
        from rl_eval.coach import SimulatedCoach

        ccfg = replace(cfg.coach, channel=channel, seed=spec.seed,
                       cache_dir=cfg.coach.cache_dir or str(Path(root) / "voice_cache"))
        if base == "deep_coach":  # evaluative feedback only, and more of it
            ccfg = replace(ccfg, kinds="rewards", praise_every_s=1.0)
        coach = SimulatedCoach(ccfg, chan, interpreter=interpreter)
        coach.active = False
    wenv = VoiceInstructionWrapper(env, chan, coach=coach, lat_s=cfg.lat_s)
    curve: list[dict] = []
    holder: dict[str, Any] = {}
    t0 = time.time()

    def on_epoch(epoch: int, agent) -> None:
        holder["policy"] = policy_fn(agent)
        holder["epoch"] = epoch
        if coach is not None:
            stop = cfg.coach.stop_after_epochs
            coach.active = epoch >= cfg.coach.start_epoch and (stop is None or epoch < cfg.coach.start_epoch + stop)

    def on_log(entry) -> None:
        if (entry.epoch + 1) % cfg.curve_every_epochs:
            return
        m = evaluate(eval_env, holder["policy"], cfg.curve_episodes, seed0=50_000)
        curve.append({**asdict(entry), **m, "coach_active": bool(coach is not None and coach.active)})
        log.info("%s %s seed%d step %d: lap %.1f%% success %.0f%% overridden %.2f", spec.task, spec.method, spec.seed,
                 entry.global_step, m["lap_completion_pct"], m["success_rate"], entry.overridden_frac)

    if base in ("ppo", "dyna_ppo", "dyna_ppo_nli", "dyna_ppo_nli_bc"):
        from rl_eval.algos.ppo import train

        rm = None
        if base != "ppo":
            from rl_eval.algos.dyna_ppo import LinearRewardModel

            rm = LinearRewardModel(cfg.reward_model)
        agent = train(wenv, ppo_cfg, reward_model=rm, on_epoch=on_epoch, on_log=on_log)
        policy = policy_fn(agent)
        save_agent(agent, out / "agent.safetensors")
        extra = {"beta": rm.beta.tolist() if rm is not None else None}
    elif base == "deep_coach":
        from rl_eval.baselines.deep_coach import DeepCoachConfig, train_deep_coach

        agent = train_deep_coach(wenv, DeepCoachConfig(total_timesteps=cfg.total_timesteps, seed=spec.seed,
                                                       hidden_size=cfg.ppo.hidden_size, num_steps=cfg.ppo.num_steps),
                                 on_epoch=on_epoch, on_log=on_log)
        policy = policy_fn(agent)
        save_agent(agent, out / "agent.safetensors")
        extra = {}
    else:
        from rl_eval.baselines.sb3 import train_sb3

        model = train_sb3(base, wenv, cfg.total_timesteps, spec.seed, on_log=on_log, holder=holder)
        policy = lambda o: model.predict(o, deterministic=True)[0]  # noqa: E731
        extra = {}
    train_s = time.time() - t0
    n_test = cfg.eval_episodes if spec.task == "lane_following" or cfg.lap_eval_episodes is None else cfg.lap_eval_episodes
    test = evaluate(eval_env, policy, n_test, seed0=10_000)
    if coach is not None:
        save_override_log(wenv.override_log, out / "override_log.parquet")
    result = {
        "method": spec.method, "task": spec.task, "seed": spec.seed, **test,
        "env_steps": wenv.global_step, "train_s": train_s, "env_steps_per_s": wenv.global_step / max(train_s, 1e-9),
        "instructions_spoken": coach.stats.spoken if coach else 0,
        "instructions_misread": coach.stats.misread if coach else 0,
        "instructions_by_intent": coach.stats.by_intent if coach else {},
        "overridden_share": wenv.overridden_steps / max(wenv.global_step, 1),
        "steps_to_target": steps_to_target(curve, "lap_completion_pct", cfg.steps_target_pct),
        **extra,
    }
    if coach is not None and hasattr(coach.speaker, "accuracy"):
        result["channel_accuracy"] = coach.speaker.accuracy
    atomic_write_json(out / "curve.json", curve)
    atomic_write_json(out / "result.json", result)
    torch.set_num_threads(1)
    return result


def _worker(args) -> dict[str, Any]:
    spec, cfg_dict, root = args
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
    try:
        cfg = ExperimentConfig.from_dict(cfg_dict)
        return run_one(spec, cfg, root)
    except Exception as e:  # one bad run must not take the comparison down
        log.exception("run %s failed", spec)
        return {"method": spec.method, "task": spec.task, "seed": spec.seed, "error": f"{type(e).__name__}: {e}"}


def run_experiment(cfg: ExperimentConfig, root: str | Path, workers: int = 2, ray_address: str | None = None,
                   progress: bool = True) -> list[dict[str, Any]]:
    """Run every (task, method, seed) not yet finished under ``root``; returns all results."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(root / "experiment.json", cfg.to_dict())
    specs = [RunSpec(m, t, s) for t in cfg.tasks for m in cfg.methods for s in cfg.seeds]
    todo = [s for s in specs if not (s.dir(root) / "result.json").is_file()]
    log.info("%d runs (%d already finished) -> %s", len(specs), len(specs) - len(todo), root)
    if any(parse_method(s.method)[1] == "voice" for s in todo):
        prepare_voice_cache(cfg, root)
    cfg_dict = cfg.to_dict()
    args = [(s, cfg_dict, str(root)) for s in todo]
    results = []
    if ray_address:
        results = _run_ray(args, ray_address)
    elif workers <= 1 or len(args) <= 1:
        results = [_worker(a) for a in args]
    else:
        import multiprocessing as mp

        from tqdm import tqdm

        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, maxtasksperchild=1) as pool:
            it = pool.imap_unordered(_worker, args)
            for r in tqdm(it, total=len(args), disable=not progress, desc=f"{cfg.name} runs"):
                results.append(r)
    errors = [r for r in results if "error" in r]
    for e in errors:
        log.error("run %s/%s/seed%s failed: %s", e["task"], e["method"], e["seed"], e["error"])
    return collect_results(root)


def prepare_voice_cache(cfg: ExperimentConfig, root: Path) -> int:
    """TTS -> STT every held-out utterance once, before the workers start (they only read the cache)."""
    from nli_taxonomy.taxonomy import load_taxonomy
    from rl_eval.coach import heldout_utterances
    from rl_eval.voice_cache import VoiceTranscriptCache

    cache = VoiceTranscriptCache.for_coach(cfg.coach, Path(root) / "voice_cache")
    items = [(uid, text) for its in heldout_utterances(load_taxonomy()).values() for uid, text in its]
    return cache.ensure(items)


def _run_ray(args, address: str) -> list[dict[str, Any]]:
    try:
        import ray
    except ModuleNotFoundError:
        raise RuntimeError("--ray needs Ray: pip install 'ray[default]'") from None
    if address == "local":  # start a private instance on this machine (what the tests use)
        ray.init(num_cpus=max(os.cpu_count() or 1, 1), ignore_reinit_error=True, log_to_driver=False, include_dashboard=False)
    else:
        ray.init(address=address, ignore_reinit_error=True, log_to_driver=False)
    remote = ray.remote(num_cpus=1)(_worker)
    return ray.get([remote.remote(a) for a in args])


def collect_results(root: str | Path) -> list[dict[str, Any]]:
    """Every finished run's result under ``root`` (with its curve)."""
    out = []
    for p in sorted(Path(root).glob("*/*/seed*/result.json")):
        r = json.loads(p.read_text())
        cp = p.with_name("curve.json")
        r["curve"] = json.loads(cp.read_text()) if cp.is_file() else []
        out.append(r)
    return out
