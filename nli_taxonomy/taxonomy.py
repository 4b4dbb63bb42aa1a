"""The taxonomy as data: load, validate and query the two-level instruction taxonomy (Table 1).

The TOML file shipped next to this module is the single source of truth for label names, their
order, and what each actionable subtype does to an agent. Everything else (classifier heads,
annotation buttons, the interpreter, the simulated coach) reads it through :func:`load_taxonomy`.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

DEFAULT_TAXONOMY_PATH = Path(__file__).with_name("taxonomy.toml")

_TOP_KEYS = {"name", "version", "defaults", "types", "environments", "safety", "keys"}
_TYPE_KEYS = {"id", "name", "description", "subtypes"}
_SUBTYPE_KEYS = {
    "id",
    "name",
    "description",
    "examples",
    "spoken",
    "implementation",
    "definition",
    "definition_examples",
}
_IMPL_KEYS = {"steer", "throttle_delta", "brake", "duration_s", "reward"}
_ACTION_KEYS = {"steer", "throttle_delta", "brake"}
_SAFETY_KEYS = {
    "min_confidence",
    "opposes",
    "max_opposing",
    "fallback",
    "heard_near_nats",
    "heard_at_least",
    "heard_support_nats",
}


class TaxonomyError(ValueError):
    """The taxonomy file is malformed; the message names the file, the key and the problem."""


@dataclass(frozen=True)
class Implementation:
    """What an actionable subtype does (Table 1, column 'Implementation').

    Action fields: ``steer`` is absolute in [-1, 1] (negative = left), ``throttle_delta`` is added
    to the current throttle, ``brake`` is absolute in [0, 1]; they hold for ``duration_s`` (t_d).
    A reward subtype sets ``reward`` (r_h) instead.
    """

    steer: float | None = None
    throttle_delta: float | None = None
    brake: float | None = None
    duration_s: float | None = None
    reward: float | None = None

    @property
    def is_action(self) -> bool:
        return any(getattr(self, k) is not None for k in _ACTION_KEYS)

    @property
    def is_reward(self) -> bool:
        return self.reward is not None

    def describe(self) -> str:
        """Human-readable form, e.g. ``steer = -0.2 for 1.0 s`` or ``r_h = 30``."""
        if self.is_reward:
            return f"r_h = {self.reward:g}"
        parts = []
        if self.steer is not None:
            parts.append(f"steer = {self.steer:g}")
        if self.throttle_delta is not None:
            parts.append(f"throttle {'+' if self.throttle_delta >= 0 else '-'}= {abs(self.throttle_delta):g}")
        if self.brake is not None:
            parts.append(f"brake = {self.brake:g}")
        if not parts:
            return "no-op"
        return ", ".join(parts) + (f" for {self.duration_s:g} s" if self.duration_s else "")


@dataclass(frozen=True)
class SafetyRule:
    """How much evidence a subtype's command needs, and what a doubtful one becomes (issue 12).

    A command the agent cannot take back (speeding up) must need more evidence than a cautious one:
    the interpreter acts on ``subtype`` only when its probability (fused over the recogniser's
    hypotheses) is at least ``min_confidence`` and the summed probability of the ``opposes``
    subtypes (for ``speed_up``: ``stop`` and ``slow_down``) is at most ``max_opposing``. Otherwise the
    command is doubtful and becomes ``fallback``'s command (``"none"``: a no-op).
    """

    min_confidence: float = 0.0
    opposes: tuple[str, ...] = ()
    max_opposing: float = 1.0
    fallback: str = "none"
    """another subtype id, or ``"none"``: a no-op (whether or not the taxonomy has a ``none`` subtype)"""
    heard_near_nats: float | None = None
    """Safety in the acoustics (issue 20): when a reading of this subtype scores within this many nats
    (natural-log units of the recogniser's likelihood) of the best reading, the command is at least
    ``heard_at_least``, whatever the best reading says. A "stop" heard as "start" still slows the car."""
    heard_at_least: str = "none"
    """The command a near reading of this subtype forces (a subtype id); see ``heard_near_nats``."""
    heard_support_nats: float | None = None
    """This subtype's command needs the audio to sound like one of its own ``spoken`` phrases: when the
    front end scored the phrases (short utterances), one of them must score within this many nats of
    the best reading; otherwise the command is doubtful and becomes ``fallback``. "Run" or "one"
    classified as speed-up, with no "go" or "faster" in the audio, does nothing."""


@dataclass(frozen=True)
class Subtype:
    id: str
    name: str
    type_id: str
    description: str = ""
    examples: tuple[str, ...] = ()
    spoken: tuple[str, ...] = ()
    """Short phrases a coach says alone for this subtype ("stop", "take a left"): the speech front end
    scores each against the audio (:mod:`corpus.speech.commands`), so a command the free decoding
    missed is still heard."""
    implementation: Implementation = field(default_factory=Implementation)
    definition: str = ""
    """The labelling rule for this subtype, where its boundary needs one (great vs good: corpus/DATA_CARD.md
    rule 7); empty when ``description`` says it all."""
    definition_examples: tuple[str, ...] = ()
    """Utterances that show the ``definition`` (not Table 1's: those are ``examples``)."""

    @property
    def actionable(self) -> bool:
        return self.implementation.is_action or self.implementation.is_reward


@dataclass(frozen=True)
class InstructionType:
    id: str
    name: str
    description: str
    subtypes: tuple[Subtype, ...]


@dataclass(frozen=True)
class KeySettings:
    """The file's ``[keys]`` table (:mod:`nli_taxonomy.keymap` turns it into the one keymap of every app)."""

    labels: str
    """the keys handed to the subtypes, one each, in file order"""
    commands: Mapping[str, str]
    """``{key: action}``: the apps' own keys (skip, undo, help...), never handed to a subtype"""


@dataclass(frozen=True)
class Taxonomy:
    """The loaded taxonomy. ``label_names`` is the classifier's label order (file order)."""

    name: str
    version: str
    types: tuple[InstructionType, ...]
    default_duration_s: float
    environments: Mapping[str, Mapping[str, Mapping[str, float]]] = field(default_factory=dict)
    source: str = str(DEFAULT_TAXONOMY_PATH)
    safety: Mapping[str, SafetyRule] = field(default_factory=dict)
    """Per-subtype :class:`SafetyRule` (the file's ``[safety]`` table); a subtype without one has none."""
    keys: KeySettings = field(default_factory=lambda: KeySettings("", {}))
    """the file's ``[keys]`` (a file without one uses the shipped file's)"""

    # --- queries -------------------------------------------------------------------------------
    @property
    def subtypes(self) -> tuple[Subtype, ...]:
        return tuple(s for t in self.types for s in t.subtypes)

    @property
    def label_names(self) -> list[str]:
        """Subtype ids in file order: the classifier's ``ClassLabel`` names."""
        return [s.id for s in self.subtypes]

    @property
    def type_names(self) -> list[str]:
        return [t.id for t in self.types]

    def subtype(self, subtype_id: str) -> Subtype:
        for s in self.subtypes:
            if s.id == subtype_id:
                return s
        raise KeyError(f"unknown subtype {subtype_id!r}; known: {', '.join(self.label_names)}")

    def type_of(self, subtype_id: str) -> str:
        return self.subtype(subtype_id).type_id

    def spoken_phrases(self) -> list[tuple[str, str]]:
        """``(phrase, subtype id)`` for every subtype's ``spoken`` phrases, in file order."""
        return [(p, s.id) for s in self.subtypes for p in s.spoken]

    def actionable_ids(self) -> list[str]:
        return [s.id for s in self.subtypes if s.actionable]

    def action_ids(self) -> list[str]:
        return [s.id for s in self.subtypes if s.implementation.is_action]

    def reward_ids(self) -> list[str]:
        return [s.id for s in self.subtypes if s.implementation.is_reward]

    def primary_label(self, labels: list[str] | tuple[str, ...]) -> str:
        """The label the plug-in acts on: the first actionable one, else the first given."""
        if not labels:
            raise ValueError("an utterance needs at least one label")
        for lab in labels:
            self.subtype(lab)
        for lab in labels:
            if self.subtype(lab).actionable:
                return lab
        return labels[0]

    # --- variants ------------------------------------------------------------------------------
    def for_environment(self, profile: str) -> "Taxonomy":
        """A copy with the ``[environments.<profile>]`` implementation overrides applied."""
        if profile not in self.environments:
            raise TaxonomyError(
                f"{self.source}: no environment profile {profile!r}; "
                f"known: {', '.join(sorted(self.environments)) or '(none)'}"
            )
        return self.with_overrides(self.environments[profile])

    def with_overrides(self, overrides: Mapping[str, Mapping[str, float]]) -> "Taxonomy":
        """A copy whose implementations have some fields replaced, e.g. ``{"turn_left": {"steer": -0.3}}``."""
        known = set(self.label_names)
        types = []
        for t in self.types:
            subs = []
            for s in t.subtypes:
                if s.id in overrides:
                    fields = dict(overrides[s.id])
                    _check_impl(fields, f"{self.source}: override for {s.id}")
                    s = replace(s, implementation=replace(s.implementation, **fields))
                subs.append(s)
            types.append(replace(t, subtypes=tuple(subs)))
        unknown = set(overrides) - known
        if unknown:
            raise TaxonomyError(f"{self.source}: override names unknown subtype(s) {sorted(unknown)}")
        return replace(self, types=tuple(types))


def _check_impl(impl: Mapping[str, Any], where: str) -> None:
    bad = set(impl) - _IMPL_KEYS
    if bad:
        raise TaxonomyError(f"{where}: unknown implementation key(s) {sorted(bad)}; allowed: {sorted(_IMPL_KEYS)}")
    for k, v in impl.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise TaxonomyError(f"{where}.{k}: expected a finite number, got {v!r}")
    if "steer" in impl and not -1.0 <= impl["steer"] <= 1.0:
        raise TaxonomyError(f"{where}.steer: must be in [-1, 1], got {impl['steer']}")
    if "brake" in impl and not 0.0 <= impl["brake"] <= 1.0:
        raise TaxonomyError(f"{where}.brake: must be in [0, 1], got {impl['brake']}")
    if "throttle_delta" in impl and not -1.0 <= impl["throttle_delta"] <= 1.0:
        raise TaxonomyError(f"{where}.throttle_delta: must be in [-1, 1], got {impl['throttle_delta']}")
    if "duration_s" in impl and impl["duration_s"] <= 0:
        raise TaxonomyError(f"{where}.duration_s: must be > 0, got {impl['duration_s']}")
    if "reward" in impl and (set(impl) & _ACTION_KEYS):
        raise TaxonomyError(f"{where}: a subtype is either an action or a reward, not both")


def _require(d: Mapping[str, Any], key: str, kind: type, where: str) -> Any:
    if key not in d:
        raise TaxonomyError(f"{where}: missing required key {key!r}")
    if not isinstance(d[key], kind):
        raise TaxonomyError(f"{where}.{key}: expected {kind.__name__}, got {type(d[key]).__name__}")
    return d[key]


def parse_taxonomy(data: Mapping[str, Any], source: str = "<taxonomy>") -> Taxonomy:
    """Validate a parsed taxonomy mapping and build a :class:`Taxonomy`."""
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise TaxonomyError(f"{source}: unknown top-level key(s) {sorted(unknown)}; allowed: {sorted(_TOP_KEYS)}")
    name = _require(data, "name", str, source)
    version = _require(data, "version", str, source)
    defaults = data.get("defaults", {})
    default_duration = float(defaults.get("duration_s", 1.0))
    if default_duration <= 0:
        raise TaxonomyError(f"{source}: defaults.duration_s must be > 0, got {default_duration}")
    raw_types = _require(data, "types", list, source)
    if not raw_types:
        raise TaxonomyError(f"{source}: 'types' is empty")
    seen: set[str] = set()
    types = []
    for i, rt in enumerate(raw_types):
        where = f"{source}: types[{i}]"
        if not isinstance(rt, dict):
            raise TaxonomyError(f"{where}: expected a table")
        bad = set(rt) - _TYPE_KEYS
        if bad:
            raise TaxonomyError(f"{where}: unknown key(s) {sorted(bad)}")
        tid = _require(rt, "id", str, where)
        where = f"{source}: type {tid!r}"
        subs = []
        for j, rs in enumerate(_require(rt, "subtypes", list, where)):
            swhere = f"{where} subtypes[{j}]"
            if not isinstance(rs, dict):
                raise TaxonomyError(f"{swhere}: expected a table")
            bad = set(rs) - _SUBTYPE_KEYS
            if bad:
                raise TaxonomyError(f"{swhere}: unknown key(s) {sorted(bad)}; allowed: {sorted(_SUBTYPE_KEYS)}")
            sid = _require(rs, "id", str, swhere)
            swhere = f"{where} subtype {sid!r}"
            if not sid.isidentifier() or sid != sid.lower():
                raise TaxonomyError(f"{swhere}: id must be a lowercase identifier")
            if sid in seen:
                raise TaxonomyError(f"{swhere}: duplicate subtype id")
            seen.add(sid)
            impl = dict(rs.get("implementation", {}))
            _check_impl(impl, f"{swhere}.implementation")
            if any(k in impl for k in _ACTION_KEYS):
                impl.setdefault("duration_s", default_duration)
            subs.append(
                Subtype(
                    id=sid,
                    name=_require(rs, "name", str, swhere),
                    type_id=tid,
                    description=rs.get("description", ""),
                    examples=tuple(rs.get("examples", ())),
                    spoken=_spoken(rs.get("spoken", []), swhere),
                    implementation=Implementation(**{k: float(v) for k, v in impl.items()}),
                    **_definition(rs, swhere),
                )
            )
        if not subs:
            raise TaxonomyError(f"{where}: has no subtypes")
        types.append(InstructionType(tid, _require(rt, "name", str, where), rt.get("description", ""), tuple(subs)))
    envs = data.get("environments", {})
    tax = Taxonomy(
        name,
        version,
        tuple(types),
        default_duration,
        envs,
        source,
        _parse_safety(data.get("safety", {}), seen, source),
        _parse_keys(data["keys"] if "keys" in data else _shipped_keys(), len(seen), source),
    )
    for profile, over in envs.items():  # validate profiles eagerly, so a typo fails at load time
        if not isinstance(over, dict):
            raise TaxonomyError(f"{source}: environments.{profile}: expected a table")
        tax.with_overrides(over)
    return tax


@lru_cache(maxsize=1)
def _shipped_keys() -> dict[str, Any]:
    """The shipped file's ``[keys]`` table: the keys of a taxonomy file that has none."""
    return tomllib.loads(DEFAULT_TAXONOMY_PATH.read_text(encoding="utf-8"))["keys"]


def _parse_keys(raw: Any, n_subtypes: int, source: str) -> KeySettings:
    """``[keys]``: single lowercase keys (the web app lower-cases what is typed), none listed twice, none both a
    label key and a command key, and enough label keys for every subtype."""
    where = f"{source}: keys"
    if not isinstance(raw, dict) or set(raw) != {"labels", "commands"}:
        raise TaxonomyError(
            f"{where}: expected a table with 'labels' (a string of keys) and 'commands' (a table of key = action)"
        )
    labels, commands = raw["labels"], raw["commands"]
    if (
        not isinstance(labels, str)
        or not isinstance(commands, dict)
        or not all(isinstance(v, str) for v in commands.values())
    ):
        raise TaxonomyError(f"{where}: labels must be a string, commands a table of key = action")
    for k in [*labels, *commands]:
        if len(k) != 1 or k != k.lower() or k.isspace():
            raise TaxonomyError(f"{where}: {k!r} is not one lowercase key")
    twice = sorted({k for k in labels if labels.count(k) > 1} | (set(labels) & set(commands)))
    if twice:
        raise TaxonomyError(f"{where}: key(s) {twice} taken twice (a key is one label or one command)")
    if len(labels) < n_subtypes:
        raise TaxonomyError(f"{where}: {n_subtypes} subtypes but only {len(labels)} label keys")
    return KeySettings(labels, dict(commands))


def _definition(rs: Mapping[str, Any], where: str) -> dict[str, Any]:
    """A subtype's ``definition`` (a non-empty string) and ``definition_examples`` (distinct non-empty
    utterances, only with a definition)."""
    text = rs.get("definition", "")
    examples = rs.get("definition_examples", [])
    if not isinstance(text, str) or ("definition" in rs and not text.strip()):
        raise TaxonomyError(f"{where}.definition: expected a non-empty string, got {text!r}")
    if not isinstance(examples, list) or any(not isinstance(e, str) or not e.strip() for e in examples):
        raise TaxonomyError(f"{where}.definition_examples: expected a list of non-empty strings, got {examples!r}")
    if examples and not text:
        raise TaxonomyError(f"{where}.definition_examples: given without a 'definition'")
    if len(set(examples)) != len(examples):
        raise TaxonomyError(f"{where}.definition_examples: an example is listed twice")
    return {"definition": " ".join(text.split()), "definition_examples": tuple(e.strip() for e in examples)}


def _spoken(raw: Any, where: str) -> tuple[str, ...]:
    """A subtype's ``spoken`` phrases: short, lowercase words (the front end adds case and punctuation)."""
    if not isinstance(raw, list) or any(not isinstance(p, str) for p in raw):
        raise TaxonomyError(f"{where}.spoken: expected a list of phrases, got {raw!r}")
    out = []
    for p in raw:
        words = p.split()
        if not words or len(words) > 4 or p != p.lower() or not all(w.replace("'", "").isalpha() for w in words):
            raise TaxonomyError(f"{where}.spoken: {p!r} is not a short phrase (1-4 lowercase words, letters only)")
        out.append(" ".join(words))
    if len(set(out)) != len(out):
        raise TaxonomyError(f"{where}.spoken: a phrase is listed twice")
    return tuple(out)


def _parse_safety(raw: Any, ids: set[str], source: str) -> dict[str, SafetyRule]:
    """``[safety]``: one inline table per subtype id; every name it mentions must be a subtype."""
    if not isinstance(raw, dict):
        raise TaxonomyError(f"{source}: safety: expected a table of subtype rules")
    rules: dict[str, SafetyRule] = {}
    for sid, r in raw.items():
        where = f"{source}: safety.{sid}"
        if sid not in ids:
            raise TaxonomyError(f"{where}: {sid!r} is not a subtype of this taxonomy")
        if not isinstance(r, dict):
            raise TaxonomyError(f'{where}: expected a table like {{ min_confidence = 0.9, fallback = "none" }}')
        bad = set(r) - _SAFETY_KEYS
        if bad:
            raise TaxonomyError(f"{where}: unknown key(s) {sorted(bad)}; allowed: {sorted(_SAFETY_KEYS)}")
        for k in ("min_confidence", "max_opposing"):
            if k in r and (
                isinstance(r[k], bool) or not isinstance(r[k], (int, float)) or not 0.0 <= float(r[k]) <= 1.0
            ):
                raise TaxonomyError(f"{where}.{k}: expected a number in [0, 1], got {r[k]!r}")
        opposes = r.get("opposes", [])
        if not isinstance(opposes, list) or any(not isinstance(o, str) or o not in ids for o in opposes):
            raise TaxonomyError(f"{where}.opposes: expected a list of subtype ids, got {opposes!r}")
        fallback = r.get("fallback", "none")
        if not isinstance(fallback, str) or (fallback != "none" and (fallback not in ids or fallback == sid)):
            raise TaxonomyError(f'{where}.fallback: expected another subtype id ("none" for a no-op), got {fallback!r}')
        for k in ("heard_near_nats", "heard_support_nats"):
            if k in r and (
                isinstance(r[k], bool) or not isinstance(r[k], (int, float)) or not 0.0 <= float(r[k]) <= 50.0
            ):
                raise TaxonomyError(f"{where}.{k}: expected a number of nats in [0, 50], got {r[k]!r}")
        at_least = r.get("heard_at_least", "none")
        if ("heard_near_nats" in r) != ("heard_at_least" in r):
            raise TaxonomyError(f"{where}: heard_near_nats and heard_at_least go together")
        if not isinstance(at_least, str) or (at_least != "none" and at_least not in ids):
            raise TaxonomyError(f"{where}.heard_at_least: expected a subtype id, got {at_least!r}")
        rules[sid] = SafetyRule(
            float(r.get("min_confidence", 0.0)),
            tuple(opposes),
            float(r.get("max_opposing", 1.0)),
            fallback,
            float(r["heard_near_nats"]) if "heard_near_nats" in r else None,
            at_least,
            float(r["heard_support_nats"]) if "heard_support_nats" in r else None,
        )
    for sid, rule in rules.items():  # a fallback chain must end: stop -> slow_down -> none, never a loop
        chain, cur = [sid], rule.fallback
        while cur in rules:
            if cur in chain:
                raise TaxonomyError(f"{source}: safety: fallback loop {' -> '.join(chain + [cur])}")
            chain.append(cur)
            cur = rules[cur].fallback
    return rules


def load_taxonomy(path: str | Path | None = None, profile: str | None = None) -> Taxonomy:
    """Load and validate a taxonomy file (default: the one shipped with nli-coach).

    >>> tax = load_taxonomy()
    >>> tax.subtype("turn_left").implementation.steer
    -0.2
    """
    tax = _load_cached(str(Path(path).resolve()) if path else str(DEFAULT_TAXONOMY_PATH))
    return tax.for_environment(profile) if profile else tax


@lru_cache(maxsize=8)
def _load_cached(path: str) -> Taxonomy:
    p = Path(path)
    if not p.is_file():
        raise TaxonomyError(f"{p}: taxonomy file not found")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise TaxonomyError(f"{p}: not valid TOML: {e}") from None
    return parse_taxonomy(data, source=str(p))
