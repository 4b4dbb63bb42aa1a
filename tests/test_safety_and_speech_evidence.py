"""Safety asymmetry, n-best speech evidence and compound instructions (issue 12).

* ``[safety]`` in taxonomy.toml -> :class:`SafetyRule` (``_parse_safety``'s errors, the shipped rules);
* :meth:`Interpreter.decide` on hand-made probability vectors: a doubtful speed-up does nothing, a
  doubtful stop still slows, an uncertain stop/start never accelerates;
* :class:`Heard` weights and :meth:`Interpreter.interpret_heard`'s fusion of the recogniser's readings;
* :func:`split_clauses`, ``Instruction.then`` / ``sequence`` / ``to_dict``.

A real Interpreter on the tiny random BERT (as in test_interpreter.py) is used throughout; its
predictions are arbitrary, so decisions are tested on hand-made vectors, and fusion against the
classifier's own ``predict_scores``.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from nli_taxonomy import load_taxonomy  # noqa: E402
from nli_taxonomy.heard import Heard, Hypothesis  # noqa: E402
from nli_taxonomy.instruction import ActionOverride, NoOp, VoiceReward, command_for  # noqa: E402
from nli_taxonomy.interpreter import Interpreter, split_clauses  # noqa: E402
from nli_taxonomy.model import Scores  # noqa: E402
from nli_taxonomy.taxonomy import DEFAULT_TAXONOMY_PATH, SafetyRule, TaxonomyError, parse_taxonomy  # noqa: E402

TAX = load_taxonomy()
NAMES = TAX.label_names
RAW = tomllib.loads(DEFAULT_TAXONOMY_PATH.read_text(encoding="utf-8"))


def raw_copy() -> dict:
    """A fresh, editable copy of the shipped taxonomy.toml's data."""
    return copy.deepcopy(RAW)


def vec(**mass: float) -> np.ndarray:
    """A probability vector over ``TAX.label_names``: the given masses, the rest spread evenly."""
    assert set(mass) <= set(NAMES), set(mass) - set(NAMES)
    p = np.zeros(len(NAMES))
    for k, v in mass.items():
        p[NAMES.index(k)] = v
    rest = 1.0 - sum(mass.values())
    assert rest >= -1e-12
    others = [i for i, n in enumerate(NAMES) if n not in mass]
    p[others] = max(rest, 0.0) / len(others)
    return p


def throttle_up(cmd) -> bool:
    return isinstance(cmd, ActionOverride) and cmd.throttle_delta is not None and cmd.throttle_delta > 0


@pytest.fixture
def scripted(interp, monkeypatch):
    """The tiny interpreter whose classifier answers from a script: ``script[text] = {subtype: p}``."""
    script: dict[str, dict[str, float]] = {}

    def predict_scores(texts, batch_size=64):
        got = [script.get(t, {"none": 1.0}) for t in texts]  # text not in the script: "none"
        probs = np.stack([vec(**g) for g in got]).astype(np.float32)
        multi = np.stack([[1.0 if n in g and g[n] >= 0.5 else 0.0 for n in NAMES] for g in got])
        return Scores(probs, multi.astype(np.float32))

    monkeypatch.setattr(interp.classifier, "predict_scores", predict_scores)
    return interp, script


# === 1. the [safety] table ======================================================================
def test_shipped_safety_rules_load():
    rules = TAX.safety
    assert all(isinstance(r, SafetyRule) for r in rules.values())
    assert set(rules) <= set(NAMES)
    up, stop = rules["speed_up"], rules["stop"]
    assert up.min_confidence > stop.min_confidence  # accelerating needs more evidence than braking
    assert set(up.opposes) == {"stop", "slow_down"} and up.max_opposing <= 0.1
    assert up.fallback == "none"  # a doubtful speed-up does nothing
    assert stop.fallback == "slow_down"  # a doubtful stop still slows
    assert "slow_down" not in rules or rules["slow_down"].fallback != "stop"
    assert set(rules["turn_left"].opposes) == {"turn_right"} and set(rules["turn_right"].opposes) == {"turn_left"}
    # a profile keeps the rules
    assert load_taxonomy(profile="racetrack").safety == rules


def test_taxonomy_without_safety_table_has_no_rules():
    raw = raw_copy()
    del raw["safety"]
    assert parse_taxonomy(raw, "plain.toml").safety == {}


def test_safety_rule_defaults_are_permissive():
    raw = raw_copy()
    raw["safety"] = {"stop": {}}
    rule = parse_taxonomy(raw, "x.toml").safety["stop"]
    assert rule == SafetyRule(0.0, (), 1.0, "none")


