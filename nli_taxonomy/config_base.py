"""One way to configure (issue 22, item 3): the base every config dataclass of the toolkit derives from.

A config class is a ``@dataclass`` (frozen or not) that also derives from :class:`ConfigBase`. It documents
each field with the string literal right after it (the docstring ``nli ... --help`` shows, see
:mod:`nli_taxonomy.cli_options`) and gets:

* :meth:`ConfigBase.to_dict`: JSON-shaped (tuples -> lists, nested configs -> dicts, paths -> strings);
* :meth:`ConfigBase.from_dict`: the inverse, checked: unknown keys are refused naming the class, the key and
  the known keys; every value's type is checked against the field's annotation, named by the file (or the
  class) and the key (``paper.toml: ppo.num_steps: expected int, got float 256.0``); lists become tuples where
  a tuple is declared, ints floats where a float is, nested tables nested configs;
* :meth:`ConfigBase.save` / :meth:`ConfigBase.load`: the same as a ``.json`` or ``.toml`` file (written
  atomically with :mod:`nli_taxonomy.atomic`); every load error names the file;
* :meth:`ConfigBase.validate`: the class's own checks, run by ``__post_init__`` on every construction. A
  ``ValueError`` raised there becomes a :class:`ConfigError` (still a ``ValueError``) whose message names the
  class: ``TranscribeConfig.workers must be >= 1, got 0``; :meth:`ConfigBase.fail` writes one directly.

A class that renamed or regrouped fields accepts the old keys by overriding :meth:`ConfigBase.migrate`
(called by :meth:`from_dict` before anything is checked).

>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Demo(ConfigBase):
...     size: int = 2
...     \"\"\"how many\"\"\"
...     names: tuple[str, ...] = ("a",)
...     def validate(self) -> None:
...         if self.size < 1:
...             raise self.fail("size", f"must be >= 1, got {self.size}")
>>> Demo().to_dict()
{'size': 2, 'names': ['a']}
>>> Demo.from_dict({"size": 3, "names": ["b", "c"]})
Demo(size=3, names=('b', 'c'))
>>> Demo.from_dict({"colour": 1})
Traceback (most recent call last):
...
nli_taxonomy.config_base.ConfigError: unknown key(s) ['colour'] for Demo; known keys: ['names', 'size']
>>> Demo(size=0)
Traceback (most recent call last):
...
nli_taxonomy.config_base.ConfigError: Demo.size: must be >= 1, got 0
"""

from __future__ import annotations

import dataclasses
import enum
import json
import os
import re
import sys
import types
import typing
from functools import lru_cache
from pathlib import Path, PurePath
from typing import Any, TypeVar

__all__ = ["ConfigBase", "ConfigError", "read_config_file", "config_classes"]

C = TypeVar("C", bound="ConfigBase")


class ConfigError(ValueError):
    """A config value, key or file is wrong; the message names the class (or the file) and the field."""


