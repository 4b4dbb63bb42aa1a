"""The simulated coach: watches the true state, decides what a driving coach would say, and says it.

What it watches (from the env): lane offset, heading error, speed, the road's bend ahead, the gap
to a lead vehicle, collisions, and the agent's own steering. What it decides is an *intent*, a
taxonomy subtype id (``turn_left``, ``slow_down``, ``great``, ...). Like a person it reacts late
(``reaction_delay_s``), cannot talk non-stop (``min_gap_s``) and sometimes says nothing
(``silence_prob``). With ``pass_lane_change`` it also suggests lane changes to pass a slower car
(``turn_left`` / ``turn_right`` toward a clear lane beside, :mod:`rl_eval.envs.traffic`), with the
same subtypes: the classifier needs nothing new.

How the intent reaches the agent is the *channel* (:class:`CoachChannel`):

* ``oracle``: the intent's own command (``command_for``), no language in between;
* ``text``: an utterance of that subtype from the corpus's held-out TEST split, interpreted by the
  plug-in classifier (``Interpreter.from_pretrained()``) -- its mistakes reach the agent;
* ``voice``: that utterance through TTS -> STT -> the classifier (transcripts cached per
  utterance and voice, so training stays fast).

The coach talks only while ``active`` (the experiment switches it on at ``start_epoch``, the
paper's 15, and off after ``stop_after_epochs``). Everything it says goes to a
:class:`~rl_eval.commands.InstructionQueue` at the simulated moment it would arrive.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from nli_taxonomy.instruction import Instruction, command_for
from nli_taxonomy.taxonomy import Taxonomy, load_taxonomy
from rl_eval.coach_step import reward_features
from rl_eval import commands
from rl_eval.commands import InstructionQueue, TimedInstruction
from rl_eval.voice_cache import STT_ENGINES

log = logging.getLogger("rl_eval")

CHANNELS = ("oracle", "text", "voice")
"""how the coach's words reach the agent: the intent's command exactly, the classifier on the text, or TTS -> STT -> classifier"""
VOICE_STT_ENGINES = tuple(e for e in STT_ENGINES if e != "vosk")
"""the coach's voice channel hears English: every engine but Vosk (no English Vosk model ships)"""


@dataclass
class CoachConfig:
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

    def __post_init__(self) -> None:
        if self.traffic not in ("gap", "anticipate"):
            raise ValueError(f"CoachConfig.traffic: expected gap or anticipate, got {self.traffic!r}")
        if not 0 < self.ttc_stop_s <= self.ttc_slow_s:
            raise ValueError(f"CoachConfig: need 0 < ttc_stop_s <= ttc_slow_s, got {self.ttc_stop_s}, {self.ttc_slow_s}")
        if self.pass_lane_change and self.traffic != "anticipate":
            raise ValueError("CoachConfig.pass_lane_change: the coach passes by time to collision; needs traffic = 'anticipate'")
        if not (self.pass_gap_m > 0 and self.pass_clear_m >= 0 and self.pass_s > 0):
            raise ValueError(f"CoachConfig: need pass_gap_m > 0, pass_clear_m >= 0, pass_s > 0, got "
                             f"{self.pass_gap_m}, {self.pass_clear_m}, {self.pass_s}")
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

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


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
        return Instruction(
            text=f"<{intent}>", type=self.taxonomy.type_of(intent), subtype=intent, confidence=1.0,
            command=command_for(self.taxonomy, intent), labels=(intent,),
        )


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
    turn: str
    """the instruction that started it: turn_left or turn_right"""
    start_t: int
    """env step it was decided at"""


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


