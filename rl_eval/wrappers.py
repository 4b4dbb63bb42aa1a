"""One gymnasium wrapper that applies instructions from any source to an env.

The sources (the simulated coach, ``nli live``'s microphone, keyboard shortcuts) put
:class:`~rl_eval.commands.TimedInstruction` items into an :class:`~rl_eval.commands.InstructionQueue`;
:class:`InstructionWrapper` drains it once per step, so every instruction is applied exactly once,
in arrival order, stamped with ``applied`` and its ``applied_step``. Then, by the taxonomy's rule:

* an :class:`~nli_taxonomy.instruction.ActionOverride` replaces the agent's action by
  ``a_h = override.human_action(action)`` for its ``duration_s`` (t_d); a newer override replaces a
  running one, and a compound's later commands (``Instruction.then``) follow in order;
* a :class:`~nli_taxonomy.instruction.VoiceReward` r_h is meant for the state the coach reacted to,
  ``g`` steps back (Algorithm 1's latency compensation): ``g = round(lat * fps)`` with the *measured*
  ``lat`` (``applied - speech_end``) when the instruction is stamped (speech), else the preset
  ``lat_s``; never before the episode start.

What happened is reported as one typed :class:`~rl_eval.coach_step.CoachStep` in
``info[CoachStep.KEY]``; Dyna-PPO relabels from it. Agents that cannot look back (stable-baselines3)
use ``reward_mode="immediate"``, which also adds ``voice_scale * r_h`` to the step's reward.
Instructions still queued at a reset were said during the episode that ended: the simulated coach's
are dropped and counted in ``expired`` (``at_reset="drop"``: they were about that episode); a person's
are kept for the new one (``at_reset="keep"``, ``nli live``: nothing a user said is lost). Anything queued
before the first reset is kept either way. An optional :class:`~rl_eval.coach.SimulatedCoach` is ticked after every step;
with ``log_overrides`` every overridden transition is kept as demonstration data
(:func:`save_override_log`).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Callable

import gymnasium as gym
import numpy as np

from nli_taxonomy.atomic import atomic_write_bytes
from nli_taxonomy.instruction import ActionOverride, VoiceReward
from rl_eval.coach_step import CoachStep, VoiceRewardEvent
from rl_eval.commands import InstructionQueue, TimedInstruction

log = logging.getLogger("rl_eval")

REWARD_MODES = ("info", "immediate")
AT_RESET = ("drop", "keep")


def env_fps(env: gym.Env) -> float:
    """Control steps per second: highway-env's ``policy_frequency``, else the task's, else ``render_fps``."""
    base = env.unwrapped
    cfg = getattr(base, "config", None)
    if isinstance(cfg, dict) and cfg.get("policy_frequency"):
        return float(cfg["policy_frequency"])
    task = getattr(base, "task", None)
    if getattr(task, "policy_hz", None):
        return float(task.policy_hz)
    return float(env.metadata.get("render_fps") or 10)


@dataclass(frozen=True)
class OverrideTransition:
    """One voice-overridden transition: a row of the demonstrations dataset."""

    episode: int
    step: int
    obs: list[float]
    agent_action: list[float]
    """what the policy sampled"""
    action: list[float]
    """a_h as learned: commanded components replaced, the rest the raw sample"""
    env_action: list[float]
    """a_h clipped: what the car did"""
    reward: float
    next_obs: list[float]
    terminated: bool
    subtype: str
    text: str
    confidence: float


@dataclass
class _RunningOverride:
    item: TimedInstruction
    command: ActionOverride
    until_step: int
    """episode step at which it stops"""
    then: tuple[ActionOverride, ...]
    """a compound's later commands, each started when the one before it has run out"""