class ConfigBase:
    """Mixin for config dataclasses: ``to_dict`` / ``from_dict`` / ``save`` / ``load`` and a ``validate`` hook.

    Derive *and* decorate: ``@dataclass(frozen=True) class XConfig(ConfigBase): ...``. It adds no fields
    and no ``__init__``, so a field's name, default and meaning are the dataclass's alone.
    """

    # -------------------------------------------------------------------------------- validation
    def __post_init__(self) -> None:
        try:
            self.validate()
        except ConfigError:
            raise
        except ValueError as e:
            if type(e) is not ValueError:  # a named error of its own (e.g. an unknown method): as it is
                raise
            raise ConfigError(_qualify(type(self), str(e))) from None

    def validate(self) -> None:
        """The class's own checks (ranges, choices, fields that go together); raise ``ValueError`` or
        ``raise self.fail(field, problem)``. Runs on every construction. Subclasses call ``super().validate()``."""

    @classmethod
    def fail(cls, field: str, problem: str) -> ConfigError:
        """``ConfigError("Class.field: problem")``, to raise: ``raise self.fail("workers", "must be >= 1")``."""
        return ConfigError(f"{cls.__name__}.{field}: {problem}")

    # -------------------------------------------------------------------------------- dicts
    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON-shaped data: tuples -> lists, nested configs (dataclasses) -> dicts, paths -> str."""
        return {f.name: _plain(getattr(self, f.name)) for f in dataclasses.fields(self)}  # type: ignore[arg-type]

    @classmethod
    def migrate(cls, d: dict[str, Any]) -> dict[str, Any]:
        """Old keys -> today's, before :meth:`from_dict` checks anything (override when fields move)."""
        return d

    @classmethod
    def from_dict(cls: type[C], d: Any, where: str | None = None) -> C:
        """Build from ``to_dict``'s shape (a parsed TOML/JSON table). ``where`` (a file, a table) starts every
        error message. Unknown keys, missing required fields and wrongly typed values are refused, all named."""
        at = f"{where}: " if where else ""
        if not isinstance(d, dict):
            raise ConfigError(f"{at}expected a table of {cls.__name__} fields, got {type(d).__name__} {d!r}")
        errors: list[str] = []
        values = _build(cls, d, "", errors, at)
        if errors:
            raise ConfigError((at or f"{cls.__name__}: ") + "; ".join(errors))
        try:
            return cls(**values)
        except ValueError as e:
            raise ConfigError(f"{at}{e}") from None

    def check_types(self, skip: tuple[str, ...] = ()) -> None:
        """Each field holds what its annotation says (for classes that check this on construction too)."""
        hints = _hints(type(self))
        errors = [
            f"{type(self).__name__}.{f.name}: expected {_type_name(hints[f.name])}, got {type(v).__name__} {v!r}"
            for f in dataclasses.fields(self)
            if f.name not in skip and f.name in hints  # type: ignore[arg-type]
            for v in (getattr(self, f.name),)
            if not _type_ok(v, hints[f.name])
        ]
        if errors:
            raise ConfigError("; ".join(errors))

    # -------------------------------------------------------------------------------- files
    def save(self, path: str | os.PathLike) -> Path:
        """Write the config to ``path`` atomically: ``.json`` (indented) or ``.toml``; returns the path."""
        from nli_taxonomy.atomic import atomic_write_json, atomic_write_text

        p = Path(path)
        if p.suffix == ".json":
            return atomic_write_json(p, self.to_dict())
        if p.suffix == ".toml":
            return atomic_write_text(p, _toml(_toml_ready(self), type(self).__name__))
        raise ConfigError(f"{p}: a config file must end in .toml or .json")

    @classmethod
    def load(cls: type[C], path: str | os.PathLike) -> C:
        """Read a ``.json`` or ``.toml`` file written by :meth:`save` (or by hand); every error names the file."""
        p = Path(path)
        return cls.from_dict(read_config_file(p), where=str(p))


def read_config_file(path: str | os.PathLike) -> Any:
    """The data of a ``.toml`` or ``.json`` config file; every error names the file."""
    p = Path(path)
    if p.suffix not in (".toml", ".json"):
        raise ConfigError(f"{p}: a config file must end in .toml or .json")
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    text = p.read_text(encoding="utf-8")
    if p.suffix == ".toml":
        import tomllib

        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{p}: not valid TOML: {e}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{p}: not valid JSON: {e}") from None


def config_classes(cls: type = ConfigBase) -> list[type]:
    """Every imported config dataclass deriving from ``cls`` (for tests: import the modules first)."""
    out, todo = [], list(cls.__subclasses__())
    while todo:
        c = todo.pop()
        todo.extend(c.__subclasses__())
        if dataclasses.is_dataclass(c) and c not in out:
            out.append(c)
    return sorted(out, key=lambda c: (c.__module__, c.__qualname__))