@pytest.mark.parametrize(
    "edit, message",
    [
        (
            lambda s: s.update(speeed_up={"min_confidence": 0.9}),
            r"^edited\.toml: safety\.speeed_up: 'speeed_up' is not a subtype",
        ),
        (lambda s: s["stop"].update(min_conf=0.5), r"safety\.stop: unknown key\(s\) \['min_conf'\]"),
        (
            lambda s: s["stop"].update(min_confidence=1.5),
            r"safety\.stop\.min_confidence: expected a number in \[0, 1\], got 1\.5",
        ),
        (
            lambda s: s["stop"].update(min_confidence=-0.1),
            r"safety\.stop\.min_confidence: expected a number in \[0, 1\]",
        ),
        (
            lambda s: s["stop"].update(min_confidence="high"),
            r"safety\.stop\.min_confidence: expected a number in \[0, 1\], got 'high'",
        ),
        (
            lambda s: s["stop"].update(min_confidence=float("nan")),
            r"safety\.stop\.min_confidence: expected a number in \[0, 1\]",
        ),
        (
            lambda s: s["speed_up"].update(max_opposing=2),
            r"safety\.speed_up\.max_opposing: expected a number in \[0, 1\], got 2",
        ),
        (
            lambda s: s["speed_up"].update(opposes=["stopp"]),
            r"safety\.speed_up\.opposes: expected a list of subtype ids",
        ),
        (lambda s: s["speed_up"].update(opposes="stop"), r"safety\.speed_up\.opposes: expected a list of subtype ids"),
        (
            lambda s: s["stop"].update(fallback="brake_hard"),
            r"safety\.stop\.fallback: expected another subtype id .*'brake_hard'",
        ),
        (lambda s: s["stop"].update(fallback="stop"), r"safety\.stop\.fallback: expected another subtype id .*'stop'"),
        (lambda s: s.update(slow_down={"fallback": "stop"}), r"safety: fallback loop stop -> slow_down -> stop"),
        (
            lambda s: s.update(slow_down={"fallback": "go_straight"}, go_straight={"fallback": "stop"}),
            r"safety: fallback loop stop -> slow_down -> go_straight -> stop",
        ),
        (lambda s: s.update(stop=0.6), r"safety\.stop: expected a table"),
    ],
    ids=[
        "unknown-subtype",
        "unknown-key",
        "min-above-1",
        "min-below-0",
        "min-not-number",
        "min-nan",
        "max-opposing-above-1",
        "opposes-unknown",
        "opposes-not-list",
        "fallback-unknown",
        "fallback-self",
        "fallback-loop",
        "fallback-loop-3",
        "rule-not-table",
    ],
)
def test_bad_safety_rules_are_clear_errors(edit, message):
    raw = raw_copy()
    edit(raw["safety"])
    with pytest.raises(TaxonomyError, match=message):
        parse_taxonomy(raw, "edited.toml")


def test_safety_must_be_a_table():
    raw = raw_copy()
    raw["safety"] = ["speed_up"]
    with pytest.raises(TaxonomyError, match=r"edited\.toml: safety: expected a table of subtype rules"):
        parse_taxonomy(raw, "edited.toml")


@pytest.mark.parametrize(
    "edit",
    [lambda s: s["stop"].update(fallback=["slow_down"]), lambda s: s["speed_up"].update(opposes=[["stop"]])],
    ids=["fallback-list", "opposes-nested"],
)
def test_unhashable_safety_values_are_taxonomy_errors(edit):
    raw = raw_copy()
    edit(raw["safety"])
    with pytest.raises(TaxonomyError, match=r"safety\.(stop\.fallback|speed_up\.opposes)"):
        parse_taxonomy(raw, "edited.toml")


def test_boolean_confidence_is_rejected():
    raw = raw_copy()
    raw["safety"]["stop"]["min_confidence"] = True
    with pytest.raises(TaxonomyError, match=r"safety\.stop\.min_confidence"):
        parse_taxonomy(raw, "edited.toml")


def test_fallback_none_means_noop_even_without_a_none_subtype():
    """'none' is the no-op keyword, not a reference: renaming the none subtype keeps the shipped rules loadable."""
    raw = raw_copy()
    raw["types"][-1]["subtypes"][0]["id"] = "chatter"
    tax = parse_taxonomy(raw, "other.toml")
    assert "none" not in tax.label_names
    assert tax.safety["speed_up"].fallback == "none" and tax.safety["stop"].fallback == "slow_down"
    raw["safety"]["stop"]["fallback"] = "nothing"
    with pytest.raises(TaxonomyError, match=r"safety\.stop\.fallback: expected another subtype id"):
        parse_taxonomy(raw, "other.toml")


# === 2. decide: safety rules, then threshold and margin ========================================
def test_doubtful_speed_up_is_a_noop_naming_the_safety_rule(interp):
    subtype, conf, cmd = interp.decide(vec(speed_up=0.8, stop=0.1))
    assert isinstance(cmd, NoOp)
    assert "safety rule" in cmd.reason and "speed_up" in cmd.reason
    assert subtype == "speed_up" and conf == pytest.approx(0.8)  # the guess is kept
    # below min_confidence, alone
    _, _, cmd = interp.decide(vec(speed_up=0.84))
    assert isinstance(cmd, NoOp) and "safety rule" in cmd.reason and "0.85" in cmd.reason
    # confident but opposed: a little more than max_opposing on stop/slow_down
    _, _, cmd = interp.decide(vec(speed_up=0.9, slow_down=0.03, stop=0.03))
    assert isinstance(cmd, NoOp) and "opposed" in cmd.reason and "stop" in cmd.reason


