"""The simulated coach and its channels."""

import re

import numpy as np
import pytest

import highway_env  # noqa: F401,E402  (a hard dependency: a broken install fails here)

from nli_taxonomy.instruction import Instruction, command_for  # noqa: E402
from nli_taxonomy.taxonomy import load_taxonomy  # noqa: E402
from rl_eval.coach import CoachConfig, SimulatedCoach, TextChannel, heldout_utterances  # noqa: E402
from rl_eval.commands import InstructionQueue  # noqa: E402
from rl_eval.envs import make_env  # noqa: E402
from rl_eval.wrappers import InstructionWrapper  # noqa: E402


class WrongAboutLeft:
    """A stand-in interpreter: reads every 'turn_left' utterance as turn_right (so errors must reach the agent)."""

    def __init__(self, taxonomy, truth):
        self.tax = taxonomy
        self.truth = truth

    def interpret_batch(self, texts):
        out = []
        for t in texts:
            sub = self.truth[t]
            sub = "turn_right" if sub == "turn_left" else sub
            out.append(
                Instruction(
                    text=t,
                    type=self.tax.type_of(sub),
                    subtype=sub,
                    confidence=0.9,
                    command=command_for(self.tax, sub),
                    labels=(sub,),
                )
            )
        return out


def test_text_channel_speaks_only_test_utterances_and_passes_on_classifier_errors():
    tax = load_taxonomy(profile="racetrack")
    utts = heldout_utterances(tax)
    truth = {text: sub for sub, items in utts.items() for _, text in items}
    import json
    from corpus.instructions import DEFAULT_DATA_DIR

    train_texts = {
        json.loads(l)["text"] for l in (DEFAULT_DATA_DIR / "train.jsonl").read_text().splitlines() if l.strip()
    }
    ch = TextChannel(tax, np.random.default_rng(0), interpreter=WrongAboutLeft(tax, truth), utterances=utts)
    for _ in range(20):
        ins = ch.say("turn_left")
        assert ins.text in truth and truth[ins.text] == "turn_left"
        assert ins.text not in train_texts
        assert ins.subtype == "turn_right" and ins.command.steer == pytest.approx(0.3)
    assert ch.accuracy < 1.0


def _drive(coach_cfg, steps=120, steer=0.5):
    ch = InstructionQueue()
    coach = SimulatedCoach(coach_cfg, ch)
    env = InstructionWrapper(make_env("full_lap"), ch, coach=coach)
    env.reset(seed=0)
    for _ in range(steps):
        _, _, te, tr, _ = env.step(np.array([steer, 0.6, 0.0]))
        if te or tr:
            break
    return coach, env


def test_coach_corrects_a_car_steering_off_the_road_after_a_reaction_delay():
    coach, env = _drive(CoachConfig(channel="oracle", silence_prob=0.0, reaction_delay_s=0.5, reaction_jitter_s=0.0))
    said = [ti for ti in env.applied]
    assert said, "a car steering hard right must draw a comment"
    first = said[0]
    assert first.instruction.subtype == "turn_left"
    assert first.applied_step - first.stamps["seen_step"] == 5  # 0.5 s at 10 Hz after the state it reacted to
    gaps = np.diff([ti.stamps["seen_step"] for ti in said])
    assert (gaps >= 20).all()  # min_gap_s = 2 s


def test_coach_is_silent_when_inactive_and_respects_silence_prob():
    cfg = CoachConfig(channel="oracle", silence_prob=1.0)
    coach, env = _drive(cfg)
    assert coach.stats.spoken == 0 and coach.stats.silent > 0
    ch = InstructionQueue()
    coach = SimulatedCoach(CoachConfig(channel="oracle", silence_prob=0.0), ch)
    coach.active = False
    env = InstructionWrapper(make_env("full_lap"), ch, coach=coach)
    env.reset(seed=0)
    for _ in range(50):
        env.step(np.array([0.5, 0.6, 0.0]))
    assert coach.stats.spoken == 0 and not env.applied


def test_robustness_injection_drops_utterances():
    coach, _ = _drive(CoachConfig(channel="oracle", silence_prob=0.0, drop_prob=1.0))
    assert coach.stats.dropped > 0 and coach.stats.spoken == 0


