"""The simulated coach: watches the true state, decides what a driving coach would say, and says it.

What it watches (from the env): lane offset, heading error, speed, yaw rate, the road's bend ahead,
the gap to a lead vehicle, collisions. What it decides is an *intent*, a taxonomy subtype id: the
situations it recognises and the subtype it says in each are one table, :class:`Says` (below),
checked against the taxonomy when the coach is built. A step is two calls: :meth:`SimulatedCoach.observe`
updates its state from the env, :meth:`SimulatedCoach.decide` says what it would say now and changes
nothing. Like a person it reacts late (``reaction_delay_s``), cannot talk non-stop (``min_gap_s``) and
sometimes says nothing (``silence_prob``). With ``pass_lane_change`` it also suggests lane changes to
pass a slower car (``Says.steer_left`` / ``steer_right`` toward a clear lane beside,
:mod:`rl_eval.envs.traffic`), with the same subtypes: the classifier needs nothing new.

How the intent reaches the agent is the *channel* (:class:`CoachChannel`):

* ``oracle``: the intent's own command (``command_for``), no language in between;
* ``text``: an utterance of that subtype from the corpus's held-out TEST split, interpreted by the
  plug-in classifier (``Interpreter.from_pretrained()``) -- its mistakes reach the agent;
* ``voice``: that utterance through TTS -> STT -> the classifier (transcripts cached per
  utterance and voice, so training stays fast).

The coach talks only while ``active``, which one training callback sets, its :class:`CoachSchedule`
(``coach.schedule``: on at ``start_epoch``, the paper's 15, off after ``stop_after_epochs``). Everything
it says goes to a :class:`~rl_eval.commands.InstructionQueue` at the simulated moment it would arrive.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from nli_taxonomy.config_base import ConfigBase
from nli_taxonomy.instruction import Instruction
from nli_taxonomy.taxonomy import Taxonomy, TaxonomyError, load_taxonomy
from rl_eval.algos.callbacks import Callback
from rl_eval.coach_step import reward_features
from rl_eval import commands
from rl_eval.commands import InstructionQueue, TimedInstruction
from rl_eval.voice_cache import STT_ENGINES

log = logging.getLogger("rl_eval")

CHANNELS = ("oracle", "text", "voice")
"""how the coach's words reach the agent: the intent's command exactly, the classifier on the text, or TTS -> STT -> classifier"""
VOICE_STT_ENGINES = tuple(e for e in STT_ENGINES if e != "vosk")
"""the coach's voice channel hears English: every engine but Vosk (no English Vosk model ships)"""


