"""Configs as data: the packaged TOML files, the method registry, typed config loading, CLI defaults from the
dataclasses, and pooling finished comparisons into one table (no training in this file)."""

import dataclasses
import inspect
import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("highway_env")

from nli_taxonomy.atomic import atomic_write_json  # noqa: E402
from rl_eval import config as rl_config  # noqa: E402
from rl_eval import experiment as ex  # noqa: E402
from rl_eval import methods  # noqa: E402
from rl_eval import report as rl_report  # noqa: E402
from rl_eval.config import ExperimentConfig, config_names, config_path, load_config, preset  # noqa: E402

ROOT = Path(__file__).parents[1]
PRESETS = ("smoke", "demo", "full", "paper", "reference")
TUNING_DIR = ROOT / "benchmarks" / "data" / "rl_tuning"
TUNING = sorted(TUNING_DIR.rglob("*.toml"))


from conftest import nli_cli_app as _nli_app  # noqa: E402  (the app behind the `nli` script)


def _strict_json(text: str):
    def bad(c):
        raise ValueError(f"non-standard JSON constant {c}")

    return json.loads(text, parse_constant=bad)


# ------------------------------------------------------------------------------------------------
# Packaged configs
# ------------------------------------------------------------------------------------------------
def test_every_packaged_config_validates_and_preset_is_its_file():
    from rl_eval.ablation import is_ablation, load_ablation

    names = config_names()
    assert set(PRESETS) <= set(names)
    assert not any("/" in n for n in names)  # the tuning history is data (benchmarks/data/rl_tuning), not presets
    assert len(TUNING) >= 20  # the tuning passes, one file per variant
    for n in names:
        p = config_path(n)
        assert p.is_relative_to(ROOT / "rl_eval" / "configs") and p.suffix == ".toml"
        if is_ablation(n):  # arms of comparisons (tests/test_ablation.py)
            assert load_ablation(n).arms and rl_config.config_description(n)
            continue
        cfg = ExperimentConfig.from_file(p)  # validates: types, methods, tasks, budget, BC weight
        assert preset(n) == cfg == load_config(n) == load_config(str(p))
        assert cfg.ppo.bc.coef == 0.0
        assert rl_config.config_description(n), f"{p}: starts with a comment line saying what it is"
        for part in (p.parent, *p.parent.parents):  # shipped as package data: every folder is a package
            if part == ROOT / "rl_eval":
                break
            assert (part / "__init__.py").is_file(), part


def test_presets_keep_their_settings():
    smoke, paper = preset("smoke"), preset("paper")
    assert smoke.total_timesteps == 512 and smoke.ppo.num_steps == 256 and smoke.coach.channel == "oracle"
    assert paper.seeds == list(range(300, 320)) and paper.total_timesteps == 8192 and paper.override_bc_coef == 0.5
    assert (
        paper.coach.start_epoch,
        paper.coach.min_gap_s,
        paper.coach.praise_every_s,
        paper.coach.steer_duration_s,
    ) == (0, 4.0, 6.0, 0.5)
    assert preset("full").methods == [
        "ppo",
        "dyna_ppo",
        "dyna_ppo_nli_oracle",
        "dyna_ppo_nli_text",
        "dyna_ppo_nli_voice",
        "deep_coach_text",
    ]
    assert preset("reference").methods == ["ppo", "sb3_ppo", "sb3_sac"]


