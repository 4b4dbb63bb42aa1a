"""Methods x tasks x seeds at a fixed env-step budget, one result folder per run, resumable.

A run is ``OUT/<task>/<method>/seed<k>/`` holding ``config.json`` (everything that defines it),
``curve.json`` (evaluation lap completion etc. along training), ``result.json`` (test metrics;
written last, atomically: a run with a ``result.json`` is finished), ``agent/`` (the trained
:class:`~rl_eval.algos.agent.Agent`: ``config.json`` + ``model.safetensors``) and, for
coached runs, ``override_log.parquet``. ``OUT/experiment.json`` describes the whole folder.

Resuming: a finished run is reused only when its ``config.json`` matches what the current config would
write (the keys that run depends on, and for a text or voice coach the classifier's fingerprint: see
:func:`run_identity`); a run made with another config or classifier is
refused (:class:`ConfigMismatch`, naming the run and the keys) unless ``overwrite`` asks to redo it.
Adding methods, tasks or seeds to a folder is fine: ``experiment.json`` then lists the union.

The configuration is :class:`rl_eval.config.ExperimentConfig`; the methods are registered objects
(:mod:`rl_eval.methods`). :func:`run_one` reads: env -> coach -> ``method.train`` -> test -> write.
Runs go to worker processes (``workers``), or to a Ray cluster with ``ray_address``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import time
import typing
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable


from nli_taxonomy.atomic import atomic_write_json, json_safe
from nli_taxonomy.config_base import ConfigBase
from nli_taxonomy.outdir import folder_lock
from rl_eval.algos.callbacks import Callback, CallbackList
from rl_eval.config import ExperimentConfig
from rl_eval.methods import METHODS, TrainContext, get_method

log = logging.getLogger("rl_eval")

TEST_SEED0 = 10_000
"""seed of the first test episode (the next ones count up); the learning curve uses 50,000 on"""
CURVE_SEED0 = 50_000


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

    def name(self) -> str:
        return f"{self.task}/{self.method}/seed{self.seed}"


class ConfigMismatch(ValueError):
    """A finished run (or the folder's experiment.json) was made with another configuration."""


_NOT_RUN_KEYS = ("name", "methods", "tasks", "seeds", "save_video")
"""ExperimentConfig keys no single run depends on (which other runs share the folder; the report's videos)"""


def run_identity(
    spec: RunSpec, experiment: dict[str, Any], task_config: dict[str, Any] | None, classifier: str | None = None
) -> dict[str, Any]:
    """The part of a run's config.json that defines it: method, task, seed, the settings it reads, the task, and,
    for a text or voice coach, the classifier that reads the coach's words (:func:`classifier_fingerprint`).

    An uncoached run does not read the coach (nor lat_s), a non-BC run not override_bc_coef, an oracle coach not
    the classifier: a baseline stays valid when only the coach or the classifier changes.
    """
    method = get_method(spec.method)
    exp = {k: v for k, v in experiment.items() if k not in _NOT_RUN_KEYS}
    if not method.coached:
        exp.pop("coach", None)
        exp.pop("lat_s", None)
    if not method.bc:
        exp.pop("override_bc_coef", None)
    ident = {"method": spec.method, "task": spec.task, "seed": spec.seed, "experiment": exp, "task_config": task_config}
    if method.needs_classifier:
        ident["classifier"] = classifier  # None: a run made before the classifier was recorded, never resumed
    return ident


_DEFAULT_CLASSIFIER: list[str] = []


def classifier_fingerprint(interpreter=None) -> str:
    """The fingerprint of the classifier a text or voice coach reads with: ``interpreter``'s, or the shipped
    default's (what :func:`rl_eval.commands.load_interpreter` loads); see ``InstructionClassifier.fingerprint``."""
    if interpreter is not None:
        clf = getattr(interpreter, "classifier", None)
        return clf.fingerprint() if clf is not None else f"custom:{type(interpreter).__name__}"
    if not _DEFAULT_CLASSIFIER:
        from nli_taxonomy.model import InstructionClassifier

        _DEFAULT_CLASSIFIER.append(InstructionClassifier.from_pretrained(None).fingerprint())
    return _DEFAULT_CLASSIFIER[0]


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, dict):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out or {prefix[:-1]: {}}
    return {prefix[:-1]: d}


_ABSENT = object()


def config_diff(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """``["experiment.total_timesteps: 512 -> 256", ...]`` (dotted keys; JSON-normalised values)."""
    a, b = _flat(json.loads(json.dumps(json_safe(old)))), _flat(json.loads(json.dumps(json_safe(new))))
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, _ABSENT), b.get(k, _ABSENT)
        if va != vb:
            fa = "(absent)" if va is _ABSENT else json.dumps(va)
            fb = "(absent)" if vb is _ABSENT else json.dumps(vb)
            out.append(f"{k}: {fa} -> {fb}")
    return out