# ------------------------------------------------------------------------------------------------
# What the coach says in each situation: the one table of its words
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Says:
    """The subtype the coach says in each situation it recognises (:meth:`SimulatedCoach.decide`).

    Every value is a subtype id of the taxonomy; :meth:`check` refuses one the taxonomy lacks when the coach
    is built, so a renamed or removed label fails there, naming the file, not mid-training.
    """

    collision: str = "accident"
    """the car hit something"""
    near_miss: str = "bad"
    """anticipate: a gap under near_miss_m reopened without a collision (a reproach)"""
    about_to_hit: str = "stop"
    """the car ahead is about to be hit (under ttc_stop_s; gap: closer than 6 m)"""
    closing_in: str = "slow_down"
    """closing on the car ahead (under ttc_slow_s; gap: closer than 12 m above s_min)"""
    steer_left: str = "turn_left"
    """the car will leave its lane on the right within lookahead_s; or the lane to pass in is on the left"""
    steer_right: str = "turn_right"
    """the mirror image"""
    weaving: str = "go_straight"
    """on a straight, the yaw rate swings (std over 0.15 rad/s in the last second)"""
    too_slow: str = "speed_up"
    """under half of s_min with the road ahead free"""
    too_fast: str = "slow_down"
    """near s_max, or above the target speed in a bend"""
    far_off_line: str = "terrible"
    """judging the stretch: more than 2 m off the lane centre"""
    off_line: str = "bad"
    """judging the stretch: more than 1.6 m off the centre, or 15 degrees off the lane's heading"""
    safe_gap: str = "good"
    """judging the stretch (anticipate): a safe gap kept behind a car, at speed"""
    drove_well: str = "great"
    """judging the stretch: every reward factor over 0.8"""
    drove_ok: str = "good"
    """judging the stretch: every reward factor over 0.5"""

    def check(self, taxonomy: Taxonomy) -> None:
        """Every situation's subtype exists in ``taxonomy``; the steering ones steer (left < 0 < right)."""
        known = set(taxonomy.label_names)
        for situation, sub in asdict(self).items():
            if sub not in known:
                raise TaxonomyError(
                    f"{taxonomy.source}: the simulated coach says {sub!r} when {situation.replace('_', ' ')} "
                    f"(rl_eval.coach.Says.{situation}), but the taxonomy has no subtype {sub!r}; "
                    f"known: {', '.join(taxonomy.label_names)}"
                )
        for situation, sign in (("steer_left", -1.0), ("steer_right", 1.0)):
            sub = getattr(self, situation)
            steer = taxonomy.subtype(sub).implementation.steer
            if steer is None or steer * sign <= 0:
                raise TaxonomyError(
                    f"{taxonomy.source}: Says.{situation} = {sub!r} must steer "
                    f"{'left (steer < 0)' if sign < 0 else 'right (steer > 0)'}, its steer is {steer}"
                )


SAYS = Says()
"""the coach's words (:class:`Says`'s defaults: the taxonomy's Table 1 subtypes)"""