def test_tuning_configs_put_the_bc_weight_on_the_bc_method():
    """The old scripts set PPOConfig.override_bc_coef (now PPOConfig.bc.coef) on dyna_ppo_nli_text; the configs
    name the method that trains so."""
    from rl_eval.ablation import is_ablation

    for p in TUNING:
        if is_ablation(str(p)):
            continue
        cfg = load_config(str(p))
        assert cfg.name == p.stem and len(cfg.methods) == 1 and cfg.save_video is False
        assert cfg.ppo.bc.coef == 0.0 and rl_config.read_config_file(p) and p.read_text().startswith("#")
        m = methods.get_method(cfg.methods[0])
        assert m.bc == (m.family == "dyna_ppo_nli_bc")
    tune = lambda name: load_config(TUNING_DIR / f"{name}.toml")  # noqa: E731
    assert tune("pass4/bc0.5_start0").methods == ["dyna_ppo_nli_bc_text"]
    assert tune("pass4/bc0.5_start0").override_bc_coef == 0.5 and tune("pass4/bc1.0").override_bc_coef == 1.0
    assert tune("pass3/paper_nli").methods == ["dyna_ppo_nli_text"]
    assert tune("pass1/coach_sparse").coach.min_gap_s == 4.0 and tune("pass1/coach_sparse").seeds == [0, 1, 2, 3, 4]
    tuning = ROOT / "benchmarks" / "results" / "rl_compare" / "TUNING.md"
    text = tuning.read_text()
    assert not list(tuning.parent.glob("tune_*.py")), "the tuning scripts became configs"
    for p in TUNING:
        rel = p.relative_to(ROOT).as_posix()
        assert f"--config {rel} " in text, f"TUNING.md gives the command for {rel}"


def test_the_tuning_history_is_data_not_package_code():
    """Issue 22 (3): the tuning passes live in benchmarks/data/rl_tuning (no __init__.py, not installed), are run
    by path, and an old ``tuning/...`` name says where its file went."""
    assert not (ROOT / "rl_eval" / "configs" / "tuning").exists()
    assert not list(TUNING_DIR.rglob("*.py"))
    cfg = load_config(str(TUNING_DIR / "pass4" / "bc0.5_start0.toml"))
    assert cfg.name == "bc0.5_start0"
    with pytest.raises(
        ValueError, match=r"moved out of the package: --config benchmarks/data/rl_tuning/pass4/bc0.5_start0.toml"
    ):
        load_config("tuning/pass4/bc0.5_start0")


def test_every_tuning_file_still_loads_its_old_flat_keys_read_into_ppo_bc():
    """Issue 22 (3): the tuning history stays as it was written (the flat keys of its day); every file loads (an
    ablation's arms too), PPOConfig.migrate reading old flat BC keys into ppo.bc. The presets are written in
    today's form: no old flat BC key under [ppo] or in an arm's ppo table."""
    from rl_eval.ablation import is_ablation, load_ablation
    from rl_eval.algos.ppo import OLD_BC_KEYS

    for p in TUNING:
        cfgs = [a.config for a in load_ablation(str(p)).arms] if is_ablation(str(p)) else [load_config(str(p))]
        assert cfgs and all(c.ppo.bc.coef == 0.0 for c in cfgs), p
    for n in config_names():
        d = rl_config.read_config_file(config_path(n))
        tables = [d.get("ppo", {}), *(a.get("ppo", {}) for a in d.get("arms", {}).values())]
        assert not [k for t in tables for k in t if k in OLD_BC_KEYS], f"{n}: write [ppo.bc], not the flat keys"


def test_old_flat_bc_keys_load_into_the_bc_table_and_both_at_once_are_refused(tmp_path):
    from rl_eval.algos.ppo import BCConfig, PPOConfig
    from rl_eval.experiment import with_new_defaults

    want = BCConfig(components="commanded", weighting="advantage", temperature=2.0)
    old = tmp_path / "old.toml"
    old.write_text('[ppo]\nbc_components = "commanded"\nbc_weighting = "advantage"\nbc_temperature = 2\n')
    new = tmp_path / "new.toml"
    new.write_text('[ppo.bc]\ncomponents = "commanded"\nweighting = "advantage"\ntemperature = 2.0\n')
    assert load_config(old).ppo.bc == load_config(new).ppo.bc == want
    assert load_config(old) == load_config(new) and "bc_components" not in load_config(old).ppo.to_dict()
    js = tmp_path / "old.json"  # a stored config.json's experiment dict, as written before the bc table
    flat = {**ExperimentConfig().to_dict(), "ppo": {**PPOConfig().to_dict(), "bc_weighting": "advantage"}}
    flat["ppo"].pop("bc")
    js.write_text(json.dumps(flat))
    assert load_config(js).ppo.bc == BCConfig(weighting="advantage")
    assert (
        with_new_defaults(flat)
        == dataclasses.replace(ExperimentConfig(), ppo=PPOConfig(bc=BCConfig(weighting="advantage"))).to_dict()
    )
    assert PPOConfig.from_dict({"override_bc_coef": 0.5}).bc == BCConfig(coef=0.5)  # a PPOConfig on its own
    assert PPOConfig.from_dict({"override_bc_coef": 0.5}) == PPOConfig.from_dict({"bc": {"coef": 0.5}})
    both = tmp_path / "both.toml"
    both.write_text('[ppo]\nbc_components = "commanded"\n[ppo.bc]\nweighting = "advantage"\n')
    with pytest.raises(
        ValueError, match=r"both\.toml: PPOConfig: both the old flat key\(s\) bc_components .*\[ppo\.bc\]"
    ):
        load_config(both)


