"""What the plug-in hands an agent: an :class:`Instruction` carrying one command.

A command is an :class:`ActionOverride` (replace the sampled action for ``duration_s``), a
:class:`VoiceReward` (the paper's r_h), or a :class:`NoOp` with the reason nothing is done.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Union

import numpy as np

from nli_taxonomy.taxonomy import Taxonomy


ACTION_LOW = np.array([-1.0, 0.0, 0.0])
"""The paper's action box ``[steer, throttle, brake]``: steer in [-1, 1], throttle and brake in [0, 1]."""
ACTION_HIGH = np.array([1.0, 1.0, 1.0])


@dataclass(frozen=True)
class ActionOverride:
    """Replace the agent's action ``[steer, throttle, brake]`` for ``duration_s`` seconds.

    ``steer`` and ``brake`` are absolute; ``throttle_delta`` is added to the agent's own throttle
    (Table 1: ``throttle += 0.15``). Fields left ``None`` keep the agent's value.

    This is the one override rule of the toolkit: :meth:`human_action` gives a_h as an agent learns
    from it, :meth:`apply` the action the car executes; ``apply(clip(a)) == clip(human_action(a))``.
    """

    steer: float | None
    throttle_delta: float | None
    brake: float | None
    duration_s: float
    kind: str = field(default="action", init=False)

    @property
    def commanded(self) -> tuple[bool, bool, bool]:
        """Which of ``[steer, throttle, brake]`` this command sets (a brake also closes the throttle)."""
        return (
            self.steer is not None,
            self.throttle_delta is not None or (self.brake or 0.0) > 0,
            self.brake is not None,
        )

    def human_action(self, action: np.ndarray) -> np.ndarray:
        """a_h: the agent's action with the commanded components replaced (Algorithm 1, line 8).

        Uncommanded components keep the agent's raw, unclipped sample: replacing them by their
        clipped values would teach a Gaussian policy to put its mean on the box edge (brake = 0
        exactly), which slowly makes it brake. Commanded components are inside the box.

        >>> ActionOverride(steer=-0.2, throttle_delta=None, brake=None, duration_s=1.0).human_action(np.array([0.5, 0.3, -0.1]))
        array([-0.2,  0.3, -0.1])
        """
        raw = np.asarray(action, dtype=np.float64).reshape(-1)
        if raw.shape != (3,):
            raise ValueError(f"expected an action [steer, throttle, brake] of shape (3,), got {np.shape(action)}")
        a = raw.copy()
        if self.steer is not None:
            a[0] = np.clip(self.steer, ACTION_LOW[0], ACTION_HIGH[0])
        if self.throttle_delta is not None:
            a[1] = np.clip(
                np.clip(raw[1], ACTION_LOW[1], ACTION_HIGH[1]) + self.throttle_delta, ACTION_LOW[1], ACTION_HIGH[1]
            )
        if self.brake is not None:
            a[2] = np.clip(self.brake, ACTION_LOW[2], ACTION_HIGH[2])
            if self.brake > 0:
                a[1] = min(raw[1], 0.0)  # braking with the throttle open is never what a coach means by "stop"
        return a

    def apply(self, action: np.ndarray) -> np.ndarray:
        """The action the car executes: :meth:`human_action`, clipped to the action box.

        >>> ActionOverride(steer=-0.2, throttle_delta=None, brake=None, duration_s=1.0).apply(np.array([0.5, 0.3, 0.0]))
        array([-0.2,  0.3,  0. ])
        """
        return np.clip(self.human_action(action), ACTION_LOW, ACTION_HIGH)


@dataclass(frozen=True)
class VoiceReward:
    """The voice reward r_h, applied to the state the coach was reacting to."""

    reward: float
    kind: str = field(default="reward", init=False)


@dataclass(frozen=True)
class NoOp:
    """Nothing to do, and why (``"abstained: confidence 0.41 < 0.60"``, ``"empty input"``, ...)."""

    reason: str
    kind: str = field(default="noop", init=False)


Command = Union[ActionOverride, VoiceReward, NoOp]


@dataclass(frozen=True)
class Instruction:
    """One interpreted utterance.

    ``subtype`` is the label the plug-in acts on (the actionable one when an utterance carries
    several, e.g. Stop + Causal); ``labels`` lists every label above the multi-label threshold.
    ``type``/``subtype`` are ``None`` when the input was rejected before classification.
    """

    text: str
    type: str | None
    subtype: str | None
    confidence: float
    command: Command
    labels: tuple[str, ...] = ()
    scores: dict[str, float] = field(default_factory=dict)
    then: tuple[ActionOverride, ...] = ()
    """Later commands of a compound instruction, in order ("go straight, then turn right": the
    turn), each applied when the one before it has run its ``duration_s``."""
    heard: Any = None
    """The :class:`~nli_taxonomy.heard.Heard` readings this came from (``None`` for typed text)."""

    @property
    def is_noop(self) -> bool:
        return isinstance(self.command, NoOp)

    @property
    def sequence(self) -> tuple[Command, ...]:
        """Every command in the order the agent should carry them out: ``command`` then ``then``."""
        return (self.command, *self.then)

    @classmethod
    def certain(cls, taxonomy: Taxonomy, subtype: str, text: str) -> "Instruction":
        """A subtype given outright, not read from words (the oracle coach, a key press): confidence 1, the
        taxonomy's command for it, and the subtype as its only label."""
        return cls(
            text=text,
            type=taxonomy.type_of(subtype),
            subtype=subtype,
            confidence=1.0,
            command=command_for(taxonomy, subtype),
            labels=(subtype,),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form: ``type``, ``subtype``, ``confidence``, ``labels``, ``command``."""
        d = asdict(self)
        d["labels"] = list(self.labels)
        d["confidence"] = round(float(self.confidence), 6)
        d["scores"] = {k: round(float(v), 6) for k, v in self.scores.items()}
        d["then"] = [asdict(c) for c in self.then]
        d["heard"] = self.heard.to_dict() if self.heard is not None else None
        return d


def command_for(taxonomy: Taxonomy, subtype_id: str) -> Command:
    """The command the taxonomy assigns to a subtype (no-op for Reasoning, State and None)."""
    impl = taxonomy.subtype(subtype_id).implementation
    if impl.is_action:
        return ActionOverride(
            steer=impl.steer,
            throttle_delta=impl.throttle_delta,
            brake=impl.brake,
            duration_s=impl.duration_s if impl.duration_s is not None else taxonomy.default_duration_s,
        )
    if impl.is_reward:
        return VoiceReward(reward=float(impl.reward))
    return NoOp(reason=f"{subtype_id} is not actionable ({taxonomy.type_of(subtype_id)})")