@dataclass
class CoachConfig(ConfigBase):
    """How the simulated coach behaves."""

    channel: str = "text"
    """oracle | text | voice"""
    start_epoch: int = 15
    """first training epoch (rollout) the coach speaks in (the paper: 15)"""
    stop_after_epochs: int | None = None
    """stop coaching this many epochs after start (None = coach until the end)"""
    reaction_delay_s: float = 0.4
    """mean human reaction time between seeing a situation and the words arriving"""
    reaction_jitter_s: float = 0.15
    """standard deviation of the reaction time"""
    min_gap_s: float = 2.0
    """shortest time between two utterances (rate of speech)"""
    silence_prob: float = 0.15
    """chance the coach lets a situation pass without a word"""
    praise_every_s: float = 3.0
    """how often a good stretch of driving earns a reward utterance"""
    lateral_tol_m: float = 1.0
    """predicted lane offset beyond which a steering correction is warranted"""
    lookahead_s: float = 1.5
    """the coach predicts the car's lane offset this far ahead (at its current yaw rate) and corrects early"""
    kinds: str = "all"
    """which intents the coach voices: all | actions | rewards"""
    traffic: str = "gap"
    """how the coach speaks about other cars: ``gap`` (slow down under 12 m, stop under 6 m) or ``anticipate``
    (as a driving instructor: by time to collision, gap / closing speed: stop under ttc_stop_s, slow down under
    ttc_slow_s; a reproach after a near miss; praise for a safe gap kept behind a car)"""
    ttc_stop_s: float = 1.5
    """anticipate: stop when the time to collision with the car ahead falls under this"""
    ttc_slow_s: float = 3.5
    """anticipate: slow down when it falls under this"""
    near_miss_m: float = 4.0
    """anticipate: a gap under this that closes again without a collision earns a reproach"""
    pass_lane_change: bool = False
    """anticipate: pass a slower car where the road allows, as a driving instructor would. When the ego closes
    on the car ahead (time to collision under ttc_slow_s, or a gap under pass_gap_m while faster than it) with
    room left to swerve (time to collision over 2 x ttc_stop_s), the road straight for the next 20 m and the
    lane beside clear (see pass_clear_m), the coach says ``turn_left`` / ``turn_right`` toward that lane instead
    of "slow down" ("stop" still wins under ttc_stop_s). Until the car has settled in the new lane (or pass_s
    has run out) it says nothing that would steer it back, nor "go straight" or a reproach for the lane offset.
    Off by default: the configs before it (traffic.toml included) reproduce exactly."""
    pass_gap_m: float = 20.0
    """pass_lane_change: suggest a pass once the car ahead is closer than this while the ego is faster than it"""
    pass_clear_m: float = 10.0
    """pass_lane_change: the lane beside is clear with no car within this (centre to centre) ahead or behind, plus
    what the closing speed covers in ttc_slow_s (a faster car behind, a slower one ahead)"""
    pass_s: float = 5.0
    """pass_lane_change: a pass is in progress from the lane-change decision until the car is settled in the new
    lane (within 0.5 m of its centre, heading within 6 degrees), at most this long"""
    steer_duration_s: float | None = None
    """t_d for the steering commands (turn left/right, go straight); None = the taxonomy's duration_s"""
    taxonomy_profile: str | None = "racetrack"
    """taxonomy environment profile for the commands (racetrack: firmer steering)"""
    voice: str = "default"
    """TTS voice id for the voice channel"""
    stt_engine: str = "whisper-short"
    """STT for the voice channel, named as everywhere in the toolkit: ``whisper-short`` (the command
    front end of ``nli transcribe`` and ``nli live``: short-window tiny.en, 5-best, weighed by the
    interpreter) or ``faster-whisper`` (the standard engine, one transcript; the RL voice figures up
    to corpus v2 were measured with it)"""
    stt_pad_s: float = 0.5
    """voice channel: silence before and after each synthesized utterance, as a microphone recording has"""
    stt_prompt: bool = True
    """voice channel: give the STT the taxonomy prompt (corpus.speech.stt.whisper_prompt)"""
    cache_dir: str | None = None
    """where voice transcripts are cached (None = ~/.cache/nli-coach/voice)"""
    # robustness injections (rl_eval.report's sensitivity sweep)
    drop_prob: float = 0.0
    """inject: this share of utterances is lost"""
    extra_delay_s: float = 0.0
    """inject: extra latency added to every utterance"""
    mislabel_prob: float = 0.0
    """inject: this share of utterances carries a random wrong actionable subtype"""
    seed: int = 0

    def validate(self) -> None:
        if self.traffic not in ("gap", "anticipate"):
            raise ValueError(f"CoachConfig.traffic: expected gap or anticipate, got {self.traffic!r}")
        if not 0 < self.ttc_stop_s <= self.ttc_slow_s:
            raise ValueError(
                f"CoachConfig: need 0 < ttc_stop_s <= ttc_slow_s, got {self.ttc_stop_s}, {self.ttc_slow_s}"
            )
        if self.pass_lane_change and self.traffic != "anticipate":
            raise ValueError(
                "CoachConfig.pass_lane_change: the coach passes by time to collision; needs traffic = 'anticipate'"
            )
        if not (self.pass_gap_m > 0 and self.pass_clear_m >= 0 and self.pass_s > 0):
            raise ValueError(
                f"CoachConfig: need pass_gap_m > 0, pass_clear_m >= 0, pass_s > 0, got "
                f"{self.pass_gap_m}, {self.pass_clear_m}, {self.pass_s}"
            )
        if self.kinds not in ("all", "actions", "rewards"):
            raise ValueError(f"CoachConfig.kinds: expected all, actions or rewards, got {self.kinds!r}")
        if self.channel not in CHANNELS:
            raise ValueError(f"CoachConfig.channel: unknown channel {self.channel!r}; expected one of {CHANNELS}")
        if self.stt_engine not in VOICE_STT_ENGINES:
            raise ValueError(f"CoachConfig.stt_engine: expected one of {VOICE_STT_ENGINES}, got {self.stt_engine!r}")
        for k in ("drop_prob", "mislabel_prob", "silence_prob"):
            v = getattr(self, k)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"CoachConfig.{k} must be in [0, 1], got {v}")