def test_a_committed_folder_with_the_old_flat_keys_still_matches_its_preset():
    """benchmarks/results/rl_compare/traffic_seeds500-509 was run before the bc table (ppo.bc_components, ...
    in its experiment.json): read as today's, it is the traffic preset, key for key."""
    d = json.loads((ROOT / "benchmarks/results/rl_compare/traffic_seeds500-509/experiment.json").read_text())
    assert "bc_components" in d["ppo"] and "bc" not in d["ppo"]
    assert ex.config_diff(ex.with_new_defaults(d), preset("traffic").to_dict()) == []


def test_json_configs_are_accepted_too(tmp_path):
    p = tmp_path / "paper.json"
    p.write_text(json.dumps(preset("paper").to_dict()))
    assert load_config(str(p)) == preset("paper")
    (tmp_path / "x.yaml").write_text("name: x")
    with pytest.raises(ValueError, match=r"\.toml or \.json"):
        load_config(str(tmp_path / "x.yaml"))
    with pytest.raises(ValueError, match="config file not found"):
        load_config(str(tmp_path / "missing.toml"))
    with pytest.raises(
        ValueError,
        match="unknown config 'nope'; packaged: ablation, demo, full, paper, reference, smoke, traffic, traffic2",
    ):
        load_config("nope")
    with pytest.raises(ValueError, match="unknown config"):
        load_config("../configs/paper")
    (tmp_path / "broken.toml").write_text("name = \n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(str(tmp_path / "broken.toml"))


@pytest.mark.parametrize(
    "d, message",
    [
        ({"total_timesteps": "8192"}, "total_timesteps: expected int, got str '8192'"),
        ({"total_timesteps": True}, "total_timesteps: expected int, got bool True"),
        ({"seeds": [1, "2"]}, "seeds: expected a list of int"),
        ({"lap_eval_episodes": 2.5}, "lap_eval_episodes: expected int or null, got float 2.5"),
        ({"save_video": "no"}, "save_video: expected bool"),
        ({"ppo": {"learning_rate": "fast"}}, "ppo.learning_rate: expected float, got str 'fast'"),
        ({"ppo": {"num_steps": 256.0}}, "ppo.num_steps: expected int, got float 256.0"),
        ({"coach": {"start_epoch": 1.5}}, "coach.start_epoch: expected int, got float 1.5"),
        ({"coach": {"channel": 3}}, "coach.channel: expected str, got int 3"),
        (
            {"reward_model": {"beta_init": [1, 1]}},
            r"reward_model.beta_init: expected a list of float \(3 values\), got list \[1, 1\]",
        ),
        ({"ppo": 3}, "ppo: expected a table of PPOConfig fields, got int 3"),
        ({"coach": {"volume": 3}}, r"unknown key\(s\) \['volume'\] in 'coach'"),
        (
            {"total_timesteps": "x", "coach": {"start_epoch": "y"}},
            "total_timesteps: expected int.*coach.start_epoch: expected int",
        ),
    ],
)
def test_from_dict_checks_every_fields_type_naming_the_key(d, message):
    with pytest.raises(ValueError, match=message):
        ExperimentConfig.from_dict(d, where="cfg.toml")


def test_from_dict_accepts_ints_for_floats_and_null_for_optionals():
    cfg = ExperimentConfig.from_dict(
        {
            "override_bc_coef": 1,
            "ppo": {"learning_rate": 1, "target_kl": None},
            "coach": {"stop_after_epochs": None, "min_gap_s": 4},
            "reward_model": {"beta_init": [1, 2, 3]},
            "lap_eval_episodes": None,
        }
    )
    assert isinstance(cfg.override_bc_coef, float) and isinstance(cfg.ppo.learning_rate, float)
    assert cfg.reward_model.beta_init == (1.0, 2.0, 3.0) and cfg.lap_eval_episodes is None
    assert ExperimentConfig.from_dict(cfg.to_dict()) == cfg  # to_dict round-trips


@pytest.mark.parametrize(
    "over, message",
    [
        ({"total_timesteps": 0}, "total_timesteps must be >= 1"),
        ({"total_timesteps": 1000}, "must be a multiple of ppo.num_steps"),
        ({"seeds": [1, 1]}, "seeds: listed twice: 1"),
        ({"seeds": [-1]}, "seeds must be >= 0"),
        ({"seeds": []}, "need at least one seed"),
        ({"methods": ["dyna_ppo", "dyna_ppo"]}, "methods: listed twice"),
        ({"eval_episodes": 0}, "eval_episodes must be >= 1"),
        ({"override_bc_coef": -1.0}, "override_bc_coef must be >= 0"),
    ],
)
def test_experiment_config_refuses_bad_values(over, message):
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(ExperimentConfig(), **over)


# ------------------------------------------------------------------------------------------------
# The method registry
# ------------------------------------------------------------------------------------------------
OLD_LABELS = {  # METHOD_LABELS before the registry: ids, folders and labels must not change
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


def _family_channel(name):
    m = methods.get_method(name)
    return m.family, m.channel


def test_method_registry_keeps_ids_labels_and_folders():
    for mid, label in OLD_LABELS.items():
        m = methods.get_method(mid)
        assert m.id == mid and m.label == label == methods.METHOD_LABELS[mid]
        assert ex.RunSpec(mid, "full_lap", 3).dir(Path("/r")) == Path(f"/r/full_lap/{mid}/seed3")
    ISSUE15 = {f"dyna_ppo_nli_{f}_{ch}" for f in ("bcc", "awbc") for ch in ("oracle", "text", "voice")}  # BC variants
    assert set(methods.METHODS) == set(OLD_LABELS) | {"dyna_ppo_nli", "dyna_ppo_nli_bc"} | ISSUE15  # bare names: text
    assert _family_channel("dyna_ppo_nli") == ("dyna_ppo_nli", "text")
    assert _family_channel("deep_coach") == ("deep_coach", "text") and _family_channel("ppo") == ("ppo", None)
    bc = {m.id for m in methods.METHODS.values() if m.bc}
    assert (
        bc == {"dyna_ppo_nli_bc", "dyna_ppo_nli_bc_oracle", "dyna_ppo_nli_bc_text", "dyna_ppo_nli_bc_voice"} | ISSUE15
    )
    masked = methods.get_method("dyna_ppo_nli_awbc_text").ppo_config(ExperimentConfig(), seed=3)
    assert (masked.bc.components, masked.bc.weighting, masked.seed, masked.bc.coef) == (
        "commanded",
        "advantage",
        3,
        0.5,
    )
    cfg = dataclasses.replace(ExperimentConfig(), override_bc_coef=0.7)
    assert {m.bc_coef(cfg) for m in methods.METHODS.values() if not m.bc} == {0.0}
    assert methods.get_method("dyna_ppo_nli_bc_voice").bc_coef(cfg) == 0.7
    assert methods.get_method("dyna_ppo_nli_text").with_channel("oracle").id == "dyna_ppo_nli_oracle"
    assert methods.get_method("deep_coach").with_channel("oracle").id == "deep_coach_oracle"
    assert methods.get_method("dyna_ppo").with_channel("oracle").id == "dyna_ppo"
    dc = methods.get_method("deep_coach_voice").coach_config(ExperimentConfig(), seed=4, root=Path("/r"))
    assert (dc.channel, dc.kinds, dc.praise_every_s, dc.seed, dc.cache_dir) == (
        "voice",
        "rewards",
        1.0,
        4,
        "/r/voice_cache",
    )
    assert {m.id for m in methods.METHODS.values() if m.needs_classifier} == {
        m for m in methods.METHODS if m.endswith(("_text", "_voice"))
    } | {"deep_coach", "dyna_ppo_nli", "dyna_ppo_nli_bc"}


def test_unknown_method_lists_the_known_ids_and_ids_register_once():
    with pytest.raises(ValueError, match="unknown method 'dqn'; known: ppo, dyna_ppo, dyna_ppo_nli_oracle"):
        methods.get_method("dqn")
    with pytest.raises(ValueError, match="already registered"):
        methods.register_method(methods.get_method("ppo"))
    m = methods.register_method(methods.Method("my_ppo", "My PPO", methods.get_method("ppo").trainer, family="my_ppo"))
    try:
        assert (
            ExperimentConfig(methods=["my_ppo"]).methods == ["my_ppo"] and methods.METHOD_LABELS["my_ppo"] == "My PPO"
        )
    finally:
        del methods.METHODS[m.id]


# ------------------------------------------------------------------------------------------------
# CLI defaults and help come from the dataclasses
# ------------------------------------------------------------------------------------------------
def _real_default(cls, name):
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def _resolve(target):
    import importlib

    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


def _cli_options(fn):
    for name, p in inspect.signature(fn).parameters.items():
        src = getattr(p.default, "field_source", None)
        yield name, p.default, src


def test_every_cli_default_equals_the_dataclass_default():
    from rl_eval import cli as rl_cli
    from nli_taxonomy.cli_options import MISSING
    from rl_eval.live import cli as live_cli
    from rl_eval.live.session import LiveConfig

    checked = 0
    from nli_taxonomy import classifier_cli

    for fn in (
        rl_cli.compare,
        rl_cli.train,
        rl_cli.evaluate_cmd,
        rl_cli.robustness_cmd,
        live_cli.live,
        classifier_cli.train,
    ):
        for pname, info, src in _cli_options(fn):
            if src is None:
                continue
            obj = _resolve(src.target)
            real = (
                _real_default(obj, src.name)
                if dataclasses.is_dataclass(obj)
                else inspect.signature(obj).parameters[src.name].default
            )
            if src.override:  # "keep the config's value"; the help names the built-in default
                assert info.default is None and "Default: the config's value" in info.help, (fn.__name__, pname)
                assert real is None or "built-in default" in info.help, (fn.__name__, pname, info.help)
            elif src.cli_default is not MISSING:  # the few deliberate differences, listed
                if fn is classifier_cli.train:  # --pool-layers takes "1,2,3" (None: the field's list)
                    assert (pname, info.default) == ("pool_layers", None), (fn.__name__, pname)
                else:
                    assert fn is live_cli.live and live_cli.CLI_DEFAULTS[src.name] == info.default, (fn.__name__, pname)
            else:
                got = info.default.value if hasattr(info.default, "value") else info.default
                assert got == real, (fn.__name__, pname, got, real)
            assert info.help, (fn.__name__, pname)
            checked += 1
    # nli live: every option is a LiveConfig field, each made from it (no hand-written default)
    live_opts = {pname: src for pname, _, src in _cli_options(live_cli.live)}
    assert all(src is not None and src.target.endswith(":LiveConfig") and src.name == p for p, src in live_opts.items())
    assert set(live_opts) <= {f.name for f in dataclasses.fields(LiveConfig)}
    assert set(live_cli.CLI_DEFAULTS) == {"out"}
    # nli rl compare: the options that override the config are all built from ExperimentConfig
    comp = {pname: src for pname, _, src in _cli_options(rl_cli.compare)}
    assert {p: comp[p].name for p in ("steps", "seeds", "methods", "tasks", "eval_episodes", "videos")} == {
        "steps": "total_timesteps",
        "seeds": "seeds",
        "methods": "methods",
        "tasks": "tasks",
        "eval_episodes": "eval_episodes",
        "videos": "save_video",
    }
    assert comp["workers"].target == "rl_eval.experiment:run_experiment"
    assert checked >= 25
    # nli train: every TrainingArguments option is made from its field
    train_opts = {pname: src for pname, _, src in _cli_options(classifier_cli.train)}
    assert {p for p, src in train_opts.items() if src is None} == {"out", "data"}


def test_live_help_text_is_the_field_docstring():
    from typer.testing import CliRunner

    app = _nli_app()
    from nli_taxonomy.cli_options import field_help

    assert field_help("rl_eval.live.session:LiveConfig", "min_silence_ms") == "Trailing silence that ends an utterance"
    out = " ".join(
        CliRunner().invoke(app, ["live", "--help"], env={"COLUMNS": "400", "TERMINAL_WIDTH": "400"}).output.split()
    )
    assert "Trailing silence that ends an utterance [default: 250]" in out
    out = " ".join(
        CliRunner()
        .invoke(app, ["rl", "compare", "--help"], env={"COLUMNS": "400", "TERMINAL_WIDTH": "400"})
        .output.split()
    )
    assert "Env-step budget per run" in out and "built-in default 12288" in out


@pytest.mark.parametrize(
    "target",
    [
        "rl_eval.config:ExperimentConfig",
        "rl_eval.live.session:LiveConfig",
        "rl_eval.algos.ppo:PPOConfig",
        "rl_eval.coach:CoachConfig",
        "rl_eval.algos.dyna_ppo:RewardModelConfig",
    ],
)
def test_source_parser_reads_the_real_defaults_and_docstrings(target):
    """nli_taxonomy.cli_options reads defaults from the source (no import): they must be the dataclass's."""
    from nli_taxonomy.cli_options import MISSING, dataclass_fields

    cls = _resolve(target)
    parsed = dataclass_fields(target)
    assert set(parsed) == {f.name for f in dataclasses.fields(cls)}
    for f in dataclasses.fields(cls):
        if parsed[f.name].default is not MISSING:
            assert parsed[f.name].default == _real_default(cls, f.name), f.name
    if target.endswith(("ExperimentConfig", "LiveConfig")):
        assert all(p.help for p in parsed.values()), [n for n, p in parsed.items() if not p.help]


# ------------------------------------------------------------------------------------------------
# Pooling finished comparisons
# ------------------------------------------------------------------------------------------------
def test_pooled_statistics_equal_those_of_the_concatenated_seeds():
    from rl_eval.metrics import mean_ci

    rng = np.random.default_rng(0)
    for sizes in ((20, 20), (3, 7, 1), (2, 1)):
        xs = [list(rng.uniform(0, 100, n)) for n in sizes]
        pooled = rl_report.pool_stats([mean_ci(x).to_dict() for x in xs])
        ref = mean_ci([v for x in xs for v in x]).to_dict()
        for k in ("mean", "lo", "hi", "std"):
            assert pooled[k] == pytest.approx(ref[k], rel=1e-12), (sizes, k)
        assert pooled["n"] == ref["n"]
    assert rl_report.pool_stats([mean_ci([]).to_dict()])["n"] == 0
    assert math.isnan(rl_report.pool_stats([mean_ci([5.0]).to_dict()])["lo"])


def _fake_folder(root: Path, seeds, cfg=None, with_runs=True):
    """A comparison folder: experiment.json and finished runs (result.json + curve.json) with made-up metrics."""
    from rl_eval.report import aggregate, steps_to_match

    cfg = cfg or dataclasses.replace(
        preset("paper"), seeds=list(seeds), tasks=["full_lap"], methods=["dyna_ppo", "dyna_ppo_nli_bc_text"]
    )
    atomic_write_json(root / "experiment.json", cfg.to_dict(), strict=True)
    results = []
    for m in cfg.methods:
        for s in cfg.seeds:
            rng = np.random.default_rng(s * 7 + len(m))
            lap = float(rng.uniform(10, 100))
            r = {
                "method": m,
                "task": "full_lap",
                "seed": s,
                "success_rate": float(lap > 90) * 100,
                "lap_completion_pct": lap,
                "cumulative_reward": lap * 3,
                "avg_deviation_m": 0.5,
                "instructions_spoken": 0,
                "overridden_share": 0.0,
                "env_steps_per_s": 900.0,
                "episodes": 30,
            }
            curve = [
                {"global_step": 1024 * (i + 1), "lap_completion_pct": lap * (i + 1) / 8, "success_rate": 0.0}
                for i in range(8)
            ]
            results.append({**r, "curve": curve})
            if with_runs:
                d = ex.RunSpec(m, "full_lap", s).dir(root)
                atomic_write_json(d / "result.json", r, strict=True)
                atomic_write_json(d / "curve.json", curve, strict=True)
    if not with_runs:  # only the report's files, as committed under benchmarks/results/
        atomic_write_json(root / "summary.json", aggregate(results), strict=True)
        atomic_write_json(root / "steps_to_match.json", steps_to_match(results)[1], strict=True)
    return results


@pytest.mark.parametrize("with_runs", [True, False])
def test_pool_folders_gives_the_report_statistics_of_all_seeds(tmp_path, with_runs):
    from typer.testing import CliRunner

    app = _nli_app()
    from rl_eval.report import aggregate, steps_to_match

    a = _fake_folder(tmp_path / "a", range(300, 305), with_runs=with_runs)
    b = _fake_folder(tmp_path / "b", range(400, 403), with_runs=with_runs)
    r = CliRunner().invoke(
        app, ["rl", "report", "--pool", str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "p")]
    )
    assert r.exit_code == 0, r.output
    pooled = _strict_json((tmp_path / "p" / "summary.json").read_text())
    ref = aggregate(a + b)
    for m in ("dyna_ppo", "dyna_ppo_nli_bc_text"):
        assert pooled["full_lap"][m]["seeds"] == [300, 301, 302, 303, 304, 400, 401, 402]
        for k in ("lap_completion_pct", "success_rate", "cumulative_reward"):
            for s in ("mean", "lo", "hi", "std"):
                assert pooled["full_lap"][m][k][s] == pytest.approx(ref["full_lap"][m][k][s], rel=1e-9)
    stm = _strict_json((tmp_path / "p" / "steps_to_match.json").read_text())
    ref_stm = steps_to_match(a + b)[1]
    assert {m: (v["reached"], v["seeds"]) for m, v in stm["methods"].items()} == {
        m: (v["reached"], v["seeds"]) for m, v in ref_stm["methods"].items()
    }
    md = (tmp_path / "p" / "REPORT.md").read_text()
    assert "# Pooled RL comparison: 8 seeds from 2 folders" in md and "| DynaPPO+NLI+BC (text) |" in md
    assert f"nli rl report --pool {tmp_path / 'a'} {tmp_path / 'b'} --out {tmp_path / 'p'}" in md
    assert _strict_json((tmp_path / "p" / "pooled_from.json").read_text())["sources"][1]["folder"] == str(
        tmp_path / "b"
    )


def test_pool_refuses_overlapping_seeds_and_different_configs(tmp_path):
    from typer.testing import CliRunner

    app = _nli_app()

    _fake_folder(tmp_path / "a", range(300, 303))
    _fake_folder(tmp_path / "b", range(302, 305))
    with pytest.raises(ValueError, match="seed 302 is in both"):
        rl_report.pool_folders([tmp_path / "a", tmp_path / "b"])
    other = dataclasses.replace(
        preset("paper"), seeds=[500], tasks=["full_lap"], methods=["dyna_ppo"], total_timesteps=4096
    )
    _fake_folder(tmp_path / "c", [500], cfg=other)
    r = CliRunner().invoke(
        app, ["rl", "report", "--pool", str(tmp_path / "a"), str(tmp_path / "c"), "--out", str(tmp_path / "p")]
    )
    assert (
        r.exit_code == 2 and "ran different configurations" in r.output and "total_timesteps: 8192 -> 4096" in r.output
    )
    r = CliRunner().invoke(app, ["rl", "report", str(tmp_path / "a"), str(tmp_path / "c")])
    assert r.exit_code == 2 and "--pool" in r.output


def test_the_committed_40_seed_table_is_the_pool_of_the_two_seed_sets(tmp_path):
    """rl_eval/README.md's 40-seed rows come from benchmarks/results/rl_compare/pooled_40seeds/, which
    `nli rl report --pool` rebuilds from the two seed sets' folders (no training)."""
    res = ROOT / "benchmarks" / "results" / "rl_compare"
    committed = res / "pooled_40seeds"
    rl_report.write_pooled_report([res, res / "seeds400-419"], tmp_path)
    assert _strict_json((tmp_path / "summary.json").read_text()) == _strict_json(
        (committed / "summary.json").read_text()
    )
    assert (tmp_path / "steps_to_match.json").read_text() == (committed / "steps_to_match.json").read_text()
    pooled = _strict_json((committed / "summary.json").read_text())
    reached = _strict_json((committed / "steps_to_match.json").read_text())["methods"]
    readme = (ROOT / "rl_eval" / "README.md").read_text()
    section = readme[readme.index("| **all 40 seeds** |") :].split("\n\n")[0].splitlines()[1:]
    cells = [[c.strip().replace("*", "") for c in line.strip().strip("|").split("|")] for line in section]
    rows = {c[0]: c for c in cells}
    labels = {
        "DynaPPO": "dyna_ppo",
        "DynaPPO+NLI (text), the paper's method": "dyna_ppo_nli_text",
        "DynaPPO+NLI (voice), the paper's method": "dyna_ppo_nli_voice",
        "DynaPPO+NLI+BC (text)": "dyna_ppo_nli_bc_text",
        "DynaPPO+NLI+BC (voice)": "dyna_ppo_nli_bc_voice",
    }
    assert set(rows) == set(labels)
    fl, lf = pooled["full_lap"], pooled["lane_following"]
    base = fl["dyna_ppo"]["lap_completion_pct"]["mean"]
    for label, m in labels.items():
        _, succ, lap, ratio, share, dev, over = rows[label]
        x = fl[m]["lap_completion_pct"]
        assert x["n"] == 40 and lap == f"{x['mean']:.1f} [{max(x['lo'], 0):.1f}, {min(x['hi'], 100):.1f}]", label
        if m in lf:
            y = lf[m]["success_rate"]
            assert succ == f"{y['mean']:.0f} [{max(y['lo'], 0):.0f}, {min(y['hi'], 100):.0f}]", label
        assert ratio == ("" if m == "dyna_ppo" else f"{x['mean'] / base:.2f}x"), label
        assert share == f"{reached[m]['reached']}/{reached[m]['seeds']}", label
        assert dev == f"{fl[m]['avg_deviation_m']['mean']:.2f}", label
        assert over == (f"{100 * fl[m]['overridden_share']['mean']:.1f}" if m != "dyna_ppo" else "0"), label


def test_committed_rl_results_are_strict_json():
    """summary.json & co. under benchmarks/results/: null, never NaN / Infinity (strict parsers reject those)."""
    files = sorted((ROOT / "benchmarks" / "results" / "rl_compare").rglob("*.json"))
    files += sorted((ROOT / "benchmarks" / "results" / "rl_bench").glob("*.json"))
    assert len(files) >= 20
    for p in files:
        _strict_json(p.read_text())
    bench = _strict_json((ROOT / "benchmarks" / "results" / "rl_bench" / "bench_rl.json").read_text())
    assert bench["training"]["steps"] == 8192 and not bench["quick"] and bench["commit"]