def test_confident_speed_up_accelerates(interp):
    subtype, conf, cmd = interp.decide(vec(speed_up=0.97))
    assert subtype == "speed_up" and conf == pytest.approx(0.97)
    assert cmd == command_for(TAX, "speed_up") and throttle_up(cmd)


def test_doubtful_stop_still_slows_with_pooled_probability(interp):
    subtype, conf, cmd = interp.decide(vec(stop=0.45, slow_down=0.35, speed_up=0.1))
    assert subtype == "slow_down"
    assert conf == pytest.approx(0.8)  # stop + slow_down
    assert cmd == command_for(TAX, "slow_down")
    assert isinstance(cmd, ActionOverride) and cmd.throttle_delta < 0 and not throttle_up(cmd)
    # a doubtful stop with no slow_down at all still slows, never accelerates
    subtype, _, cmd = interp.decide(vec(stop=0.5, speed_up=0.4))
    assert subtype == "slow_down" and cmd == command_for(TAX, "slow_down")


def test_confident_stop_brakes(interp):
    subtype, _, cmd = interp.decide(vec(stop=0.7, speed_up=0.2))
    assert subtype == "stop" and cmd == command_for(TAX, "stop") and cmd.brake == 1.0


def test_doubtful_turn_is_a_noop(interp):
    subtype, _, cmd = interp.decide(vec(turn_left=0.7, turn_right=0.2))
    assert subtype == "turn_left" and isinstance(cmd, NoOp)
    assert "safety rule" in cmd.reason and "turn_right" in cmd.reason
    _, _, cmd = interp.decide(vec(turn_left=0.5))
    assert isinstance(cmd, NoOp) and "safety rule" in cmd.reason
    _, _, cmd = interp.decide(vec(turn_right=0.7, turn_left=0.2))
    assert isinstance(cmd, NoOp) and "turn_left" in cmd.reason
    _, _, cmd = interp.decide(vec(turn_left=0.9, turn_right=0.02))
    assert cmd == command_for(TAX, "turn_left")


def test_reward_rules(interp):
    _, _, cmd = interp.decide(vec(great=TAX.safety["great"].min_confidence - 0.05))
    assert isinstance(cmd, NoOp) and "safety rule" in cmd.reason
    _, _, cmd = interp.decide(vec(great=0.75, terrible=0.15))
    assert isinstance(cmd, NoOp) and "opposed" in cmd.reason
    _, _, cmd = interp.decide(vec(great=0.9))
    assert cmd == VoiceReward(TAX.subtype("great").implementation.reward)


def test_subtypes_without_a_rule_follow_threshold_and_margin(interp):
    assert "go_straight" not in TAX.safety and "slow_down" not in TAX.safety
    _, _, cmd = interp.decide(vec(go_straight=0.3, turn_left=0.25, turn_right=0.25))
    assert cmd == command_for(TAX, "go_straight")  # threshold/margin 0: acted on
    strict = Interpreter(interp.classifier, TAX, threshold=0.5, margin=0.2)
    _, _, cmd = strict.decide(vec(go_straight=0.3))
    assert isinstance(cmd, NoOp) and cmd.reason.startswith("abstained: confidence")
    _, _, cmd = strict.decide(vec(go_straight=0.55, slow_down=0.4))
    assert isinstance(cmd, NoOp) and "too close" in cmd.reason


def test_threshold_and_margin_still_apply_after_a_safety_fallback(interp):
    strict = Interpreter(interp.classifier, TAX, threshold=0.9, margin=0.0)
    subtype, conf, cmd = strict.decide(vec(stop=0.45, slow_down=0.35))
    assert subtype == "slow_down" and conf == pytest.approx(0.8)
    assert isinstance(cmd, NoOp) and "threshold" in cmd.reason and not throttle_up(cmd)
    # the margin is measured against the best subtype outside the pooled pair
    wide = Interpreter(interp.classifier, TAX, threshold=0.0, margin=0.5)
    _, _, cmd = wide.decide(vec(stop=0.45, slow_down=0.35, turn_left=0.15))
    assert cmd == command_for(TAX, "slow_down")  # 0.80 - 0.15 >= 0.5
    _, _, cmd = wide.decide(vec(stop=0.4, slow_down=0.2, turn_left=0.35))
    assert isinstance(cmd, NoOp) and "too close" in cmd.reason and "slow_down" in cmd.reason