# ------------------------------------------------------------------------------------------------
# Channels: intent -> Instruction
# ------------------------------------------------------------------------------------------------
class CoachChannel:
    """Turns an intent (subtype id) into the :class:`Instruction` the agent receives."""

    name = "base"

    def __init__(self, taxonomy: Taxonomy, rng: np.random.Generator) -> None:
        self.taxonomy = taxonomy
        self.rng = rng

    def say(self, intent: str) -> Instruction:  # pragma: no cover - interface
        raise NotImplementedError


class OracleChannel(CoachChannel):
    """The intent's command, exactly (an upper bound: a perfect listener)."""

    name = "oracle"

    def say(self, intent: str) -> Instruction:
        return Instruction.certain(self.taxonomy, intent, f"<{intent}>")


def heldout_utterances(taxonomy: Taxonomy, data_dir=None) -> dict[str, list[tuple[str, str]]]:
    """Held-out TEST utterances per primary label: ``{subtype: [(id, text), ...]}``."""
    from corpus.instructions import load_instruction_corpus

    test = load_instruction_corpus(data_dir)["test"]
    names = test.features["label"].names
    out: dict[str, list[tuple[str, str]]] = {}
    for row in test:
        out.setdefault(names[row["label"]], []).append((row["id"], row["text"]))
    return out


class TextChannel(CoachChannel):
    """A held-out test utterance of the intended subtype, interpreted by the plug-in classifier.

    Every test utterance is interpreted once, up front (``interpret_batch``), so a step costs a dict
    lookup; what the agent gets is the classifier's reading, right or wrong.
    """

    name = "text"

    def __init__(self, taxonomy: Taxonomy, rng: np.random.Generator, interpreter=None, utterances=None) -> None:
        super().__init__(taxonomy, rng)
        self.utterances = utterances if utterances is not None else heldout_utterances(taxonomy)
        missing = [s for s in taxonomy.actionable_ids() if not self.utterances.get(s)]
        if missing:
            log.warning("coach: the test split has no utterance for %s; those intents stay unsaid", missing)
        if interpreter is None:
            interpreter = commands.load_interpreter(taxonomy=taxonomy)  # looked up here: tests replace it
        self.interpreter = interpreter
        self._read: dict[str, Instruction] = {}
        self._prepare()

    def transcript(self, uid: str, text: str) -> str:
        return text

    def _prepare(self) -> None:
        pairs = [(uid, self.transcript(uid, text)) for items in self.utterances.values() for uid, text in items]
        outs = self.interpreter.interpret_batch([t for _, t in pairs]) if pairs else []
        self._read = {uid: ins for (uid, _), ins in zip(pairs, outs)}
        self.accuracy = self._accuracy()

    def _accuracy(self) -> float:
        ok = n = 0
        for sub, items in self.utterances.items():
            for uid, _ in items:
                n += 1
                ok += int(self._read[uid].subtype == sub)
        return ok / max(n, 1)

    def say(self, intent: str) -> Instruction | None:
        items = self.utterances.get(intent)
        if not items:
            return None
        uid, _ = items[int(self.rng.integers(len(items)))]
        return self._read[uid]


class VoiceChannel(TextChannel):
    """The test utterance spoken by TTS, transcribed by STT, then interpreted (transcripts cached)."""

    name = "voice"

    def __init__(self, taxonomy, rng, cache, interpreter=None, utterances=None):
        self.cache = cache  # a rl_eval.voice_cache.VoiceTranscriptCache
        super().__init__(taxonomy, rng, interpreter=interpreter, utterances=utterances)

    def _prepare(self) -> None:
        items = [(uid, text) for its in self.utterances.values() for uid, text in its]
        self.cache.ensure(items)
        if not self.cache.has_readings:
            return super()._prepare()
        # the front end's n-best readings, weighed by the interpreter as nli live does
        self._read = {uid: self.interpreter.interpret_heard(self.cache.heard(uid, text)) for uid, text in items}
        self.accuracy = self._accuracy()

    def transcript(self, uid: str, text: str) -> str:
        return self.cache.get(uid, text)


