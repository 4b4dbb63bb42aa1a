"""One way to configure (issue 22, item 3): every config dataclass derives from nli_taxonomy.config_base.ConfigBase,
round-trips through to_dict / from_dict and a file, names the class and the key in its errors, and the CLI options
built from config fields take their defaults and help from the field."""

from __future__ import annotations

import ast
import dataclasses
import importlib
import json
from pathlib import Path

import pytest

from nli_taxonomy.config_base import ConfigBase, ConfigError

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("nli_taxonomy", "corpus", "annotation", "rl_eval")
SUFFIXES = ("Config", "Options", "Arguments")
NESTED = {"rl_eval.reward:RewardParams", "rl_eval.actions:ActionMap"}
"""configs nested in one (TaskConfig's reward and actions) whose names do not end like the others"""
REQUIRED = {
    "ClassifierConfig": {"label_names": ["stop", "go"], "taxonomy_name": "t", "taxonomy_version": "1"},
    "AgentConfig": {"obs_dim": 7},
}
"""fields without a default, per class: what the round trip builds them with"""


def _is_dataclass_decorator(d: ast.expr) -> bool:
    f = d.func if isinstance(d, ast.Call) else d
    return (isinstance(f, ast.Name) and f.id == "dataclass") or (isinstance(f, ast.Attribute) and f.attr == "dataclass")


def discovered() -> list[str]:
    """``module:Class`` of every dataclass in the packages named *Config / *Options / *Arguments (by walking the
    source, so a new one cannot be missed by forgetting to list it), plus :data:`NESTED`."""
    out = set(NESTED)
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"))
            module = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            for node in ast.walk(tree):
                if (
                    isinstance(node, ast.ClassDef)
                    and node.name.endswith(SUFFIXES)
                    and any(_is_dataclass_decorator(d) for d in node.decorator_list)
                ):
                    out.add(f"{module}:{node.name}")
    return sorted(out)


TARGETS = discovered()


def _cls(target: str) -> type:
    module, name = target.split(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as e:  # a part whose extra is not installed
        pytest.skip(f"{module}: {e}")
    return getattr(mod, name)


def _instance(cls: type):
    return cls(**REQUIRED.get(cls.__name__, {}))


def test_the_walk_finds_the_config_classes():
    names = {t.split(":")[1] for t in TARGETS}
    assert len(TARGETS) >= 21, TARGETS
    assert {
        "ExperimentConfig",
        "PPOConfig",
        "TranscribeConfig",
        "VadOptions",
        "TrainingArguments",
        "LiveConfig",
        "ClassifierConfig",
        "ExportConfig",
        "SpeechDetectionOptions",
    } <= names


@pytest.mark.parametrize("target", TARGETS)
def test_every_config_class_derives_from_the_base(target):
    cls = _cls(target)
    assert dataclasses.is_dataclass(cls) and issubclass(cls, ConfigBase), f"{target}: derive from ConfigBase"
    own = {k for k in ("to_json", "as_json", "as_dict") if k in vars(cls)}
    assert not own, f"{target}: serialises with {own}; the base's to_dict is the one serialiser"
    assert "__post_init__" not in vars(cls), f"{target}: checks go in validate() (the base's __post_init__ runs it)"


@pytest.mark.parametrize("target", TARGETS)
def test_round_trip_to_dict_from_dict(target):
    cls = _cls(target)
    obj = _instance(cls)
    d = obj.to_dict()
    text = json.dumps(d)  # JSON-shaped: nothing json cannot write

    def no_tuples(v):
        assert not isinstance(v, tuple) and not dataclasses.is_dataclass(v), (target, v)
        for x in v.values() if isinstance(v, dict) else v if isinstance(v, list) else ():
            no_tuples(x)

    no_tuples(d)
    back = cls.from_dict(json.loads(text))
    assert back == obj and type(back) is cls
    assert back.to_dict() == d


@pytest.mark.parametrize("target", TARGETS)
def test_an_unknown_key_names_the_class_and_the_key(target):
    cls = _cls(target)
    d = {**_instance(cls).to_dict(), "no_such_setting": 1}
    with pytest.raises(ConfigError) as e:
        cls.from_dict(d)
    msg = str(e.value)
    assert cls.__name__ in msg and "'no_such_setting'" in msg, msg
    assert all(f.name in msg for f in dataclasses.fields(cls)), f"{msg}: lists the known keys"


def test_nested_configs_tuples_and_type_errors_are_named():
    from rl_eval.envs.racetrack import TaskConfig
    from rl_eval.reward import RewardParams

    t = TaskConfig.from_dict({"task": "avoidance", "reward": {"beta": [1, 2, 3]}, "actions": {"drag_per_s": 0}})
    assert isinstance(t.reward, RewardParams) and t.reward.beta == (1.0, 2.0, 3.0) and t.actions.drag_per_s == 0.0
    assert t.to_dict()["reward"]["beta"] == [1.0, 2.0, 3.0]
    with pytest.raises(ConfigError, match=r"^TaskConfig: reward\.beta: expected a list of float \(3 values\)"):
        TaskConfig.from_dict({"reward": {"beta": [1, 2]}})
    with pytest.raises(ConfigError, match=r"^run\.json: policy_hz: expected int, got str 'fast'"):
        TaskConfig.from_dict({"policy_hz": "fast"}, where="run.json")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['colour'\] in 'actions' for ActionMap; known keys"):
        TaskConfig.from_dict({"actions": {"colour": 1}})
    with pytest.raises(ConfigError, match=r"AgentConfig: missing key\(s\) \['obs_dim'\]"):
        _cls("rl_eval.algos.agent:AgentConfig").from_dict({})


def test_validate_raises_a_config_error_naming_the_class():
    from corpus.pipeline import TranscribeConfig
    from corpus.speech.vad import VadOptions
    from rl_eval.live.session import LiveConfig

    with pytest.raises(ConfigError, match=r"^TranscribeConfig\.workers must be >= 1, got 0$"):
        TranscribeConfig(workers=0)
    with pytest.raises(ValueError, match=r"^VadOptions\.threshold must be in \(0, 1\)"):  # still a ValueError
        VadOptions(threshold=2.0)
    with pytest.raises(ConfigError, match=r"^--stt: unknown engine"):  # a CLI's own words stay as they are
        LiveConfig(stt="nope")
    with pytest.raises(ConfigError, match=r"^corpus\.json: TranscribeConfig\.workers must be >= 1"):
        TranscribeConfig.from_dict({"workers": 0}, where="corpus.json")


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_save_and_load_a_file(tmp_path, suffix):
    from rl_eval.config import ExperimentConfig, preset
    from corpus.synth import SynthConfig

    for obj in (
        preset("paper"),
        SynthConfig(voices=("espeak:en",), rate_wpm=(150, 170)),
        _instance(_cls("nli_taxonomy.training:TrainingArguments")),
    ):
        p = obj.save(tmp_path / f"{type(obj).__name__}{suffix}")
        assert type(obj).load(p) == obj
        assert not list(tmp_path.glob(".*.tmp*")), "written atomically: no temporary file left"
    assert ExperimentConfig.load(tmp_path / f"ExperimentConfig{suffix}") == preset("paper")


def test_load_errors_name_the_file(tmp_path):
    from corpus.synth import SynthConfig

    with pytest.raises(ConfigError, match=r"missing\.json: config file not found"):
        SynthConfig.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ConfigError, match=r"bad\.json: not valid JSON"):
        SynthConfig.load(tmp_path / "bad.json")
    (tmp_path / "x.json").write_text(json.dumps({"sessions": 2, "colour": "red"}))
    with pytest.raises(ConfigError, match=r"x\.json: unknown key\(s\) \['colour'\] for SynthConfig"):
        SynthConfig.load(tmp_path / "x.json")
    (tmp_path / "y.toml").write_text("sessions = 0\n")
    with pytest.raises(ConfigError, match=r"y\.toml: SynthConfig\.sessions must be >= 1, got 0"):
        SynthConfig.load(tmp_path / "y.toml")
    with pytest.raises(ConfigError, match=r"\.toml or \.json"):
        SynthConfig().save(tmp_path / "z.yaml")
    from rl_eval.coach import CoachConfig

    with pytest.raises(ConfigError, match=r"CoachConfig\.taxonomy_profile: TOML has no null"):
        CoachConfig(taxonomy_profile=None).save(tmp_path / "c.toml")  # its default is not None: use .json
    assert CoachConfig.load(CoachConfig(taxonomy_profile=None).save(tmp_path / "c.json")).taxonomy_profile is None