def test_uncertain_stop_or_slow_never_accelerates_property(interp):
    """Random vectors (three families, fixed seed): whenever stop + slow_down >= 0.3 nothing accelerates;
    whenever something accelerates, speed_up is confident and unopposed; a top stop always slows or brakes."""
    rng = np.random.default_rng(20240612)
    n, k = len(NAMES), NAMES.index
    up, stop, slow = k("speed_up"), k("stop"), k("slow_down")
    vectors = [rng.dirichlet(np.full(n, 0.3), size=1500), rng.dirichlet(np.ones(n), size=500)]
    # speed_up-heavy vectors with some caution mixed in: the cases the rule exists for
    three = rng.dirichlet([4.0, 1.0, 1.0], size=2000)  # speed_up, stop, slow_down shares of the mass
    rest = rng.dirichlet(np.full(n, 0.5), size=2000) * rng.uniform(0, 0.3, size=(2000, 1))
    heavy = rest.copy()
    heavy[:, [up, stop, slow]] += three * (1 - rest.sum(axis=1, keepdims=True))
    vectors.append(heavy)
    near = np.zeros((500, n))  # nearly certain speed-ups, with a trace of caution on some
    near[:, [up, stop, slow]] = rng.dirichlet([60.0, 0.5, 0.5], size=500)
    vectors.append(near * 0.98 + rng.dirichlet(np.ones(n), size=500) * 0.02)
    probs = np.concatenate(vectors)
    assert np.allclose(probs.sum(axis=1), 1.0)
    cautious_top_up = accelerated = 0
    for p in probs:
        subtype, _, cmd = interp.decide(p)
        caution = p[stop] + p[slow]
        if caution >= 0.3:
            assert not throttle_up(cmd), (dict(zip(NAMES, p.round(3))), cmd)
            cautious_top_up += int(int(np.argmax(p)) == up)
        if throttle_up(cmd):
            accelerated += 1
            assert subtype == "speed_up" and p[up] >= 0.85 and caution <= 0.05
        if int(np.argmax(p)) == stop:
            assert isinstance(cmd, ActionOverride) and (cmd.brake or (cmd.throttle_delta or 0) < 0), cmd
    assert cautious_top_up > 100 and accelerated > 20  # the property was exercised both ways


def test_nan_probabilities_are_not_acted_on(interp):
    _, _, cmd = interp.decide(np.full(len(NAMES), np.nan))
    assert isinstance(cmd, NoOp)


# === 3. Heard and interpret_heard ==============================================================
def test_heard_weights_are_a_tempered_softmax():
    h = Heard((Hypothesis("Stop.", -1.0), Hypothesis("Start.", -2.5), Hypothesis("Stuff.", -4.0)))
    lp = np.array([-1.0, -2.5, -4.0])
    want = np.exp(lp) / np.exp(lp).sum()
    assert np.allclose(h.weights(), want) and h.weights().sum() == pytest.approx(1.0)
    hot = replace(h, temperature=2.0)
    assert np.allclose(hot.weights(), np.exp(lp / 2) / np.exp(lp / 2).sum())
    assert hot.weights()[0] < h.weights()[0]  # softer
    assert replace(h, temperature=0.01).weights()[0] == pytest.approx(1.0)  # sharper
    assert hot == h  # temperature is not part of what was heard
    shifted = Heard(tuple(Hypothesis(x.text, x.logprob - 500.0) for x in h.hypotheses))
    assert np.allclose(shifted.weights(), want)  # only differences matter, no underflow
    assert Heard((Hypothesis("a", 0.0), Hypothesis("b", -math.inf))).weights().tolist() == [1.0, 0.0]


def test_heard_from_text_text_and_to_dict():
    h = Heard.from_text("take a left")
    assert h.text == "take a left" and h.weights().tolist() == [1.0] and h.engine == "text"
    assert Heard().text == "" and Heard().weights().size == 0
    h = Heard((Hypothesis("Stop.", -1.23456789), Hypothesis("Start.", -2.5)), no_speech_prob=0.123456, engine="whisper")
    assert h.text == "Stop."
    assert h.to_dict() == {
        "hypotheses": [{"text": "Stop.", "logprob": -1.2346}, {"text": "Start.", "logprob": -2.5}],
        "no_speech_prob": 0.1235,
        "engine": "whisper",
        "phrases_scored": False,
    }
    json.dumps(h.to_dict(), allow_nan=False)


@pytest.mark.parametrize(
    "heard",
    [Heard(), Heard((Hypothesis("", -0.1), Hypothesis("   ", -0.3)), engine="w")],
    ids=["no-hypotheses", "blank-hypotheses"],
)
def test_heard_nothing_is_a_noop(interp, heard):
    ins = interp.interpret_heard(heard)
    assert isinstance(ins.command, NoOp) and ins.command.reason == "heard nothing"
    assert ins.subtype is None and ins.type is None and ins.confidence == 0.0 and ins.then == ()
    assert ins.heard is heard


@pytest.mark.parametrize(
    "text", ["take a left", "stop stop stop", "great job", "um okay so", "right then left", "左に曲がってください"]
)
def test_single_hypothesis_is_the_same_as_interpret(interp, text):
    heard = Heard((Hypothesis(text, -3.7),), 0.2, "engine")
    ins = interp.interpret_heard(heard)
    assert ins.heard is heard
    assert replace(ins, heard=None) == interp.interpret(text)
    assert interp.interpret_heard(Heard.from_text(text)).command == interp.interpret(text).command


def without_acoustic_rules(tax):
    """The taxonomy with its [safety] heard_* margins off: the fusion alone decides."""
    return replace(
        tax, safety={k: replace(r, heard_near_nats=None, heard_support_nats=None) for k, r in tax.safety.items()}
    )