# ------------------------------------------------------------------------------------------------
# The pieces
# ------------------------------------------------------------------------------------------------
def _qualify(cls: type, msg: str) -> str:
    """A validation message with the class's name in front: ``Cls.field ...`` when it starts with a field's
    name, ``Cls: ...`` otherwise; unchanged when it names the class already or starts with a CLI option
    (``--stt: unknown engine``: a config a command builds from its options speaks in their names)."""
    name = cls.__name__
    if msg.startswith((name, "--")):  # names the class already, or a CLI option (``nli live``'s words)
        return msg
    m = re.match(r"[A-Za-z_]\w*", msg)
    if m and m.group() in {f.name for f in dataclasses.fields(cls)} and msg[m.end() : m.end() + 1] in (" ", ":", "."):
        return f"{name}.{msg}"
    return f"{name}: {msg}"


def _plain(v: Any) -> Any:
    if isinstance(v, ConfigBase):
        return v.to_dict()
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, PurePath):
        return str(v)
    if isinstance(v, enum.Enum):
        return v.value
    return v


@lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    """The fields' annotations as types; one that cannot be resolved (a ``TYPE_CHECKING`` name) is ``Any``."""
    try:
        return typing.get_type_hints(cls)
    except Exception:  # resolve field by field
        out: dict[str, Any] = {}
        for klass in reversed(cls.__mro__):
            ns = vars(sys.modules.get(klass.__module__, object()))
            for k, a in getattr(klass, "__annotations__", {}).items():
                try:
                    out[k] = eval(a, dict(ns)) if isinstance(a, str) else a
                except Exception:
                    out[k] = Any
        return out


def _type_name(t: Any) -> str:
    origin = typing.get_origin(t)
    if origin in (typing.Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _type_name(a) for a in typing.get_args(t))
    if origin in (list, tuple):
        args = typing.get_args(t)
        inner = _type_name(args[0]) if args else "value"
        return f"a list of {inner}" + (f" ({len(args)} values)" if origin is tuple and Ellipsis not in args else "")
    if origin is typing.Literal:
        return " or ".join(repr(a) for a in typing.get_args(t))
    return getattr(t, "__name__", str(t))


def _type_ok(v: Any, t: Any) -> bool:
    origin = typing.get_origin(t)
    if t is Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(v, a) for a in typing.get_args(t))
    if origin is typing.Literal:
        return v in typing.get_args(t)
    if t is type(None):
        return v is None
    if t is bool:
        return isinstance(v, bool)
    if t is int:
        return isinstance(v, int) and not isinstance(v, bool)
    if t is float:
        return isinstance(v, (int, float)) and not isinstance(v, bool)
    if t is str:
        return isinstance(v, str)
    if origin is list:
        (a,) = typing.get_args(t) or (Any,)
        return isinstance(v, list) and all(_type_ok(x, a) for x in v)
    if origin is tuple:
        args = typing.get_args(t)
        if not isinstance(v, (list, tuple)):
            return False
        if not args or (len(args) == 2 and args[1] is Ellipsis):
            return all(_type_ok(x, args[0]) for x in v) if args else True
        return len(v) == len(args) and all(_type_ok(x, a) for x, a in zip(v, args))
    if origin is dict or t is dict:
        return isinstance(v, dict)
    if isinstance(t, type) and issubclass(t, PurePath):
        return isinstance(v, (str, PurePath))
    if isinstance(t, type):
        return isinstance(v, t)
    return True  # a hint not modelled here: the class's own validate decides


def _sub_config(t: Any) -> type | None:
    """The dataclass a field holds (``X`` or ``X | None``), or None."""
    cands = (
        [a for a in typing.get_args(t) if a is not type(None)]
        if typing.get_origin(t) in (typing.Union, types.UnionType)
        else [t]
    )
    return cands[0] if len(cands) == 1 and isinstance(cands[0], type) and dataclasses.is_dataclass(cands[0]) else None