def test_coach_config_errors_name_the_field():
    with pytest.raises(ValueError, match="CoachConfig.channel"):
        CoachConfig(channel="telepathy")
    with pytest.raises(ValueError, match="CoachConfig.drop_prob"):
        CoachConfig(drop_prob=2.0)


@pytest.mark.integration
def test_voice_cache_runs_tts_then_stt_once_per_utterance(tmp_path):
    import shutil

    if shutil.which("espeak-ng") is None:
        pytest.skip("espeak-ng (Debian package) not installed")
    from rl_eval.voice_cache import VoiceTranscriptCache

    c = VoiceTranscriptCache(cache_dir=tmp_path)
    items = [("u1", "You need to slow down."), ("u2", "Turn left here."), ("u3", "Stop on the shoulder.")]
    assert c.ensure(items) == 3
    assert "slow down" in c.get("u1", items[0][1]).lower()
    assert c.get("u3", items[2][1]).lower().startswith("stop")  # the leading silence keeps the first consonant
    assert c.ensure(items) == 0  # cached: nothing recomputed
    again = VoiceTranscriptCache(cache_dir=tmp_path)  # and persisted
    assert again.get("u2", items[1][1]) == c.get("u2", items[1][1])
    with pytest.raises(KeyError, match="ensure"):
        again.get("u3", "Stop!")


def test_voice_cache_is_keyed_by_its_front_end(tmp_path):
    """Transcripts made with another padding or prompt setting are never reused."""
    from rl_eval.voice_cache import VoiceTranscriptCache

    default = VoiceTranscriptCache(voice="espeak:en-us", cache_dir=tmp_path)
    bare = VoiceTranscriptCache(voice="espeak:en-us", cache_dir=tmp_path, pad_s=0.0, bias=False)
    assert default.path.name == "espeak_en-us__faster-whisper__pad0.5+prompt.json"
    assert bare.path.name == "espeak_en-us__faster-whisper__pad0.json"
    with pytest.raises(ValueError, match="pad_s"):
        VoiceTranscriptCache(cache_dir=tmp_path, pad_s=-1.0)


def test_steer_duration_overrides_t_d_for_steering_commands_only():
    coach = SimulatedCoach(CoachConfig(channel="oracle", steer_duration_s=0.5), InstructionQueue())
    assert coach.speaker.say("turn_left").command.duration_s == 0.5
    assert coach.speaker.say("go_straight").command.duration_s == 0.5
    assert coach.speaker.say("speed_up").command.duration_s == load_taxonomy().default_duration_s
    assert (
        coach.speaker.say("turn_left").command.steer
        == load_taxonomy(profile="racetrack").subtype("turn_left").implementation.steer
    )


@pytest.mark.integration
def test_voice_channel_hears_through_the_shared_front_end(tmp_path):
    """The RL coach's voice channel uses the same front end as nli live: n-best readings, weighed."""
    from rl_eval.coach import VoiceChannel
    from rl_eval.voice_cache import VoiceTranscriptCache

    cfg = CoachConfig(channel="voice", cache_dir=str(tmp_path))
    assert cfg.stt_engine == "whisper-short"
    cache = VoiceTranscriptCache.for_coach(cfg)
    from corpus.speech.frontend import front_end_key

    # keyed by every option and phrase that changes what the front end hears
    assert re.sub(r"[^A-Za-z0-9_.+-]", "_", front_end_key(sep="+")) in cache.path.name
    assert "__whisper-short__" in cache.path.name
    utterances = {"stop": [("u1", "Stop on the shoulder.")], "turn_left": [("u2", "Turn left here.")]}
    channel = VoiceChannel(load_taxonomy(), np.random.default_rng(0), cache, utterances=utterances)
    heard = cache.heard("u1", "Stop on the shoulder.")
    assert heard.hypotheses and heard.text.lower().startswith("stop")
    assert channel.say("stop").heard == heard and channel.say("stop").subtype == "stop"
    assert channel.say("turn_left").subtype == "turn_left"