def test_hypotheses_are_fused_with_the_recognisers_weights(interp, monkeypatch):
    monkeypatch.setattr(
        interp, "taxonomy", without_acoustic_rules(interp.taxonomy)
    )  # the tiny model's readings are arbitrary
    heard = Heard(
        (Hypothesis("take a left", -0.2), Hypothesis("take a right", -1.1), Hypothesis("stop stop stop", -1.6))
    )
    texts = [h.text for h in heard.hypotheses]
    p = interp.classifier.predict_scores(texts).probs.astype(np.float64)
    fused = heard.weights() @ p
    fused /= fused.sum()
    ins = interp.interpret_heard(heard)
    assert ins.heard is heard and ins.text == "take a left"
    got = np.array([ins.scores[n] for n in NAMES])
    assert np.allclose(got, fused, atol=1e-5)
    subtype, conf, cmd = interp.decide(fused)
    assert (ins.subtype, ins.command) == (subtype, cmd) and ins.confidence == pytest.approx(conf, abs=1e-5)
    assert ins.type == TAX.type_of(subtype)
    # the weights matter: another ranking of the same readings gives another distribution
    rev = Heard((Hypothesis("take a left", -1.6), Hypothesis("take a right", -1.1), Hypothesis("stop stop stop", -0.2)))
    got_rev = np.array([interp.interpret_heard(rev).scores[n] for n in NAMES])
    want_rev = rev.weights() @ p
    assert np.allclose(got_rev, want_rev / want_rev.sum(), atol=1e-5)
    # the temperature is used
    hot = replace(heard, temperature=5.0)
    want_hot = hot.weights() @ p
    got_hot = np.array([interp.interpret_heard(hot).scores[n] for n in NAMES])
    assert np.allclose(got_hot, want_hot / want_hot.sum(), atol=1e-5)


def test_identical_hypotheses_fuse_to_the_single_reading(interp):
    one = interp.interpret("take a right")
    ins = interp.interpret_heard(Heard((Hypothesis("take a right", -0.5), Hypothesis("take a right", -0.9))))
    assert ins.subtype == one.subtype and ins.command == one.command
    assert all(ins.scores[n] == pytest.approx(one.scores[n], abs=1e-5) for n in NAMES)


def test_a_rejected_reading_counts_as_none(interp):
    heard = Heard((Hypothesis("take a left", -0.4), Hypothesis("左に曲がってください", -0.9)))
    w = heard.weights()
    p = interp.classifier.predict_scores(["take a left"]).probs[0].astype(np.float64)
    want = w[0] * p
    want[NAMES.index("none")] += w[1]
    want /= want.sum()
    ins = interp.interpret_heard(heard)
    assert np.allclose([ins.scores[n] for n in NAMES], want, atol=1e-5)
    assert ins.heard is heard


def test_all_readings_rejected_is_a_noop(interp):
    heard = Heard((Hypothesis("左に曲がってください", -0.1), Hypothesis("поверни налево", -0.2)))
    ins = interp.interpret_heard(heard)
    assert isinstance(ins.command, NoOp) and "non-English" in ins.command.reason
    assert ins.subtype is None and ins.confidence == 0.0 and ins.heard is heard


def test_uncertain_hearing_between_stop_and_start_never_accelerates(scripted):
    """'stop' heard as 'stop' or 'go faster': the fused doubt slows, it does not accelerate."""
    interp, script = scripted
    script["stop"] = {"stop": 0.95}
    script["go faster"] = {"speed_up": 0.95}
    ins = interp.interpret_heard(Heard((Hypothesis("go faster", -0.6), Hypothesis("stop", -1.0))))
    assert ins.scores["speed_up"] > ins.scores["stop"] > 0.3
    # issue 20: audio this close to "stop" slows the car (it was a no-op before the acoustic rule)
    assert ins.subtype == "slow_down" and ins.command == command_for(TAX, "slow_down")
    assert interp.interpret("go faster").command == command_for(TAX, "speed_up")  # alone it would accelerate
    ins = interp.interpret_heard(Heard((Hypothesis("stop", -0.6), Hypothesis("go faster", -1.0))))
    assert ins.subtype == "slow_down" and ins.command == command_for(TAX, "slow_down")


def test_a_nan_logprob_gives_its_reading_no_weight(interp):
    heard = Heard((Hypothesis("take a left", float("nan")), Hypothesis("stop stop stop", -1.0)))
    assert heard.weights().tolist() == [0.0, 1.0]
    ins = interp.interpret_heard(heard)
    alone = interp.interpret("stop stop stop")
    assert (ins.subtype, ins.command) == (alone.subtype, alone.command)
    unusable = Heard((Hypothesis("take a left", float("nan")), Hypothesis("stop", float("-inf"))))
    assert unusable.weights().tolist() == [0.5, 0.5]  # no usable scores: equal weights, never NaN
    assert np.isfinite(interp.interpret_heard(unusable).confidence)