def make_channel(cfg: CoachConfig, taxonomy: Taxonomy, rng: np.random.Generator, interpreter=None) -> CoachChannel:
    if cfg.channel == "oracle":
        return OracleChannel(taxonomy, rng)
    if cfg.channel == "text":
        return TextChannel(taxonomy, rng, interpreter=interpreter)
    from rl_eval.voice_cache import VoiceTranscriptCache

    return VoiceChannel(taxonomy, rng, VoiceTranscriptCache.for_coach(cfg), interpreter=interpreter)


# ------------------------------------------------------------------------------------------------
# The coach: state -> intent -> (delay, rate, silence) -> channel
# ------------------------------------------------------------------------------------------------
@dataclass
class _Pending:
    arrive_step: int
    seen_step: int
    intent: str
    is_pass: bool = False


@dataclass
class _Pass:
    """A lane change the coach asked for, to pass a slower car."""

    from_lane: int
    to_lane: int
    side: str
    """where the new lane is: ``left`` or ``right`` (said as ``Says.steer_left`` / ``steer_right``)"""
    start_t: int
    """env step it was decided at"""


@dataclass(frozen=True)
class Decision:
    """What the coach would say now and why (:meth:`SimulatedCoach.decide`); saying it is :meth:`~SimulatedCoach.tick`'s."""

    situation: str | None = None
    """the :class:`Says` field it recognised; None: nothing worth a word"""
    intent: str | None = None
    """the subtype it would say (``Says.<situation>``)"""
    judged_at: int | None = None
    """the env step it judged the stretch just driven at (the praise clock restarts, said or not)"""
    starts_pass: _Pass | None = None
    """the lane change to pass a slower car this starts, once said"""


PASS_MAX_BEND_RAD = 0.2
"""pass_lane_change: the road counts as straight enough when it turns less than this within 10 m and 20 m ahead"""


@dataclass
class CoachStats:
    spoken: int = 0
    """utterances that reached the channel"""
    silent: int = 0
    """situations the coach let pass (silence_prob)"""
    dropped: int = 0
    """utterances lost by the robustness injection"""
    misread: int = 0
    """utterances the channel delivered with a subtype other than the intent"""
    passes: int = 0
    """lane-change instructions to pass a slower car that reached the channel (pass_lane_change)"""
    by_intent: dict[str, int] = field(default_factory=dict)


class CoachSchedule(Callback):
    """When the coach may speak: silent until rollout ``start_epoch``, then for ``stop_after_epochs`` rollouts
    (None: to the end of training). The one place the coach is switched on and off; the harness passes it to
    the trainer with its other callbacks. What was decided before a switch-off is still delivered."""

    def __init__(self, coach: "SimulatedCoach") -> None:
        self.coach = coach

    def speaks_in(self, epoch: int) -> bool:
        start, stop = self.coach.cfg.start_epoch, self.coach.cfg.stop_after_epochs
        return epoch >= start and (stop is None or epoch < start + stop)

    def on_training_start(self, learner: Any) -> None:
        self.coach.active = False

    def on_rollout_start(self, epoch: int) -> None:
        self.coach.active = self.speaks_in(epoch)