def task_config(task: str, observation: str = "kinematic") -> dict[str, Any]:
    from rl_eval.envs import make_env

    env = make_env(task, observation=observation)
    try:
        return env.unwrapped.task.to_dict()
    finally:
        env.close()


def _finished_config(d: Path) -> dict[str, Any] | None:
    if not (d / "result.json").is_file():
        return None
    p = d / "config.json"
    if not p.is_file():
        return {}
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        return {}


CHANGED_DEFAULTS: dict[str, Any] = {"ppo": {"action_dist": "gaussian"}}
"""settings added with a default other than the behaviour before them: a stored config.json without the key was
made with this value (issue 23: every run before ``ppo.action_dist`` used the Gaussian, today's default is the
tanh-squashed one)"""


def migrate_stored(cls: type, d: Any) -> Any:
    """``d``, a stored dict of the config class ``cls`` (a config.json's ``experiment``), with its old keys read as
    today's: each class's :meth:`~nli_taxonomy.config_base.ConfigBase.migrate`, the nested configs' too (issue 22
    (3): the flat ``ppo.override_bc_coef`` and ``ppo.bc_*`` became the ``ppo.bc`` table). A run folder written
    before a setting moved compares with today's ``cfg.to_dict()`` key for key."""
    if not isinstance(d, dict) or not (isinstance(cls, type) and issubclass(cls, ConfigBase)):
        return d
    d = cls.migrate(dict(d))
    try:
        hints = typing.get_type_hints(cls)
    except Exception:  # a name only a type checker sees: no nested config to walk into there
        hints = {}
    for f in dataclasses.fields(cls):
        sub = hints.get(f.name)
        if f.name in d and isinstance(sub, type) and dataclasses.is_dataclass(sub):
            d[f.name] = migrate_stored(sub, d[f.name])
    return d


def with_new_defaults(old: dict[str, Any], defaults: dict[str, Any] | None = None) -> dict[str, Any]:
    """``old`` (a stored experiment dict) with its old keys read as today's (:func:`migrate_stored`) and every key
    it lacks set to today's default.

    A setting added after a run was made is absent from its config.json; new settings default to the
    behaviour before them, so the run was made with the default and stays reusable. Where a new setting's
    default is not that behaviour, :data:`CHANGED_DEFAULTS` gives the value the stored run was made with.
    A setting that moved (``ppo.override_bc_coef`` -> ``ppo.bc.coef``) is read where it is now.
    """
    if defaults is None:
        defaults = ExperimentConfig().to_dict()
        old = with_new_defaults(migrate_stored(ExperimentConfig, old), CHANGED_DEFAULTS)
    out = dict(old)
    for k, v in defaults.items():
        if k not in out:
            out[k] = v
        elif isinstance(v, dict) and isinstance(out[k], dict):
            out[k] = with_new_defaults(out[k], v)
    return out


def _mismatch(
    spec: RunSpec,
    stored: dict[str, Any],
    cfg_dict: dict[str, Any],
    tcfg: dict[str, Any] | None,
    classifier: Callable[[], str],
) -> list[str]:
    if not stored:
        return ["config.json: missing or unreadable"]
    reads = get_method(spec.method).needs_classifier
    old = run_identity(
        spec, with_new_defaults(stored.get("experiment", {})), stored.get("task_config"), stored.get("classifier")
    )
    new = run_identity(spec, cfg_dict, tcfg, classifier() if reads else None)
    return config_diff(old, new)


AGENT_DIR = "agent"
"""the trained agent's folder inside a run folder"""


def load_agent(run_dir: str | Path):
    """The :class:`~rl_eval.algos.agent.Agent` a run saved (``RUN/agent/``); the error names the folder."""
    from rl_eval.algos.agent import Agent

    d = Path(run_dir) / AGENT_DIR
    if not d.is_dir():
        raise FileNotFoundError(
            f"{Path(run_dir)}: no {AGENT_DIR}/ folder; a finished run of a PPO, Dyna-PPO or Deep COACH "
            "method saves its agent there (SB3 baselines save none)"
        )
    return Agent.from_pretrained(d)