class SimulatedCoach:
    """Decides intents from the true state and puts the spoken instructions into a channel.

    Call :meth:`reset` at each episode start and :meth:`tick` after each env step; an instruction
    decided at step t arrives (is ``put``) at step ``t + delay``. ``TimedInstruction.stamps`` get
    ``seen_step`` (the state the coach reacted to) and ``spoken_step``.
    """

    def __init__(self, cfg: CoachConfig, queue: InstructionQueue, taxonomy: Taxonomy | None = None,
                 speaker: CoachChannel | None = None, interpreter=None) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        base = taxonomy or load_taxonomy()
        self.taxonomy = base.for_environment(cfg.taxonomy_profile) if cfg.taxonomy_profile else base
        if cfg.steer_duration_s is not None:
            steering = [s for s in self.taxonomy.action_ids() if self.taxonomy.subtype(s).implementation.steer is not None]
            self.taxonomy = self.taxonomy.with_overrides({s: {"duration_s": cfg.steer_duration_s} for s in steering})
        self.speaker = speaker or make_channel(cfg, self.taxonomy, self.rng, interpreter=interpreter)
        self.queue = queue
        self.active = True
        self.stats = CoachStats()
        self._pending: list[_Pending] = []
        self._last_spoken = -10**9
        self._last_praise = 0
        self._steer_hist: list[float] = []
        self._heading_hist: list[float] = []
        self._omega_hist: list[float] = []
        self._collided = False
        self._near_miss = False
        self._pass: _Pass | None = None

    def reset(self) -> None:
        self._pending.clear()
        self._last_spoken = -10**9
        self._last_praise = 0
        self._steer_hist = []
        self._heading_hist = []
        self._omega_hist = []
        self._collided = False
        self._near_miss = False
        self._pass = None

    # ---- what would a coach say here? -----------------------------------------------------------
    def intent(self, env, info: dict, agent_action: np.ndarray) -> str | None:
        """The subtype a coach would say now, or None."""
        p = env.task.reward
        if info.get("crashed") and not self._collided:
            self._collided = True
            return "accident"
        speed = info["speed"]
        lat = info["lateral_m"]
        he = info["heading_error_rad"]
        steer = float(np.clip(agent_action[0], -1, 1))
        self._steer_hist = (self._steer_hist + [steer])[-10:]
        gap, closing = env.lead_vehicle()
        anticipate = self.cfg.traffic == "anticipate"
        passing = self._pass_in_progress(env, lat, he) if anticipate and self.cfg.pass_lane_change else None
        if anticipate:
            ttc = gap / closing if closing > 0.1 else np.inf
            if gap < self.cfg.near_miss_m:
                self._near_miss = True
            elif self._near_miss and gap > 2 * self.cfg.near_miss_m:  # it got away with it: say so
                self._near_miss = False
                return "bad"
            if speed > 1.0 and (ttc < self.cfg.ttc_stop_s or gap < 5.0):
                return "stop"
            if self.cfg.pass_lane_change and passing is None:
                turn = self._pass_turn(env, speed, gap, closing, ttc)
                if turn is not None:
                    return turn
            if speed > 0.5 * p.s_min_mps and ttc < self.cfg.ttc_slow_s:
                return "slow_down"
        elif gap < 6.0 and speed > 1.0:
            return "stop"
        # Where will the car be in lookahead_s if it keeps turning as it does now? A coach judges the
        # car's motion (heading error, yaw rate vs. the bend), not the policy's noisy sampled action,
        # and speaks before the car leaves its lane, not after.
        hz = env.task.policy_hz
        hh = self._heading_hist
        omega = float(np.angle(np.exp(1j * (hh[-1] - hh[-3])))) * hz / 2 if len(hh) >= 3 else 0.0
        kappa = float(env.road_ahead((10.0,))[0]) / 10.0  # rad per metre of the road ahead
        T = self.cfg.lookahead_s
        pred_lat = lat + speed * T * (np.sin(he) + (omega - speed * kappa) * T / 2)
        L = env.vehicle.LENGTH
        smax = env.task.actions.steer_max_rad
        left = self.taxonomy.subtype("turn_left").implementation.steer
        right = self.taxonomy.subtype("turn_right").implementation.steer
        yaw_left = speed * np.tan(left * smax) / L
        yaw_right = speed * np.tan(right * smax) / L
        # mid-pass, still in the old lane: the offset from its centre is the lane change, not a drift
        back = None
        if passing is not None and env.vehicle.lane_index[2] != passing.to_lane:
            back = "turn_left" if passing.turn == "turn_right" else "turn_right"
        if pred_lat > self.cfg.lateral_tol_m and yaw_left < omega and back != "turn_left":
            return "turn_left"
        if pred_lat < -self.cfg.lateral_tol_m and yaw_right > omega and back != "turn_right":
            return "turn_right"
        bend = abs(kappa) > 0.015
        if passing is None and abs(kappa) < 0.005 and abs(pred_lat) < 0.5 and len(self._omega_hist) >= hz:
            if float(np.std(self._omega_hist[-hz:])) > 0.15:
                return "go_straight"
        if not anticipate and gap < 12.0 and speed > p.s_min_mps:
            return "slow_down"
        if speed < 0.5 * p.s_min_mps and gap > 15.0:
            return "speed_up"
        if speed > p.s_max_mps - 0.5 or (bend and speed > p.s_target_mps + 1.0):
            return "slow_down"
        # evaluative feedback on the stretch just driven
        if env.t - self._last_praise >= self.cfg.praise_every_s * env.task.policy_hz:
            self._last_praise = env.t
            f = reward_features(info)
            if passing is None and (abs(lat) > 1.6 or abs(np.degrees(he)) > 15):
                return "terrible" if abs(lat) > 2.0 else "bad"
            if anticipate and gap < 25.0 and closing < 0.5 and speed > p.s_min_mps:
                return "good"  # a safe gap kept behind a car, at speed
            if f.min() > 0.8:
                return "great"
            if f.min() > 0.5:
                return "good"
        return None

    # ---- passing a slower car (pass_lane_change) ---------------------------------------------
    def _pass_in_progress(self, env, lat: float, he: float) -> _Pass | None:
        """The pass under way, or None once the car has settled in the new lane or pass_s has run out."""
        ps = self._pass
        if ps is None:
            return None
        settled = env.vehicle.lane_index[2] == ps.to_lane and abs(lat) < 0.5 and abs(he) < np.radians(6.0)
        if settled or env.t - ps.start_t > self.cfg.pass_s * env.task.policy_hz:
            self._pass = None
        return self._pass

    def _pass_turn(self, env, speed: float, gap: float, closing: float, ttc: float) -> str | None:
        """``turn_left`` / ``turn_right`` toward a clear lane beside, to pass the car ahead; None when not now."""
        # the rl extra (highway-env): only a coach that passes needs it
        from rl_eval.envs import traffic

        cfg = self.cfg
        if speed <= 0.5 * env.task.reward.s_min_mps or closing <= 0.5:
            return None  # not catching up with it
        if not (ttc < cfg.ttc_slow_s or gap < cfg.pass_gap_m) or ttc <= 2 * cfg.ttc_stop_s:
            return None  # not yet, or too late to swerve: slow down / stop instead
        if float(np.max(np.abs(env.road_ahead((10.0, 20.0))))) > PASS_MAX_BEND_RAD:
            return None  # a bend ahead: no lane change here
        for turn, lane in traffic.adjacent_lanes(env).items():
            if traffic.lane_traffic(env, lane).clear(cfg.pass_clear_m, cfg.ttc_slow_s):
                self._pass = _Pass(env.vehicle.lane_index[2], lane, turn, env.t)
                return turn
        return None

    # ---- per step ---------------------------------------------------------------------------
    def tick(self, env, info: dict, agent_action: np.ndarray, step: int) -> None:
        """Observe the state after env step ``step``; deliver due utterances to the channel."""
        hz = env.task.policy_hz
        self._heading_hist = (self._heading_hist + [float(env.vehicle.heading)])[-4:]
        if len(self._heading_hist) >= 2:
            w = float(np.angle(np.exp(1j * (self._heading_hist[-1] - self._heading_hist[-2])))) * hz
            self._omega_hist = (self._omega_hist + [w])[-2 * hz:]
        if self.active and not self._pending and step - self._last_spoken >= self.cfg.min_gap_s * hz:
            before = self._pass
            intent = self.intent(env, info, agent_action)
            is_pass = self._pass is not None and self._pass is not before  # intent() just decided a pass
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
                    self._pending.append(_Pending(step + max(int(round(delay * hz)), 1), step, intent, is_pass))
                    self._last_spoken = step
            if is_pass and intent is None:
                self._pass = None  # not said: no pass under way
        due = [p for p in self._pending if p.arrive_step <= step + 1]
        self._pending = [p for p in self._pending if p.arrive_step > step + 1]
        for p in due:
            self._deliver(p, step)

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