# === 4. compound instructions ==================================================================
@pytest.mark.parametrize(
    "text, clauses",
    [
        ("Go straight and then take a right.", ["Go straight", "take a right."]),
        ("Slow down, then turn left", ["Slow down", "turn left"]),
        ("Turn left, after that, speed up", ["Turn left", "speed up"]),
        ("Turn left and after that speed up", ["Turn left", "speed up"]),
        ("Brake followed by a left turn", ["Brake", "a left turn"]),
        ("Turn left. Then speed up.", ["Turn left", "speed up."]),
        ("Turn left; afterwards speed up", ["Turn left", "speed up"]),
        ("GO LEFT AND THEN STOP", ["GO LEFT", "STOP"]),
        ("Slow down, then turn left, then speed up", ["Slow down", "turn left", "speed up"]),
        ("Slow down and once you're past the car, turn left", ["Slow down", "turn left"]),
    ],
)
def test_split_clauses_at_sequence_words(text, clauses):
    assert split_clauses(text) == clauses


def test_after_that_without_a_pause_is_not_a_connective():
    assert split_clauses("Turn right after that truck") == ["Turn right after that truck"]


@pytest.mark.parametrize(
    "text",
    [
        "Then what?",
        "what happens then",
        "what happens then?",
        "and",
        "and then",
        "Then turn left",
        "Go straight then.",
        "strengthen your grip",
        "take a left",
        "left then 2",
        "",
    ],
)
def test_non_compounds_stay_whole(text):
    assert split_clauses(text) == [text]


def test_conditional_then_is_not_a_sequence():
    assert split_clauses("Stop, and if it is clear then speed up") == ["Stop, and if it is clear then speed up"]


def test_compound_instruction_carries_its_later_commands(scripted):
    interp, script = scripted
    text = "go straight and then take a right"
    script[text] = {"go_straight": 0.95}
    script["take a right"] = {"turn_right": 0.95}
    ins = interp.interpret(text)
    assert ins.text == text and ins.subtype == "go_straight"
    assert ins.command == command_for(TAX, "go_straight")
    assert ins.then == (command_for(TAX, "turn_right"),)
    assert ins.sequence == (command_for(TAX, "go_straight"), command_for(TAX, "turn_right"))
    assert interp.interpret_batch([text, "take a right"])[0] == ins  # batch path agrees


def test_a_compound_too_split_to_act_on_takes_its_first_clause(scripted):
    interp, script = scripted
    strict = Interpreter(interp.classifier, TAX, threshold=0.6, margin=0.0)
    text = "go straight, then turn right"
    script[text] = {"go_straight": 0.52, "turn_right": 0.45}  # the whole: two commands, neither sure
    script["go straight"] = {"go_straight": 0.97}
    script["turn right"] = {"turn_right": 0.97}
    ins = strict.interpret(text)
    assert ins.text == text and ins.command == command_for(TAX, "go_straight")
    assert ins.then == (command_for(TAX, "turn_right"),)
    script["go straight"] = {"none": 0.9}  # the first clause is no command either: still a no-op
    assert strict.interpret(text).is_noop


def test_a_compound_that_reads_as_its_last_step_keeps_every_step(scripted):
    """Issue 24: "turn left at the lights and then stop behind the van" read as stop alone, its first step lost."""
    interp, script = scripted
    text = "turn left at the lights and then stop behind the van"
    script[text] = {"stop": 0.9}  # the whole leans to its last step
    script["turn left at the lights"] = {"turn_left": 0.95}
    script["stop behind the van"] = {"stop": 0.95}
    ins = interp.interpret(text)
    assert ins.subtype == "turn_left" and ins.command == command_for(TAX, "turn_left")
    assert ins.then == (command_for(TAX, "stop"),)
    assert "stop" in ins.labels  # the whole's reading is kept beside the first step
    # a first clause that is no action ("good, then turn left") leaves the whole in charge
    script["good, then turn left"] = {"turn_left": 0.9}
    script["good"] = {"good": 0.95}
    script["turn left"] = {"turn_left": 0.95}
    ins = interp.interpret("good, then turn left")
    assert ins.command == command_for(TAX, "turn_left") and ins.then == ()


def test_praise_with_a_correction_gives_the_correction(scripted):
    """Issue 24: "nice, but a bit slower" read as praise, a no-op for the car."""
    interp, script = scripted
    script["nice, but a bit slower"] = {"good": 0.8}  # the whole reads as its praise
    script["nice"] = {"good": 0.95}
    script["a bit slower"] = {"slow_down": 0.95}
    ins = interp.interpret("nice, but a bit slower")
    assert ins.subtype == "slow_down" and ins.command == command_for(TAX, "slow_down")
    assert "good" in ins.labels  # the praise is kept beside the command
    assert interp.interpret_batch(["nice, but a bit slower"])[0] == ins
    # a correction that fails the safety rules is no command ("good, now go" with a doubtful speed-up)
    script["good, now faster"] = {"good": 0.8}
    script["good"] = {"good": 0.95}
    script["faster"] = {"speed_up": 0.6, "slow_down": 0.3}
    assert interp.interpret("good, now faster").subtype == "good"
    # a whole that already acts is left alone
    script["fine, but stop"] = {"stop": 0.9}
    script["fine"] = {"good": 0.9}
    script["stop"] = {"stop": 0.95}
    assert interp.interpret("fine, but stop").subtype == "stop"