class SimulatedCoach:
    """Decides intents from the true state and puts the spoken instructions into a channel.

    Two calls a step, as a person watching the car: :meth:`observe` updates what the coach has seen (the car's
    motion every step; a collision, a near miss, the end of a pass when it is free to speak), and
    :meth:`decide` says what it would say now, changing nothing. :meth:`tick` (the wrapper calls it after each
    env step) does both, and says the decision with a reaction delay: an instruction decided at step t arrives
    (is ``put``) at step ``t + delay``, its ``TimedInstruction.stamps`` holding ``seen_step`` (the state the
    coach reacted to) and ``spoken_step``. :meth:`reset` at each episode start. When it may speak at all is
    :attr:`schedule`'s (a training callback); ``active`` is what the schedule sets.
    """

    def __init__(
        self,
        cfg: CoachConfig,
        queue: InstructionQueue,
        taxonomy: Taxonomy | None = None,
        speaker: CoachChannel | None = None,
        interpreter=None,
        says: Says = SAYS,
    ) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        base = taxonomy or load_taxonomy()
        self.taxonomy = base.for_environment(cfg.taxonomy_profile) if cfg.taxonomy_profile else base
        if cfg.steer_duration_s is not None:
            steering = [
                s for s in self.taxonomy.action_ids() if self.taxonomy.subtype(s).implementation.steer is not None
            ]
            self.taxonomy = self.taxonomy.with_overrides({s: {"duration_s": cfg.steer_duration_s} for s in steering})
        says.check(self.taxonomy)  # before the channel: a missing word fails here, not after loading a classifier
        self.says = says
        self.speaker = speaker or make_channel(cfg, self.taxonomy, self.rng, interpreter=interpreter)
        self.queue = queue
        self.active = True
        self.schedule = CoachSchedule(self)
        self.stats = CoachStats()
        self._pending: list[_Pending] = []
        self._last_spoken = -(10**9)
        self.reset()

    def reset(self) -> None:
        """A new episode: nothing pending, nothing seen."""
        self._pending.clear()
        self._last_spoken = -(10**9)
        self._last_praise = 0
        self._heading_hist: list[float] = []
        self._omega_hist: list[float] = []
        self._collided = False
        self._crash_news = False
        """observe saw the collision just now (said once per episode)"""
        self._near_miss = False
        self._gap_reopened = False
        """observe saw a near miss's gap reopen just now"""
        self._pass: _Pass | None = None

    # ---- per step ---------------------------------------------------------------------------
    def tick(self, env, info: dict, step: int) -> None:
        """After env step ``step`` (of the episode): observe; when free to speak, decide and say; deliver what is due."""
        hz = env.task.policy_hz
        free = self.active and not self._pending and step - self._last_spoken >= self.cfg.min_gap_s * hz
        self.observe(env, info, free=free)
        if free:
            self._say(self.decide(env, info), step, hz)
        due = [p for p in self._pending if p.arrive_step <= step + 1]
        self._pending = [p for p in self._pending if p.arrive_step > step + 1]
        for p in due:
            self._deliver(p, step)

    # ---- observation: the coach's state from the env ---------------------------------------
    def observe(self, env, info: dict, free: bool = True) -> None:
        """Update what the coach has seen after an env step.

        The car's motion (heading, yaw rate) every step. A collision, a near miss and the end of a pass only
        when ``free`` (nothing pending, the gap since its last words past): a coach notices what it can react to.
        """
        hz = env.task.policy_hz
        self._heading_hist = (self._heading_hist + [float(env.vehicle.heading)])[-4:]
        if len(self._heading_hist) >= 2:
            w = float(np.angle(np.exp(1j * (self._heading_hist[-1] - self._heading_hist[-2])))) * hz
            self._omega_hist = (self._omega_hist + [w])[-2 * hz :]
        if not free:
            return
        self._crash_news = bool(info.get("crashed")) and not self._collided
        self._gap_reopened = False
        if self._crash_news:
            self._collided = True
            return
        if self.cfg.traffic != "anticipate":
            return
        if self.cfg.pass_lane_change:
            self._end_pass_if_done(env, info["lateral_m"], info["heading_error_rad"])
        gap = env.lead_vehicle()[0]
        if gap < self.cfg.near_miss_m:
            self._near_miss = True
        elif self._near_miss and gap > 2 * self.cfg.near_miss_m:  # it got away with it
            self._near_miss = False
            self._gap_reopened = True

    def _end_pass_if_done(self, env, lat: float, he: float) -> None:
        """The pass is over once the car has settled in the new lane or pass_s has run out."""
        ps = self._pass
        if ps is None:
            return
        settled = env.vehicle.lane_index[2] == ps.to_lane and abs(lat) < 0.5 and abs(he) < np.radians(6.0)
        if settled or env.t - ps.start_t > self.cfg.pass_s * env.task.policy_hz:
            self._pass = None

    # ---- decision: what would a coach say here? (changes nothing) ---------------------------
    def decide(self, env, info: dict) -> Decision:
        """What the coach would say now, from what it has observed and the env; no state changes."""
        cfg, p, say = self.cfg, env.task.reward, self._decision
        if self._crash_news:
            return say("collision")
        speed = info["speed"]
        lat = info["lateral_m"]
        he = info["heading_error_rad"]
        gap, closing = env.lead_vehicle()
        passing = self._pass
        anticipate = cfg.traffic == "anticipate"
        if anticipate:
            ttc = gap / closing if closing > 0.1 else np.inf
            if self._gap_reopened:
                return say("near_miss")
            if speed > 1.0 and (ttc < cfg.ttc_stop_s or gap < 5.0):
                return say("about_to_hit")
            if cfg.pass_lane_change and passing is None:
                ps = self._pass_to(env, speed, gap, closing, ttc)
                if ps is not None:
                    return say(f"steer_{ps.side}", starts_pass=ps)
            if speed > 0.5 * p.s_min_mps and ttc < cfg.ttc_slow_s:
                return say("closing_in")
        elif gap < 6.0 and speed > 1.0:
            return say("about_to_hit")
        # Where will the car be in lookahead_s if it keeps turning as it does now? A coach judges the
        # car's motion (heading error, yaw rate vs. the bend), not the policy's noisy sampled action,
        # and speaks before the car leaves its lane, not after.
        hz = env.task.policy_hz
        hh = self._heading_hist
        omega = float(np.angle(np.exp(1j * (hh[-1] - hh[-3])))) * hz / 2 if len(hh) >= 3 else 0.0
        kappa = float(env.road_ahead((10.0,))[0]) / 10.0  # rad per metre of the road ahead
        T = cfg.lookahead_s
        pred_lat = lat + speed * T * (np.sin(he) + (omega - speed * kappa) * T / 2)
        L = env.vehicle.LENGTH
        smax = env.task.actions.steer_max_rad
        left = self.taxonomy.subtype(self.says.steer_left).implementation.steer
        right = self.taxonomy.subtype(self.says.steer_right).implementation.steer
        yaw_left = speed * np.tan(left * smax) / L
        yaw_right = speed * np.tan(right * smax) / L
        # mid-pass, still in the old lane: the offset from its centre is the lane change, not a drift
        back = None
        if passing is not None and env.vehicle.lane_index[2] != passing.to_lane:
            back = "left" if passing.side == "right" else "right"
        if pred_lat > cfg.lateral_tol_m and yaw_left < omega and back != "left":
            return say("steer_left")
        if pred_lat < -cfg.lateral_tol_m and yaw_right > omega and back != "right":
            return say("steer_right")
        bend = abs(kappa) > 0.015
        if passing is None and abs(kappa) < 0.005 and abs(pred_lat) < 0.5 and len(self._omega_hist) >= hz:
            if float(np.std(self._omega_hist[-hz:])) > 0.15:
                return say("weaving")
        if not anticipate and gap < 12.0 and speed > p.s_min_mps:
            return say("closing_in")
        if speed < 0.5 * p.s_min_mps and gap > 15.0:
            return say("too_slow")
        if speed > p.s_max_mps - 0.5 or (bend and speed > p.s_target_mps + 1.0):
            return say("too_fast")
        # evaluative feedback on the stretch just driven
        if env.t - self._last_praise < cfg.praise_every_s * hz:
            return Decision()
        judged = {"judged_at": env.t}
        f = reward_features(info)
        if passing is None and (abs(lat) > 1.6 or abs(np.degrees(he)) > 15):
            return say("far_off_line" if abs(lat) > 2.0 else "off_line", **judged)
        if anticipate and gap < 25.0 and closing < 0.5 and speed > p.s_min_mps:
            return say("safe_gap", **judged)
        if f.min() > 0.8:
            return say("drove_well", **judged)
        if f.min() > 0.5:
            return say("drove_ok", **judged)
        return Decision(**judged)

    def _decision(self, situation: str, **kw: Any) -> Decision:
        return Decision(situation, getattr(self.says, situation), **kw)

    def _pass_to(self, env, speed: float, gap: float, closing: float, ttc: float) -> _Pass | None:
        """A lane change toward a clear lane beside, to pass the car ahead; None when not now."""
        # the rl extra (highway-env): only a coach that passes needs it
        from rl_eval.envs import traffic

        cfg = self.cfg
        if speed <= 0.5 * env.task.reward.s_min_mps or closing <= 0.5:
            return None  # not catching up with it
        if not (ttc < cfg.ttc_slow_s or gap < cfg.pass_gap_m) or ttc <= 2 * cfg.ttc_stop_s:
            return None  # not yet, or too late to swerve: slow down / stop instead
        if float(np.max(np.abs(env.road_ahead((10.0, 20.0))))) > PASS_MAX_BEND_RAD:
            return None  # a bend ahead: no lane change here
        for side, lane in traffic.adjacent_lanes(env).items():
            if traffic.lane_traffic(env, lane).clear(cfg.pass_clear_m, cfg.ttc_slow_s):
                return _Pass(env.vehicle.lane_index[2], lane, side, env.t)
        return None

    # ---- saying it: reaction delay, rate of speech, silence -----------------------------------
    def _say(self, d: Decision, step: int, hz: int) -> None:
        intent = d.intent
        if intent is not None and self.cfg.kinds != "all":
            is_action = self.taxonomy.subtype(intent).implementation.is_action
            if (self.cfg.kinds == "rewards") == is_action:
                intent = None
        if intent is not None:
            if self.rng.random() < self.cfg.silence_prob:
                self.stats.silent += 1
                self._last_spoken = step  # it let the moment pass
                intent = None
            else:
                delay = max(self.rng.normal(self.cfg.reaction_delay_s, self.cfg.reaction_jitter_s), 0.1)
                delay += self.cfg.extra_delay_s
                self._pending.append(
                    _Pending(step + max(int(round(delay * hz)), 1), step, intent, d.starts_pass is not None)
                )
                self._last_spoken = step
        if d.judged_at is not None:
            self._last_praise = d.judged_at
        if d.starts_pass is not None and intent is not None:
            self._pass = d.starts_pass  # said: the pass is under way

    def _deliver(self, p: _Pending, step: int) -> None:
        if self.rng.random() < self.cfg.drop_prob:
            self.stats.dropped += 1
            return
        intent = p.intent
        if self.cfg.mislabel_prob and self.rng.random() < self.cfg.mislabel_prob:
            others = [s for s in self.taxonomy.actionable_ids() if s != intent]
            intent = others[int(self.rng.integers(len(others)))]
        ins = self.speaker.say(intent)
        if ins is None:
            return
        self.stats.spoken += 1
        self.stats.by_intent[p.intent] = self.stats.by_intent.get(p.intent, 0) + 1
        self.stats.passes += int(p.is_pass)
        if ins.subtype != p.intent:
            self.stats.misread += 1
        ti = TimedInstruction(instruction=ins, source=f"coach:{self.speaker.name}")
        ti.stamps.update({"seen_step": float(p.seen_step), "spoken_step": float(step)})
        self.queue.put(ti)