class LearningCurve(Callback):
    """The run's learning curve: every ``curve_every_epochs`` updates, the policy on ``curve_episodes`` episodes.

    Each point is the update's log, the evaluation's metrics and whether the coach spoke in that rollout.
    """

    def __init__(self, spec: RunSpec, cfg: ExperimentConfig, eval_env, coach=None) -> None:
        self.spec, self.cfg, self.eval_env, self.coach = spec, cfg, eval_env, coach
        self.points: list[dict[str, Any]] = []
        self.learner: Any = None

    def on_training_start(self, learner: Any) -> None:
        self.learner = learner

    def on_update_end(self, log_entry) -> None:
        from rl_eval.metrics import evaluate

        cfg, spec = self.cfg, self.spec
        if (log_entry.epoch + 1) % cfg.curve_every_epochs:
            return
        if cfg.test_policy == "deterministic":  # every learner (SB3's adapter too)
            policy = self.learner.policy(deterministic=True, seed=CURVE_SEED0)
        else:  # an Agent (the config refuses SB3 methods here)
            policy = self.learner.test_policy(cfg.test_policy, seed=CURVE_SEED0)
        m = evaluate(self.eval_env, policy, cfg.curve_episodes, seed0=CURVE_SEED0)
        self.points.append(
            {**asdict(log_entry), **m, "coach_active": bool(self.coach is not None and self.coach.active)}
        )
        log.info(
            "%s %s seed%d step %d: lap %.1f%% success %.0f%% overridden %.2f",
            spec.task,
            spec.method,
            spec.seed,
            log_entry.global_step,
            m["lap_completion_pct"],
            m["success_rate"],
            log_entry.overridden_frac,
        )


def run_one(
    spec: RunSpec, cfg: ExperimentConfig, root: str | Path, interpreter=None, overwrite: bool = False
) -> dict[str, Any]:
    """Train one method on one task with one seed, evaluate, write the run folder; returns the result.

    A finished run with the same config is returned as it is; with another config it raises
    :class:`ConfigMismatch`, unless ``overwrite`` (then it is deleted and redone).
    """
    import torch

    from rl_eval.commands import InstructionQueue
    from rl_eval.envs import make_env
    from rl_eval.metrics import evaluate, steps_to_target
    from rl_eval.wrappers import InstructionWrapper, SafetyMonitor, save_override_log

    method = get_method(spec.method)
    out = spec.dir(Path(root))

    # 1. the environment, and the config that defines this run
    env = make_env(spec.task, observation=cfg.observation)
    eval_env = make_env(spec.task, observation=cfg.observation)
    ppo_cfg = method.ppo_config(cfg, spec.seed)
    run_cfg = {
        "method": spec.method,
        "task": spec.task,
        "seed": spec.seed,
        "experiment": cfg.to_dict(),
        "task_config": env.unwrapped.task.to_dict(),
        "classifier": classifier_fingerprint(interpreter) if method.needs_classifier else None,
        "trained_with": {
            "label": method.label,
            "channel": method.channel,
            "bc": ppo_cfg.bc.to_dict(),
            **dict(method.ppo_overrides),
        },
    }
    stored = _finished_config(out)
    if stored is not None:
        diff = _mismatch(spec, stored, run_cfg["experiment"], run_cfg["task_config"], lambda: run_cfg["classifier"])
        if not diff:
            return json.loads((out / "result.json").read_text())
        if not overwrite:
            raise ConfigMismatch(_mismatch_message(Path(root), {spec: diff}))
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "result.json").unlink(missing_ok=True)
    atomic_write_json(out / "config.json", run_cfg, strict=True)

    # 2. the coach (coached methods), speaking through the wrapper
    queue = InstructionQueue()
    coach = None
    if method.coached:
        from rl_eval.coach import SimulatedCoach

        coach = SimulatedCoach(method.coach_config(cfg, spec.seed, Path(root)), queue, interpreter=interpreter)
    safety = SafetyMonitor(env)
    wenv = InstructionWrapper(safety, queue, coach=coach, lat_s=cfg.lat_s, log_overrides=coach is not None)

    # 3. train, with the coach's schedule and the learning curve as callbacks (the schedule first: the curve
    #    records whether the coach spoke)
    curve = LearningCurve(spec, cfg, eval_env, coach)
    callback = CallbackList([coach.schedule if coach is not None else None, curve])
    t0 = time.time()
    trained = method.train(TrainContext(wenv, cfg, method, spec.seed, ppo_cfg, callback))
    train_s = time.time() - t0
    if trained.agent is not None:
        trained.agent.save_pretrained(out / AGENT_DIR)

    # 4. test: the deterministic policy (or test_policy = "sampled": the agent's sampled actions; "mean": their
    # mean), no coach
    lane = spec.task == "lane_following" or cfg.lap_eval_episodes is None
    policy = trained.policy
    if cfg.test_policy != "deterministic":
        if trained.agent is None:
            raise ValueError(
                f"{spec.method}: test_policy = {cfg.test_policy!r} needs an agent with a Gaussian policy (PPO, "
                "Dyna-PPO, Deep COACH methods)"
            )
        policy = trained.agent.test_policy(cfg.test_policy, seed=TEST_SEED0)
    test = evaluate(eval_env, policy, cfg.eval_episodes if lane else cfg.lap_eval_episodes, seed0=TEST_SEED0)

    # 5. write (result.json last: it marks the run finished)
    if coach is not None:
        save_override_log(wenv.override_log, out / "override_log.parquet")
    result = {
        "method": spec.method,
        "task": spec.task,
        "seed": spec.seed,
        **test,
        "test_policy": cfg.test_policy,
        "env_steps": wenv.total_steps,
        "train_s": train_s,
        "env_steps_per_s": wenv.total_steps / max(train_s, 1e-9),
        "instructions_spoken": coach.stats.spoken if coach else 0,
        "instructions_misread": coach.stats.misread if coach else 0,
        "instructions_by_intent": coach.stats.by_intent if coach else {},
        "overridden_share": wenv.overridden_steps / max(wenv.total_steps, 1),
        "train_collisions": safety.collisions,
        "train_collisions_per_1k_steps": safety.collisions_per_1k_steps,
        "steps_to_target": steps_to_target(curve.points, "lap_completion_pct", cfg.steps_target_pct),
        **trained.extra,
    }
    if coach is not None and hasattr(coach.speaker, "accuracy"):
        result["channel_accuracy"] = coach.speaker.accuracy
    atomic_write_json(out / "curve.json", curve.points, strict=True)
    atomic_write_json(out / "result.json", result, strict=True)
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