# ------------------------------------------------------------------------------------------------
# One mechanism for CLI options: nli_taxonomy.cli_options.field_option, for nli rl / live / train and transcribe
# ------------------------------------------------------------------------------------------------
def test_cli_option_generation_uses_the_field_docs_and_defaults():
    from nli_taxonomy.cli_options import dataclass_fields, field_help, field_option

    info = field_option("corpus.pipeline:TranscribeConfig", "beam_size", min=1)
    assert info.default == 1 and info.help == "Whisper beam width (1 = greedy)."
    # a field inherited from a base class (VadOptions <- SpeechDetectionOptions) is found, with its docstring
    fields = dataclass_fields("corpus.speech.vad:VadOptions")
    assert list(fields) == [f.name for f in dataclasses.fields(_cls("corpus.speech.vad:VadOptions"))]
    assert fields["threshold"].default == 0.5 and field_help("corpus.speech.vad:VadOptions", "threshold") == (
        "Speech starts when Silero's probability reaches this."
    )
    assert fields["min_silence_ms"].default == 500  # VadOptions redeclares it: its own default, not the base's
    assert dataclass_fields("corpus.speech.endpointing:EndpointerOptions")["min_silence_ms"].default == 250


def test_transcribe_options_come_from_the_config_fields():
    import inspect

    from typer.testing import CliRunner

    from conftest import nli_cli_app
    from corpus import cli as corpus_cli
    from corpus.pipeline import TranscribeConfig
    from corpus.speech.vad import VadOptions

    made = 0
    for name, p in inspect.signature(corpus_cli.transcribe).parameters.items():
        src = getattr(p.default, "field_source", None)
        if src is None:
            continue
        cls = {"corpus.pipeline:TranscribeConfig": TranscribeConfig, "corpus.speech.vad:VadOptions": VadOptions}[
            src.target
        ]
        real = {f.name: f for f in dataclasses.fields(cls)}[src.name].default
        got = p.default.default.value if hasattr(p.default.default, "value") else p.default.default
        assert got == real, (name, got, real)
        assert p.default.help, name
        made += 1
    assert made >= 15
    assert not hasattr(corpus_cli, "_default"), "one mechanism: cli_options.field_option"
    out = " ".join(
        CliRunner()
        .invoke(nli_cli_app(), ["transcribe", "--help"], env={"COLUMNS": "400", "TERMINAL_WIDTH": "400"})
        .output.split()
    )
    assert "Whisper beam width (1 = greedy). [default: 1]" in out
    assert "Speech starts when Silero's probability reaches this. [default: 0.5]" in out
    assert "--workers" in out and "[default: 2]" in out