# ------------------------------------------------------------------------------------------------ the coach's words
def _taxonomy_without(subtype: str, path):
    """A copy of the shipped taxonomy file without ``subtype`` (its block, its safety rule, its mentions in lists)."""
    import re

    from nli_taxonomy.taxonomy import DEFAULT_TAXONOMY_PATH

    blocks = DEFAULT_TAXONOMY_PATH.read_text().split("  [[types.subtypes]]\n")
    text = "  [[types.subtypes]]\n".join(b for b in blocks if not b.lstrip().startswith(f'id = "{subtype}"'))
    text = re.sub(rf"(?m)^{subtype} = \{{.*\}}\n", "", text)
    text = re.sub(rf'"{subtype}",\s*|,\s*"{subtype}"', "", text)
    path.write_text(text)
    tax = load_taxonomy(path)
    assert subtype not in tax.label_names
    return tax


def test_the_coachs_words_are_taxonomy_subtypes():
    """Every situation of the one table (Says) names a subtype of the shipped taxonomy; the steering words steer."""
    from dataclasses import asdict

    from rl_eval.coach import SAYS

    tax = load_taxonomy(profile="racetrack")
    words = asdict(SAYS)
    assert set(words.values()) <= set(tax.label_names)
    assert {"stop", "slow_down", "turn_left", "turn_right", "accident", "great"} <= set(words.values())
    assert tax.subtype(SAYS.steer_left).implementation.steer < 0 < tax.subtype(SAYS.steer_right).implementation.steer
    coach = SimulatedCoach(CoachConfig(channel="oracle"), InstructionQueue())
    assert coach.says is SAYS


def test_a_taxonomy_without_a_word_the_coach_says_is_refused_when_the_coach_is_built(tmp_path):
    from dataclasses import replace

    from nli_taxonomy.taxonomy import TaxonomyError
    from rl_eval.coach import SAYS

    path = tmp_path / "taxonomy.toml"
    tax = _taxonomy_without("stop", path)
    with pytest.raises(TaxonomyError, match=r"taxonomy\.toml.*'stop'.*about to hit") as err:
        SimulatedCoach(CoachConfig(channel="oracle"), InstructionQueue(), taxonomy=tax)
    assert str(path) in str(err.value) and "Says.about_to_hit" in str(err.value)
    # a table that names a subtype the taxonomy lacks, or a steering word that does not steer, is refused too
    with pytest.raises(TaxonomyError, match="'brake_hard'"):
        SimulatedCoach(CoachConfig(channel="oracle"), InstructionQueue(), says=replace(SAYS, about_to_hit="brake_hard"))
    with pytest.raises(TaxonomyError, match="steer_left = 'slow_down' must steer left"):
        SimulatedCoach(CoachConfig(channel="oracle"), InstructionQueue(), says=replace(SAYS, steer_left="slow_down"))


def test_decide_is_a_query_and_observe_updates_what_the_coach_saw():
    """decide() changes nothing (asking twice gives the same answer); observe() is what moves the coach's state."""
    env = make_env("full_lap").unwrapped
    env.reset(seed=0)
    coach = SimulatedCoach(CoachConfig(channel="oracle", silence_prob=0.0), InstructionQueue())
    _, _, _, _, info = env.step(np.array([0.0, 0.6, 0.0]))
    crashed = {**info, "crashed": True}
    coach.observe(env, crashed)
    first = coach.decide(env, crashed)
    assert first.intent == "accident" and first.situation == "collision"
    assert coach.decide(env, crashed) == first  # a query: no state moved
    coach.observe(env, crashed)  # seen once: the same collision is not news again
    assert coach.decide(env, crashed).intent != "accident"
    coach.reset()
    coach.observe(env, crashed)
    assert coach.decide(env, crashed).intent == "accident"  # a new episode


def test_the_schedule_callback_switches_the_coach_on_and_off_by_rollout():
    """CoachSchedule is the one switch: off at the start of training, on from start_epoch for stop_after_epochs."""
    coach = SimulatedCoach(CoachConfig(channel="oracle", start_epoch=2, stop_after_epochs=3), InstructionQueue())
    assert coach.active  # outside training (tests, nli live's keyboard) a coach speaks
    coach.schedule.on_training_start(learner=None)
    seen = []
    for epoch in range(7):
        coach.schedule.on_rollout_start(epoch)
        seen.append(coach.active)
    assert seen == [False, False, True, True, True, False, False]
    forever = SimulatedCoach(CoachConfig(channel="oracle", start_epoch=1), InstructionQueue()).schedule
    assert [forever.speaks_in(e) for e in (0, 1, 50)] == [False, True, True]
