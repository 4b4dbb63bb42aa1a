"""The plug-in: commands from the taxonomy, abstention, and defined no-ops for input that is not an utterance."""

from __future__ import annotations

import pytest
import torch  # noqa: F401  (a core dependency: a broken install fails, never skips)

from nli_taxonomy import load_taxonomy
from nli_taxonomy.instruction import ActionOverride, NoOp, VoiceReward, command_for
from nli_taxonomy.interpreter import Interpreter, screen_input
from nli_taxonomy.model import ModelLoadError

TAX = load_taxonomy()


def test_commands_come_from_the_taxonomy(interp):
    ins = interp.interpret("take a left")
    assert (ins.type, ins.subtype) == ("action", "turn_left")
    assert ins.command == command_for(TAX, "turn_left")
    assert (
        isinstance(ins.command, ActionOverride) and ins.command.steer == TAX.subtype("turn_left").implementation.steer
    )
    great = interp.interpret("great job")
    assert great.type == "reward" and great.command == VoiceReward(TAX.subtype("great").implementation.reward)
    none = interp.interpret("um okay so")
    assert none.subtype == "none" and isinstance(none.command, NoOp) and "not actionable" in none.command.reason
    assert 0.0 < ins.confidence <= 1.0 and abs(sum(ins.scores.values()) - 1.0) < 1e-4


def test_profile_overrides_the_implementation(model_dir):
    it = Interpreter.from_pretrained(model_dir, profile="racetrack", threshold=0.0, margin=0.0)
    want = load_taxonomy(profile="racetrack").subtype("turn_left").implementation.steer
    assert want != TAX.subtype("turn_left").implementation.steer
    assert it.interpret("take a left").command.steer == want


def test_multi_label_utterance_acts_on_the_actionable_label(interp):
    ins = interp.interpret("there is a stop sign so stop")
    assert ins.subtype == "stop" and ins.command.brake == TAX.subtype("stop").implementation.brake
    assert set(ins.labels) >= {"stop", "causal"}


def test_abstains_below_threshold_or_margin(model_dir):
    ins = Interpreter.from_pretrained(model_dir, threshold=1.0).interpret("take a left")
    assert isinstance(ins.command, NoOp) and ins.command.reason.startswith("abstained: confidence")
    assert ins.subtype == "turn_left"  # the guess is kept, the agent is not told to act
    ins = Interpreter.from_pretrained(model_dir, threshold=0.0, margin=1.0).interpret("take a left")
    assert isinstance(ins.command, NoOp) and "too close" in ins.command.reason
    with pytest.raises(ValueError, match="threshold must be in"):
        Interpreter.from_pretrained(model_dir, threshold=1.5)


@pytest.mark.parametrize(
    "raw, reason",
    [
        ("", "empty input"),
        ("   \t\n ", "whitespace-only input"),
        (None, "empty input"),
        (("take a left " * 900)[:10_000], "input too long"),
        ("左に曲がってください", "non-English"),
        ("поверни налево", "non-English"),
        (b"\xff\xfe\x00\x81binary", "binary input"),
        ("left\x00\x01\x02", "binary input"),
        ("\x07\x08\x1b\x07\x08\x1b", "control-character"),
        ("12345 ?!", "no words"),
        (12345, "not text"),
    ],
)
def test_bad_input_is_a_defined_noop_never_an_exception(interp, raw, reason):
    ins = interp.interpret(raw)
    assert isinstance(ins.command, NoOp) and reason in ins.command.reason
    assert ins.type is None and ins.subtype is None and ins.confidence == 0.0
    assert ins.to_dict()["command"]["kind"] == "noop"


def test_stray_control_characters_are_stripped_not_fatal(interp):
    ins = interp.interpret("take a left\x07\r\n")
    assert ins.subtype == "turn_left"
    assert screen_input("take\u200b a left").text == "take a left"  # zero-width space (Cf) removed


def test_batch_keeps_order_and_matches_single(interp):
    texts = ["take a right", "", "stop stop stop", b"\xff\xfe", "great job"]
    batch = interp.interpret_batch(texts)
    assert [b.subtype for b in batch] == ["turn_right", None, "stop", None, "great"]
    for t, b in zip(texts, batch):
        single = interp.interpret(t)
        assert single.subtype == b.subtype and abs(single.confidence - b.confidence) < 1e-4


def test_model_labels_must_match_the_taxonomy(model_dir, tmp_path):
    import tomllib

    raw = tomllib.loads(open(TAX.source, encoding="utf-8").read())
    raw["types"][-1]["subtypes"][0]["id"] = "chatter"
    from nli_taxonomy.taxonomy import parse_taxonomy

    other = parse_taxonomy(raw, "other.toml")
    with pytest.raises(ModelLoadError, match="differ from the taxonomy"):
        Interpreter.from_pretrained(model_dir, taxonomy=other)
    with pytest.raises(ModelLoadError, match="model directory not found"):
        Interpreter.from_pretrained(tmp_path / "missing")


# --- the shipped default model with the real MiniLM --------------------------------------------
@pytest.mark.integration
def test_shipped_default_model_maps_clear_utterances_to_commands():
    it = Interpreter.from_pretrained()  # nli_taxonomy/models/default + bundled all-MiniLM-L6-v2
    cases = {
        "take a left": "turn_left",
        "go right, right, right": "turn_right",
        "stop! stop the car": "stop",
        "speed up a bit, go faster": "speed_up",
        "slow down, slow down": "slow_down",
        "great job, you're doing really well": "great",
        "you crashed into the wall": "accident",
        "um let me think": "none",
    }
    got = it.interpret_batch(list(cases))
    assert [g.subtype for g in got] == list(cases.values())
    left = it.interpret("take a left")
    assert (
        isinstance(left.command, ActionOverride) and left.command.steer == TAX.subtype("turn_left").implementation.steer
    )
    assert it.interpret("great job, you're doing really well").command == command_for(TAX, "great")
    for foreign in ("gira a la izquierda por favor", "bitte langsamer fahren jetzt", "tourne à gauche s'il te plaît"):
        ins = it.interpret(foreign)
        assert isinstance(ins.command, NoOp) and "non-English" in ins.command.reason, foreign
    # the English corpus never trips the non-English screen
    from corpus.instructions import DEFAULT_DATA_DIR  # the shipped instruction corpus
    from nli_taxonomy.data import load_labeled_splits

    test = load_labeled_splits(DEFAULT_DATA_DIR, TAX)["test"]
    assert len(test.texts) >= 400  # the fixed 418-item test split, not an empty folder
    flagged = [t for t in test.texts if screen_input(t, vocab=it._vocab).reason]
    assert not flagged, flagged[:10]