def _coerce(v: Any, t: Any) -> Any:
    """ints where floats are declared -> float; lists where tuples are -> tuple; str where a path is -> Path."""
    if isinstance(v, bool) or v is None:
        return v
    origin = typing.get_origin(t)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(t) if a is not type(None)]
        return _coerce(v, args[0]) if len(args) == 1 else v
    if t is float and isinstance(v, int):
        return float(v)
    if isinstance(t, type) and issubclass(t, PurePath) and isinstance(v, str):
        return t(v)
    if origin is tuple and isinstance(v, (list, tuple)):
        args = typing.get_args(t)
        each = [args[0]] * len(v) if len(args) == 2 and args[1] is Ellipsis else list(args) or [Any] * len(v)
        return tuple(_coerce(x, a) for x, a in zip(v, each))
    if origin is list and isinstance(v, list):
        (a,) = typing.get_args(t) or (Any,)
        return [_coerce(x, a) for x in v]
    return v


def _build(cls: type, d: dict, path: str, errors: list[str], at: str) -> dict[str, Any]:
    """``d``'s values for ``cls(**...)``: checked (errors appended, named ``path.key``; ``path`` is '' at the
    top) and converted."""

    def key(k: str) -> str:
        return f"{path}.{k}" if path else k

    if hasattr(cls, "migrate"):
        d = cls.migrate(dict(d))
    flds = {f.name: f for f in dataclasses.fields(cls) if f.init}
    bad = sorted(set(d) - set(flds), key=str)
    if bad:
        inside = f" in {path!r}" if path else ""
        raise ConfigError(f"{at}unknown key(s) {bad}{inside} for {cls.__name__}; known keys: {sorted(flds)}")
    missing = [
        k
        for k, f in flds.items()
        if k not in d and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        errors.append(f"{path + ': ' if path else ''}missing key(s) {missing}")
    hints = _hints(cls)
    out: dict[str, Any] = {}
    for k, v in d.items():
        t = hints.get(k, Any)
        sub = _sub_config(t)
        if sub is not None and v is not None:
            if not isinstance(v, dict):
                if not isinstance(v, sub):
                    errors.append(f"{key(k)}: expected a table of {sub.__name__} fields, got {type(v).__name__} {v!r}")
                out[k] = v
                continue
            n = len(errors)
            sub_values = _build(sub, v, key(k), errors, at)
            if len(errors) == n:
                try:
                    out[k] = sub(**sub_values)
                except ValueError as e:
                    errors.append(f"{key(k)}: {e}")
            continue
        if not _type_ok(v, t):
            errors.append(f"{key(k)}: expected {_type_name(t)}, got {type(v).__name__} {v!r}")
            continue
        out[k] = _coerce(v, t)
    return out


# ------------------------------------------------------------------------------------------------
# TOML out (tomllib only reads): what to_dict gives, nested tables for nested configs
# ------------------------------------------------------------------------------------------------
def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v or v in (float("inf"), float("-inf")):
            return "nan" if v != v else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x, where) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x, f'{where}.{k}')}" for k, x in v.items()) + "}"
    if v is None:
        raise ConfigError(f"{where}: TOML has no null; save this config as .json")
    raise ConfigError(f"{where}: cannot be written as TOML: {type(v).__name__}")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _toml_ready(cfg: Any) -> dict[str, Any]:
    """``cfg.to_dict()`` less the ``None`` values of fields whose default is ``None`` (loading gives them back);
    another ``None`` stays, and :func:`_toml` refuses it."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if v is None and f.default is None:
            continue
        out[f.name] = _toml_ready(v) if dataclasses.is_dataclass(v) and not isinstance(v, type) else _plain(v)
    return out


def _toml(d: dict[str, Any], where: str, table: str = "") -> str:
    """``d`` as TOML: its plain values first, then one ``[table]`` per nested (non-empty) dict. TOML has no
    null: a ``None`` value is refused, naming the field (save that config as ``.json``)."""
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict) and v:
            tables.append((k, v))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v, f'{where}.{k}')}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in tables:
        name = f"{table}.{_toml_key(k)}" if table else _toml_key(k)
        out += f"\n[{name}]\n" + _toml(v, f"{where}.{k}", name)
    return out