# ------------------------------------------------------------------------------------------------
# The folder: resume only what matches
# ------------------------------------------------------------------------------------------------
def _mismatch_message(root: Path, bad: dict[RunSpec, list[str]], experiment_diff: list[str] | None = None) -> str:
    lines = [f"{root}: holds results made with a different configuration:"]
    if experiment_diff:
        lines.append(
            f"  {root / 'experiment.json'}: "
            + "; ".join(experiment_diff[:8])
            + (f"; and {len(experiment_diff) - 8} more" if len(experiment_diff) > 8 else "")
        )
    for spec, diff in list(bad.items())[:5]:
        lines.append(
            f"  run {spec.dir(root)}: " + "; ".join(diff[:6]) + (f"; and {len(diff) - 6} more" if len(diff) > 6 else "")
        )
    if len(bad) > 5:
        lines.append(f"  ... and {len(bad) - 5} more run(s)")
    lines.append(
        "Use a new --out folder, or --overwrite to delete the runs made with the other configuration "
        "and redo those in this comparison."
    )
    return "\n".join(lines)


def _experiment_settings(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if k not in ("methods", "tasks", "seeds", "save_video")}


def finished_runs(root: str | Path) -> list[RunSpec]:
    """Every finished run folder under ``root`` (``*/*/seed*/result.json``) whose method is known."""
    out = []
    for p in sorted(Path(root).glob("*/*/seed*/result.json")):
        task, method, seed = p.parts[-4], p.parts[-3], p.parts[-2][len("seed") :]
        if method in METHODS and seed.isdigit():
            out.append(RunSpec(method, task, int(seed)))
    return out