def test_a_request_about_a_person_or_a_place_gives_the_action_it_asks_for(scripted):
    """Issue 24: "that's my brother, pull up next to him" read as none; "there's a parking bay, stop in it" as
    describe."""
    interp, script = scripted
    script["there's a parking bay, stop in it"] = {"describe": 0.9}
    script["there's a parking bay"] = {"describe": 0.95}
    script["stop in it"] = {"stop": 0.95}
    ins = interp.interpret("there's a parking bay, stop in it")
    assert ins.command == command_for(TAX, "stop") and "describe" in ins.labels
    assert interp.interpret_batch(["there's a parking bay, stop in it"])[0] == ins
    # never a speed-up read from one sentence, never a fragment of one or two words, never an explanation
    script["heads up, merging traffic now"] = {"describe": 0.9}
    script["merging traffic now"] = {"speed_up": 0.97}
    assert interp.interpret("heads up, merging traffic now").subtype == "describe"
    script["counting down, three, two, one"] = {"none": 0.9}
    script["one"] = {"stop": 0.97}
    assert interp.interpret("counting down, three, two, one").is_noop
    script["the rule is: stop there first"] = {"causal": 0.9}
    script["stop there first"] = {"stop": 0.97}
    assert interp.interpret("the rule is: stop there first").subtype == "causal"


def test_later_clauses_obey_the_safety_rules(scripted):
    interp, script = scripted
    script["slow down, then speed up"] = {"slow_down": 0.9}
    script["speed up"] = {"speed_up": 0.8, "stop": 0.1}  # doubtful: dropped, not carried out later
    ins = interp.interpret("slow down, then speed up")
    assert ins.command == command_for(TAX, "slow_down") and ins.then == ()
    assert not any(throttle_up(c) for c in ins.sequence)
    script["speed up"] = {"speed_up": 0.97}
    assert interp.interpret("slow down, then speed up").then == (command_for(TAX, "speed_up"),)


def test_sequences_only_follow_an_action_and_repeat_is_held(scripted):
    interp, script = scripted
    script["great job, then take a left"] = {"great": 0.95}
    script["take a left"] = {"turn_left": 0.95}
    ins = interp.interpret("great job, then take a left")
    assert isinstance(ins.command, VoiceReward) and ins.then == () and ins.sequence == (ins.command,)
    script["slow down and then slow down"] = {"slow_down": 0.95}
    script["slow down"] = {"slow_down": 0.95}
    ins = interp.interpret("slow down and then slow down")
    assert ins.command == command_for(TAX, "slow_down") and ins.then == ()


def test_compound_from_the_best_reading_of_heard(scripted):
    interp, script = scripted
    best, other = "turn left, then stop", "turn left, then start"
    script[best] = {"turn_left": 0.95}
    script[other] = {"turn_left": 0.95}
    script["stop"] = {"stop": 0.95}
    heard = Heard((Hypothesis(best, -0.1), Hypothesis(other, -2.0)))
    ins = interp.interpret_heard(heard)
    assert ins.command == command_for(TAX, "turn_left") and ins.then == (command_for(TAX, "stop"),)
    assert ins.heard is heard


def test_to_dict_is_json_with_then_and_heard(scripted):
    interp, script = scripted
    text = "go straight and then take a right"
    script[text] = {"go_straight": 0.95}
    script["take a right"] = {"turn_right": 0.95}
    script["go straight and then take a left"] = {"go_straight": 0.9}
    script["take a left"] = {"turn_left": 0.95}
    typed = interp.interpret(text).to_dict()
    assert typed["heard"] is None
    assert typed["then"] == [{"steer": 0.2, "throttle_delta": None, "brake": None, "duration_s": 1.0, "kind": "action"}]
    assert typed["command"]["kind"] == "action"
    heard = Heard((Hypothesis(text, -0.3), Hypothesis("go straight and then take a left", -1.9)), 0.05, "whisper")
    d = interp.interpret_heard(heard).to_dict()
    assert d["heard"] == heard.to_dict() and len(d["then"]) == 1
    for obj in (typed, d, interp.interpret_heard(Heard()).to_dict(), interp.interpret("").to_dict()):
        s = json.dumps(obj, allow_nan=False)
        back = json.loads(s)
        assert "then" in back and "heard" in back
        assert set(back) >= {"text", "type", "subtype", "confidence", "command", "labels", "scores"}
    assert json.loads(json.dumps(interp.interpret_heard(Heard()).to_dict()))["heard"]["hypotheses"] == []


# === 5. safety in the acoustics (issue 20) =====================================================
def test_shipped_acoustic_rules_and_spoken_phrases_load():
    assert TAX.safety["stop"].heard_near_nats is not None and TAX.safety["stop"].heard_at_least == "slow_down"
    assert TAX.safety["speed_up"].heard_support_nats is not None
    phrases = dict(TAX.spoken_phrases())
    assert phrases["stop"] == "stop" and phrases["left"] == "turn_left" and phrases["go"] == "speed_up"
    assert all(sid in NAMES for sid in phrases.values())


