"""The taxonomy file is the single source of truth: its contents, validation and commands."""

import subprocess
import sys
import tomllib

import numpy as np
import pytest

from nli_taxonomy import ActionOverride, NoOp, TaxonomyError, VoiceReward, command_for, load_taxonomy
from nli_taxonomy.taxonomy import DEFAULT_TAXONOMY_PATH, parse_taxonomy


@pytest.fixture(scope="module")
def raw():
    return tomllib.loads(DEFAULT_TAXONOMY_PATH.read_text())


def test_table1_levels_and_implementations():
    tax = load_taxonomy()
    assert tax.type_names == ["action", "reward", "reasoning", "state", "none"]
    assert tax.action_ids() == ["go_straight", "turn_left", "turn_right", "speed_up", "slow_down", "stop"]
    assert tax.reward_ids() == ["great", "good", "bad", "terrible", "mistake", "accident"]
    assert [tax.subtype(s).implementation.reward for s in tax.reward_ids()] == [30, 10, -10, -30, -30, -30]
    assert tax.subtype("turn_left").implementation.steer == -0.2
    assert tax.subtype("turn_right").implementation.steer == 0.2
    assert tax.subtype("go_straight").implementation.steer == 0.0
    assert tax.subtype("speed_up").implementation.throttle_delta == 0.15
    assert tax.subtype("slow_down").implementation.throttle_delta == -0.15
    assert tax.subtype("stop").implementation.brake == 1.0
    assert not tax.subtype("causal").actionable and not tax.subtype("none").actionable


def test_commands_apply_to_the_current_action():
    tax = load_taxonomy()
    agent = np.array([0.4, 0.9, 0.0])
    speed_up = command_for(tax, "speed_up")
    assert isinstance(speed_up, ActionOverride) and speed_up.duration_s == tax.default_duration_s
    np.testing.assert_allclose(speed_up.apply(agent), [0.4, 1.0, 0.0])  # delta, clipped at 1
    np.testing.assert_allclose(command_for(tax, "slow_down").apply(agent), [0.4, 0.75, 0.0])
    np.testing.assert_allclose(command_for(tax, "turn_left").apply(agent), [-0.2, 0.9, 0.0])
    np.testing.assert_allclose(command_for(tax, "stop").apply(agent), [0.4, 0.0, 1.0])
    assert command_for(tax, "terrible") == VoiceReward(-30.0)
    assert isinstance(command_for(tax, "describe"), NoOp)


def test_primary_label_is_the_actionable_one():
    tax = load_taxonomy()
    assert tax.primary_label(["causal", "stop"]) == "stop"
    assert tax.primary_label(["describe"]) == "describe"
    with pytest.raises(KeyError, match="unknown subtype 'stopp'"):
        tax.primary_label(["stopp"])


def test_praise_levels_are_defined_next_to_their_subtypes():
    """Rule 7 of corpus/DATA_CARD.md lives in the file: great is enthusiastic, good plain approval."""
    tax = load_taxonomy()
    great, good = tax.subtype("great"), tax.subtype("good")
    assert "enthusiastic" in great.definition.lower() and "plain approval" in good.definition.lower()
    assert 4 <= len(great.definition_examples) <= 6 and 4 <= len(good.definition_examples) <= 6
    assert not set(great.definition_examples) & set(good.definition_examples)
    assert tax.subtype("stop").definition == "" and tax.subtype("stop").definition_examples == ()


def test_environment_profile_overrides_only_named_fields():
    tax = load_taxonomy(profile="racetrack")
    assert tax.subtype("turn_left").implementation.steer == -0.3
    assert (
        tax.subtype("turn_left").implementation.duration_s
        == load_taxonomy().subtype("turn_left").implementation.duration_s
    )
    assert tax.subtype("stop").implementation == load_taxonomy().subtype("stop").implementation
    with pytest.raises(TaxonomyError, match="no environment profile 'carla'"):
        load_taxonomy(profile="carla")


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("version"), "missing required key 'version'"),
        (lambda d: d.update(colour="red"), r"unknown top-level key\(s\) \['colour'\]"),
        (
            lambda d: d["types"][0]["subtypes"][1]["implementation"].update(steer=-3),
            r"subtype 'turn_left'.implementation.steer: must be in \[-1, 1\]",
        ),
        (
            lambda d: d["types"][1]["subtypes"][0]["implementation"].update(reward="lots"),
            "reward: expected a finite number",
        ),
        (lambda d: d["types"][0]["subtypes"][0].update(id="turn_left"), "duplicate subtype id"),
        (
            lambda d: d["types"][0]["subtypes"][0]["implementation"].update(sterr=0),
            r"unknown implementation key\(s\) \['sterr'\]",
        ),
        (lambda d: d["environments"]["racetrack"].update(turn_up={"steer": 0}), "unknown subtype"),
        (
            lambda d: d["types"][1]["subtypes"][0].update(definition=""),
            r"subtype 'great'.definition: expected a non-empty string",
        ),
        (
            lambda d: d["types"][1]["subtypes"][0].update(definition_examples="Wow!"),
            r"great'.definition_examples: expected a list",
        ),
        (lambda d: d["types"][1]["subtypes"][0].update(definition_examples=["Wow!", "Wow!"]), "listed twice"),
        (lambda d: d["types"][1]["subtypes"][2].update(definition_examples=["Oops."]), "given without a 'definition'"),
        (lambda d: d["types"][1]["subtypes"][0].update(definitions="typo"), r"unknown key\(s\) \['definitions'\]"),
    ],
)
def test_invalid_files_name_the_key_and_problem(raw, mutate, message):
    import copy

    data = copy.deepcopy(raw)
    mutate(data)
    with pytest.raises(TaxonomyError, match=message):
        parse_taxonomy(data, source="bad.toml")


def test_unreadable_file_is_named(tmp_path):
    bad = tmp_path / "tax.toml"
    bad.write_text("name = [unclosed")
    with pytest.raises(TaxonomyError, match=r"tax.toml: not valid TOML"):
        load_taxonomy(bad)
    with pytest.raises(TaxonomyError, match="taxonomy file not found"):
        load_taxonomy(tmp_path / "missing.toml")


def test_import_is_light():
    code = "import sys, nli_taxonomy, corpus, annotation, rl_eval; print(sorted(m for m in ('torch','transformers','faster_whisper','highway_env','fastapi','datasets') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