class InstructionWrapper(gym.Wrapper):
    """Apply voice overrides and voice rewards from ``queue`` (see the module docstring).

    Args:
        env: an environment with the paper's ``[steer, throttle, brake]`` action.
        queue: where the sources put instructions (a new one when omitted).
        coach: a :class:`~rl_eval.coach.SimulatedCoach` to tick after every step (it observes the env, and
            decides and speaks when free to); when it may speak is its ``schedule``'s, a training callback.
        lat_s: the preset latency for instructions without a ``speech_end`` stamp.
        reward_mode: ``"info"`` (report r_h in the record only) or ``"immediate"`` (also add it now).
        voice_scale: r_h -> reward units for ``"immediate"``.
        log_overrides: keep every overridden transition in ``override_log``.
        on_applied: called with each item as it lands (the live log).
        at_reset: what happens to instructions still queued at a reset: ``"drop"`` or ``"keep"``.
        on_expired: called with each item dropped at a reset.
    """

    def __init__(
        self,
        env: gym.Env,
        queue: InstructionQueue | None = None,
        *,
        coach=None,
        lat_s: float = 0.5,
        reward_mode: str = "info",
        voice_scale: float = 1.0,
        log_overrides: bool = False,
        at_reset: str = "drop",
        on_applied: Callable[[TimedInstruction], None] | None = None,
        on_expired: Callable[[TimedInstruction], None] | None = None,
    ) -> None:
        super().__init__(env)
        if reward_mode not in REWARD_MODES:
            raise ValueError(f"reward_mode must be one of {REWARD_MODES}, got {reward_mode!r}")
        if at_reset not in AT_RESET:
            raise ValueError(f"at_reset must be one of {AT_RESET}, got {at_reset!r}")
        if not lat_s >= 0:
            raise ValueError(f"lat_s must be >= 0 seconds, got {lat_s}")
        self.queue = queue if queue is not None else InstructionQueue()
        self.coach = coach
        self.lat_s = float(lat_s)
        self.reward_mode = reward_mode
        self.voice_scale = float(voice_scale)
        self.log_overrides = log_overrides
        self.at_reset = at_reset
        self.on_applied = on_applied
        self.on_expired = on_expired
        self.fps = env_fps(env)
        self.t = 0
        """step within the current episode"""
        self.episode = -1
        self.total_steps = 0
        self.overridden_steps = 0
        self.applied: list[TimedInstruction] = []
        self.expired = 0
        self.duplicates = 0
        self.override_log: list[OverrideTransition] = []
        self._seen: set[int] = set()
        self._running: _RunningOverride | None = None
        self._last_obs = None

    # ---- t_d and g in control steps ------------------------------------------------------------
    def steps_for(self, cmd: ActionOverride) -> int:
        """t_d in control steps (at least one)."""
        return max(int(round(cmd.duration_s * self.fps)), 1)

    def steps_back(self, item: TimedInstruction) -> tuple[int, float | None]:
        """g for one instruction and the measured latency behind it (``None``: the preset ``lat_s``)."""
        st = item.stamps
        lat = max(st["applied"] - st["speech_end"], 0.0) if "speech_end" in st and "applied" in st else None
        g = int(round((self.lat_s if lat is None else lat) * self.fps))
        return min(g, self.t), lat  # the state it refers to is in this episode

    # ---- gymnasium API ---------------------------------------------------------------------
    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        if self.at_reset == "drop" and self.episode >= 0:  # what was said about the last episode stays there
            for item in self.queue.drain():
                self.expired += 1
                if self.on_expired is not None:
                    self.on_expired(item)
        self._running = None  # an override never carries over into a new episode
        self.t = 0
        self.episode += 1
        if self.coach is not None:
            self.coach.reset()
        self._last_obs = obs
        return obs, info

    def step(self, action):
        rewards = [e for e in (self._land(item) for item in self.queue.drain()) if e is not None]
        agent_action = np.asarray(action, dtype=np.float64).reshape(-1)
        run = self._running
        if run is not None and self.t >= run.until_step:
            # "go straight, then turn right": the turn now; otherwise the override has run its t_d
            self._running = run = (
                _RunningOverride(run.item, run.then[0], self.t + self.steps_for(run.then[0]), run.then[1:])
                if run.then
                else None
            )
        if run is not None:
            a_h = run.command.human_action(agent_action).astype(np.float32)
            executed = a_h
            self.overridden_steps += 1
        else:
            a_h, executed = None, action
        obs, reward, terminated, truncated, info = self.env.step(executed)
        info = dict(info)
        info[CoachStep.KEY] = CoachStep(
            overridden=run is not None,
            human_action=a_h,
            override_subtype=run.item.instruction.subtype if run is not None else None,
            voice_rewards=tuple(rewards),
            commanded=run.command.commanded if run is not None else (False, False, False),
        )
        if run is not None and self.log_overrides:
            self._log(run, agent_action, a_h, float(reward), obs, bool(terminated))
        if rewards and self.reward_mode == "immediate":
            reward = float(reward) + self.voice_scale * sum(e.reward for e in rewards)
        if self.coach is not None:
            self.coach.tick(self.env.unwrapped, info, self.t)
        self.t += 1
        self.total_steps += 1
        self._last_obs = obs
        return obs, reward, terminated, truncated, info

    # ---- internals -------------------------------------------------------------------------
    def _land(self, item: TimedInstruction) -> VoiceRewardEvent | None:
        if id(item) in self._seen or item.applied_step is not None:
            self.duplicates += 1
            log.error("instruction %r delivered twice; ignored the second time", item.instruction.text)
            return None
        self._seen.add(id(item))
        item.stamp("applied")
        item.applied_step = self.total_steps
        self.applied.append(item)
        cmd = item.instruction.command
        event = None
        if isinstance(cmd, ActionOverride):
            self._running = _RunningOverride(item, cmd, self.t + self.steps_for(cmd), tuple(item.instruction.then))
        elif isinstance(cmd, VoiceReward):
            g, lat = self.steps_back(item)
            event = VoiceRewardEvent(reward=float(cmd.reward), steps_back=g, latency_s=lat, text=item.instruction.text)
        if self.on_applied is not None:
            self.on_applied(item)
        return event

    def _log(
        self, run: _RunningOverride, agent_action: np.ndarray, a_h: np.ndarray, reward: float, obs, terminated: bool
    ) -> None:
        ins = run.item.instruction
        self.override_log.append(
            OverrideTransition(
                episode=self.episode,
                step=self.t,
                obs=np.asarray(self._last_obs, dtype=np.float32).ravel().tolist(),
                agent_action=agent_action.astype(np.float32).tolist(),
                action=a_h.tolist(),
                env_action=np.clip(a_h, self.action_space.low, self.action_space.high).tolist(),
                reward=reward,
                next_obs=np.asarray(obs, dtype=np.float32).ravel().tolist(),
                terminated=terminated,
                subtype=ins.subtype or "",
                text=ins.text,
                confidence=float(ins.confidence),
            )
        )


class SafetyMonitor(gym.Wrapper):
    """Counts collisions and steps while an agent trains, for collisions per 1,000 steps (issue 15).

    A collision is counted once per episode, when the env's ``info["crashed"]`` first turns true.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.steps = 0
        self.collisions = 0
        self._crashed = False

    def reset(self, **kwargs):
        self._crashed = False
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        if info.get("crashed") and not self._crashed:
            self.collisions += 1
        self._crashed = self._crashed or bool(info.get("crashed"))
        return obs, reward, terminated, truncated, info

    @property
    def collisions_per_1k_steps(self) -> float:
        return 1000.0 * self.collisions / self.steps if self.steps else 0.0


def save_override_log(rows: list[OverrideTransition], path: str | Path) -> Path:
    """Write voice-overridden transitions as a Parquet file (a demonstrations dataset).

    One column per :class:`OverrideTransition` field. Load with
    ``datasets.load_dataset("parquet", data_files=path)``.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = [f.name for f in fields(OverrideTransition)]
    dicts = [asdict(r) for r in rows]
    table = pa.table({c: [d[c] for d in dicts] for c in cols})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return atomic_write_bytes(path, sink.getvalue().to_pybytes())