def check_folder(cfg: ExperimentConfig, root: str | Path, overwrite: bool = False) -> list[RunSpec]:
    """Compare ``root``'s experiment.json and finished runs with ``cfg``; returns the finished runs to keep.

    Refuses (:class:`ConfigMismatch`) a folder whose experiment.json or any finished run differs (apart from
    which methods, tasks and seeds it lists), unless ``overwrite``: then the differing runs are deleted.
    """
    root = Path(root)
    cfg_dict = cfg.to_dict()
    exp_diff: list[str] = []
    ep = root / "experiment.json"
    if ep.is_file():
        try:
            old = json.loads(ep.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            old = {}
        exp_diff = config_diff(_experiment_settings(with_new_defaults(old)), _experiment_settings(cfg_dict))
    runs = finished_runs(root)
    tcfgs: dict[str, dict] = {}
    bad: dict[RunSpec, list[str]] = {}
    for spec in runs:
        if spec.task not in tcfgs:
            tcfgs[spec.task] = task_config(spec.task, cfg.observation)
        diff = _mismatch(
            spec, _finished_config(spec.dir(root)) or {}, cfg_dict, tcfgs[spec.task], classifier_fingerprint
        )
        if diff:
            bad[spec] = diff
    if (bad or exp_diff) and not overwrite:
        raise ConfigMismatch(_mismatch_message(root, bad, exp_diff))
    for spec in bad:
        log.warning("--overwrite: deleting %s (made with another config: %s)", spec.dir(root), "; ".join(bad[spec][:3]))
        shutil.rmtree(spec.dir(root))
    return [s for s in runs if s not in bad]


def union(*lists) -> list:
    """The items of every list, each once, in first-seen order."""
    return list(dict.fromkeys(x for lst in lists for x in lst))


def run_experiment(
    cfg: ExperimentConfig,
    root: str | Path,
    workers: int = 2,
    ray_address: str | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> list[dict[str, Any]]:
    """Run every (task, method, seed) not yet finished under ``root``; returns all results.

    Finished runs are reused only when made with the same config (else :class:`ConfigMismatch`, or with
    ``overwrite`` deleted and redone); ``experiment.json`` lists every method, task and seed in the folder.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with folder_lock(root, RUN_LOCK, "nli rl compare"):  # FolderBusyError: a second run on root would mix the two
        return _run_experiment(cfg, root, workers, ray_address, progress, overwrite)


RUN_LOCK = ".compare.lock"
"""Held in a comparison folder while a run writes it (:func:`nli_taxonomy.outdir.folder_lock`)."""


def _run_experiment(
    cfg: ExperimentConfig, root: Path, workers: int, ray_address: str | None, progress: bool, overwrite: bool
) -> list[dict[str, Any]]:
    kept = check_folder(cfg, root, overwrite=overwrite)
    exp = cfg.to_dict()
    exp["methods"] = union(cfg.methods, [s.method for s in kept])
    exp["tasks"] = union(cfg.tasks, [s.task for s in kept])
    exp["seeds"] = union(cfg.seeds, sorted({s.seed for s in kept}))
    atomic_write_json(root / "experiment.json", exp, strict=True)
    specs = [RunSpec(m, t, s) for t in cfg.tasks for m in cfg.methods for s in cfg.seeds]
    done = set(kept)
    todo = [s for s in specs if s not in done]
    log.info("%d runs (%d already finished) -> %s", len(specs), len(specs) - len(todo), root)
    if any(get_method(s.method).channel == "voice" for s in todo):
        prepare_voice_cache(cfg, root)
    cfg_dict = cfg.to_dict()
    args = [(s, cfg_dict, str(root)) for s in todo]
    results = []
    if not args:
        pass
    elif ray_address:
        results = _run_ray(args, ray_address)
    elif workers <= 1 or len(args) <= 1:
        from nli_taxonomy.progress import Progress

        # a bar on a terminal; else a line at least every 10 s (runs done, the one training, eta)
        with Progress(f"{cfg.name} runs", total=len(args), unit="run", enabled=progress) as bar:
            for a in args:
                bar.advance(0, note=f"on {a[0].task}/{a[0].method}/seed{a[0].seed}")
                results.append(_worker(a))
                bar.advance()
    else:
        import multiprocessing as mp

        from nli_taxonomy.processes import die_with_parent
        from nli_taxonomy.progress import Progress

        ctx = mp.get_context("spawn")
        # a worker ends with this process, even after kill -9: none keeps writing into a folder a rerun will use
        # (the watchdog only: Pool starts replacement workers from a thread, see die_with_parent)
        with ctx.Pool(workers, maxtasksperchild=1, initializer=die_with_parent, initargs=(os.getpid(), False)) as pool:
            it = pool.imap_unordered(_worker, args)
            with Progress(f"{cfg.name} runs ({workers} workers)", total=len(args), unit="run", enabled=progress) as bar:
                for r in it:
                    results.append(r)
                    bar.advance(note=f"last: {r.get('task')}/{r.get('method')}/seed{r.get('seed')}")
    errors = [r for r in results if "error" in r]
    for e in errors:
        log.error("run %s/%s/seed%s failed: %s", e["task"], e["method"], e["seed"], e["error"])
    return collect_results(root) + errors


def prepare_voice_cache(cfg: ExperimentConfig, root: Path) -> int:
    """TTS -> STT every held-out utterance once, before the workers start (they only read the cache)."""
    from nli_taxonomy.extras import require_extra

    require_extra("corpus", what="the RL voice channel (TTS -> STT)")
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
        raise RuntimeError("--ray needs Ray: pip install 'nli-coach[ray]'") from None
    if address == "local":  # start a private instance on this machine (what the tests use)
        ray.init(
            num_cpus=max(os.cpu_count() or 1, 1), ignore_reinit_error=True, log_to_driver=False, include_dashboard=False
        )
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