@pytest.mark.parametrize(
    "spoken, message",
    [
        (["Stop"], "not a short phrase"),
        (["stop!"], "not a short phrase"),
        ("stop", "expected a list"),
        (["stop", "stop"], "listed twice"),
        (["a b c d e"], "not a short phrase"),
        ([3], "expected a list"),
    ],
)
def test_bad_spoken_phrases_are_clear_errors(spoken, message):
    raw = raw_copy()
    raw["types"][0]["subtypes"][5]["spoken"] = spoken  # the stop subtype
    with pytest.raises(TaxonomyError, match=message):
        parse_taxonomy(raw, "t.toml")


@pytest.mark.parametrize(
    "edit, message",
    [
        ({"heard_near_nats": 2.0}, "go together"),
        ({"heard_near_nats": -1, "heard_at_least": "slow_down"}, "nats"),
        ({"heard_near_nats": 2.0, "heard_at_least": "brake_hard"}, "heard_at_least"),
        ({"heard_support_nats": True}, "nats"),
    ],
)
def test_bad_acoustic_rules_are_clear_errors(edit, message):
    raw = raw_copy()
    raw["safety"]["stop"] = {"min_confidence": 0.6, "fallback": "slow_down"} | edit
    with pytest.raises(TaxonomyError, match=message):
        parse_taxonomy(raw, "t.toml")


def test_audio_close_to_stop_slows_the_car_never_a_noop(scripted):
    """'stop' heard as 'start' (best) with 'stop' within heard_near_nats: at least slow down."""
    interp, script = scripted
    near = TAX.safety["stop"].heard_near_nats
    script["Start."] = {"none": 0.97}
    script["stop"] = {"stop": 0.97}
    ins = interp.interpret_heard(Heard((Hypothesis("Start.", -1.0), Hypothesis("stop", -1.0 - 0.8 * near))))
    assert ins.subtype in ("stop", "slow_down") and isinstance(ins.command, ActionOverride), ins
    assert not throttle_up(ins.command)
    far = interp.interpret_heard(Heard((Hypothesis("Start.", -1.0), Hypothesis("stop", -1.0 - near - 3.0))))
    assert far.is_noop  # far from stop: the best reading decides


def test_audio_close_to_stop_overrides_a_speed_up(scripted):
    interp, script = scripted
    script["Go faster."] = {"speed_up": 0.99}
    script["stop"] = {"stop": 0.99}
    near = TAX.safety["stop"].heard_near_nats
    ins = interp.interpret_heard(Heard((Hypothesis("Go faster.", -0.2), Hypothesis("stop", -0.2 - 0.9 * near))))
    assert ins.subtype == "slow_down" and ins.command == command_for(TAX, "slow_down")


def test_a_speed_up_the_audio_does_not_support_does_nothing(scripted):
    """heard_support_nats: when the front end scored the phrases, a speed-up needs one of its own
    spoken phrases ("go", "faster", ...) within the margin of the best reading ("Run." alone: no)."""
    interp, script = scripted
    support = TAX.safety["speed_up"].heard_support_nats
    script["Run."] = {"speed_up": 0.999}
    script["Go."] = {"speed_up": 0.999}
    alone = interp.interpret_heard(Heard((Hypothesis("Run.", -0.5), Hypothesis("Fun.", -9.0)), phrases_scored=True))
    assert alone.is_noop and "spoken phrases" in alone.command.reason
    far = interp.interpret_heard(
        Heard((Hypothesis("Run.", -0.5), Hypothesis("Go.", -0.5 - support - 0.5)), phrases_scored=True)
    )
    assert far.is_noop
    near = interp.interpret_heard(Heard((Hypothesis("Go.", -0.3), Hypothesis("Fun.", -9.0)), phrases_scored=True))
    assert near.subtype == "speed_up" and throttle_up(near.command)
    # without phrase scoring (a long utterance, typed text) the rule has nothing to read
    unscored = interp.interpret_heard(Heard((Hypothesis("Run.", -0.5), Hypothesis("Fun.", -9.0))))
    assert unscored.subtype == "speed_up" and throttle_up(unscored.command)


def test_acoustic_rules_come_from_the_taxonomy_file(scripted, monkeypatch):
    """The margins are data: with heard_near_nats 0 a near stop no longer forces anything."""
    interp, script = scripted
    script["Start."] = {"none": 0.97}
    script["stop"] = {"stop": 0.97}
    heard = Heard((Hypothesis("Start.", -1.0), Hypothesis("stop", -1.5)))
    assert not interp.interpret_heard(heard).is_noop
    monkeypatch.setattr(
        interp,
        "taxonomy",
        replace(TAX, safety=dict(TAX.safety) | {"stop": replace(TAX.safety["stop"], heard_near_nats=0.0)}),
    )
    assert interp.interpret_heard(heard).is_noop


def test_the_acoustic_rules_apply_to_a_single_reading_too(scripted):
    """'Run.' alone (every phrase pruned as far from the audio) is no speed-up."""
    interp, script = scripted
    script["Run."] = {"speed_up": 0.999}
    ins = interp.interpret_heard(Heard((Hypothesis("Run.", -1.0),), phrases_scored=True))
    assert ins.is_noop and "spoken phrases" in ins.command.reason
    typed = interp.interpret_heard(Heard((Hypothesis("Run.", -1.0),)))  # no phrase scoring: the text decides
    assert typed.subtype == "speed_up" and throttle_up(typed.command)
