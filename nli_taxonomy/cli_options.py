"""Typer options whose default and help text come from a dataclass field (one place for both).

A config dataclass in this project documents each field with the string literal right after it::

    total_timesteps: int = 12_288
    \"\"\"env-step budget per run (the same for every method)\"\"\"

:func:`field_option` turns such a field into a Typer option: the default is the field's default, the help
text its docstring. Both are read from the module's *source* with :mod:`ast` (cached; the module is not
imported), so ``nli --help`` stays light even when the dataclass lives next to torch or gymnasium code.

Two kinds of option:

* ``field_option(TARGET, "seed", "--seed")``: default = the field's default (``nli live``, whose options
  build a :class:`~rl_eval.live.session.LiveConfig`);
* ``field_option(TARGET, "total_timesteps", "--steps", override=True)``: default ``None`` = "keep the
  value of the config file"; the help names the field and its built-in default (``nli rl compare``,
  whose options override a config file).

Every option made here remembers where it came from (``.field_source``), so a test can check each CLI
default against the real dataclass default.
"""

from __future__ import annotations

import ast
import importlib.util
import inspect
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import typer

MISSING: Any = type("MISSING", (), {"__repr__": lambda self: "MISSING"})()
"""a field without a (literal) default"""


@dataclass(frozen=True)
class FieldDoc:
    name: str
    default: Any
    """the declared default (``MISSING`` when it is not a literal, e.g. ``default_factory=PPOConfig``)"""
    help: str
    """the field's docstring, on one line ('' when it has none)"""


@dataclass(frozen=True)
class FieldSource:
    """Where a CLI option's default and help come from."""

    target: str
    """``module:Class`` (a dataclass) or ``module:function`` (a parameter default)"""
    name: str
    override: bool = False
    """True: the option defaults to None (keep the config's value)"""
    cli_default: Any = MISSING
    """set when the CLI deliberately uses another default than the field (listed, never silent)"""


def _module_file(module: str) -> Path:
    """The source file of ``module``, found from its top-level package alone (importing ``a.b.c`` with
    importlib would import ``a.b`` first, and ``rl_eval.envs`` imports gymnasium)."""
    top, *rest = module.split(".")
    spec = importlib.util.find_spec(top)
    if spec is None:
        raise ValueError(f"cli_options: module {module!r} not found")
    if not rest:
        return Path(spec.origin)
    base = Path(list(spec.submodule_search_locations)[0]).joinpath(*rest)
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    raise ValueError(f"cli_options: module {module!r} not found (looked for {base}.py)")


@lru_cache(maxsize=None)
def _module_ast(module: str) -> ast.Module:
    path = _module_file(module)
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _split(target: str) -> tuple[str, str]:
    module, _, name = target.partition(":")
    if not name:
        raise ValueError(f"cli_options: target must be 'module:Name', got {target!r}")
    return module, name


def _literal(node: ast.AST | None) -> Any:
    """A default expression as a value: a literal, ``field(default=...)`` or ``field(default_factory=lambda: ...)``."""
    if node is None:
        return MISSING
    try:
        return ast.literal_eval(node)
    except (ValueError, SyntaxError, TypeError):
        pass
    if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "field":
        for kw in node.keywords:
            if kw.arg == "default":
                return _literal(kw.value)
            if kw.arg == "default_factory" and isinstance(kw.value, ast.Lambda):
                return _literal(kw.value.body)
    return MISSING


def _one_line(doc: str) -> str:
    """A docstring on one line, its reST markup (``code``, :class:`~a.b.Name`) as plain text for ``--help``."""
    import re

    text = " ".join(inspect.cleandoc(doc).split())
    text = re.sub(r":[a-z]+:`~?(?:[\w.]+\.)?([\w]+)`", r"\1", text)
    return text.replace("``", "")


@lru_cache(maxsize=None)
def dataclass_fields(target: str) -> dict[str, FieldDoc]:
    """``{field: FieldDoc}`` of the dataclass ``module:Class``, from its source; fields inherited from a base
    class (defined in the module or imported into it by name) come first, as in :func:`dataclasses.fields`,
    and a field the class redeclares takes its default and docstring from there."""
    module, cls = _split(target)
    node = next((n for n in _module_ast(module).body if isinstance(n, ast.ClassDef) and n.name == cls), None)
    if node is None:
        raise ValueError(f"cli_options: no class {cls!r} in {module}")
    out: dict[str, FieldDoc] = {}
    for base in reversed(node.bases):  # the MRO's order for single and simple multiple inheritance
        base_target = _class_target(module, base.id) if isinstance(base, ast.Name) else None
        if base_target is not None:
            inherited = dataclass_fields(base_target)
            out.update({k: v for k, v in inherited.items() if k not in out})
    body = node.body
    for i, st in enumerate(body):
        if isinstance(st, ast.AnnAssign) and isinstance(st.target, ast.Name):
            nxt = body[i + 1] if i + 1 < len(body) else None
            doc = ""
            if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
                doc = _one_line(nxt.value.value)
            value = _literal(st.value)
            if value is MISSING and isinstance(st.value, ast.Name):  # a named constant, e.g. BUNDLED_MINILM
                value = _named_constant(module, st.value.id)
            out[st.target.id] = FieldDoc(st.target.id, value, doc)
    return out


def _class_target(module: str, name: str) -> str | None:
    """``module:name`` for a class defined in ``module``, ``other:name`` for one imported with
    ``from other import name``; None for anything else (a builtin, ``Enum``, a name from outside the project)."""
    tree = _module_ast(module)
    if any(isinstance(n, ast.ClassDef) and n.name == name for n in tree.body):
        return f"{module}:{name}"
    for st in tree.body:
        if isinstance(st, ast.ImportFrom) and st.module and st.level == 0:
            for alias in st.names:
                if (alias.asname or alias.name) == name:
                    try:
                        _module_file(st.module)
                    except ValueError:
                        return None
                    return f"{st.module}:{alias.name}"
    return None


def _named_constant(module: str, name: str) -> Any:
    """A constant used by name: defined in ``module`` or imported into it with ``from X import name``."""
    try:
        return module_constant(module, name)
    except ValueError:
        pass
    for st in _module_ast(module).body:
        if isinstance(st, ast.ImportFrom) and st.module and st.level == 0:
            for alias in st.names:
                if (alias.asname or alias.name) == name:
                    try:
                        return module_constant(st.module, alias.name)
                    except ValueError:
                        return MISSING
    return MISSING


@lru_cache(maxsize=None)
def parameter_default(target: str, name: str) -> Any:
    """The default of parameter ``name`` of the function ``module:function``, from its source."""
    module, fn = _split(target)
    node = next((n for n in _module_ast(module).body if isinstance(n, ast.FunctionDef) and n.name == fn), None)
    if node is None:
        raise ValueError(f"cli_options: no function {fn!r} in {module}")
    a = node.args
    positional = a.posonlyargs + a.args
    defaults = dict(zip([p.arg for p in positional[len(positional) - len(a.defaults) :]], a.defaults))
    defaults.update({p.arg: d for p, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None})
    if name not in defaults:
        raise ValueError(f"cli_options: {target} has no parameter {name!r} with a default")
    return _literal(defaults[name])


@lru_cache(maxsize=None)
def module_constant(module: str, name: str) -> Any:
    """A module-level constant (``NAME = literal``), from the module's source."""
    for st in _module_ast(module).body:
        targets = st.targets if isinstance(st, ast.Assign) else [st.target] if isinstance(st, ast.AnnAssign) else []
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            v = _literal(st.value)
            if v is not MISSING:
                return v
    raise ValueError(f"cli_options: no literal constant {name!r} in {module}")


def field_help(target: str, name: str) -> str:
    """The field's docstring as a help sentence (first letter up, unless the first word is an identifier)."""
    doc = field_doc(target, name).help
    first = doc.split(" ", 1)[0]
    if doc and not any(c in first for c in "_.") and first[:1].islower():
        doc = doc[:1].upper() + doc[1:]
    return doc


def field_doc(target: str, name: str) -> FieldDoc:
    fields = dataclass_fields(target)
    if name not in fields:
        raise ValueError(f"cli_options: {target} has no field {name!r}; fields: {', '.join(fields)}")
    return fields[name]


def _shown(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return ",".join(str(x) for x in v)
    return str(v)


def field_option(
    target: str,
    name: str,
    *param_decls: str,
    override: bool = False,
    default: Any = MISSING,
    help: str | None = None,
    enum: type | None = None,
    **kwargs: Any,
):
    """A ``typer.Option`` for field ``name`` of the dataclass ``target`` (``module:Class``).

    ``override=True``: default None (the config file's value stays); the help names the built-in default.
    ``default=``: a CLI-specific default that differs from the field's (recorded in ``field_source``;
    keep those few and listed). ``enum``: an Enum class the field's string default is converted to.
    """
    f = field_doc(target, name)
    text = help if help is not None else field_help(target, name)
    if override:
        value = None
        built_in = f" (built-in default {_shown(f.default)})" if f.default not in (MISSING, None) else ""
        text = (
            f"{text.rstrip('.')}. Default: the config's value{built_in}."
            if text
            else f"Default: the config's value{built_in}."
        )
    else:
        value = f.default if default is MISSING else default
        if value is MISSING:
            raise ValueError(f"cli_options: {target}.{name} has no literal default; pass default=")
        if enum is not None and value is not None:
            value = enum(value)
    info = typer.Option(value, *param_decls, help=text, **kwargs)
    info.field_source = FieldSource(target, name, override, default)
    return info


def parameter_option(target: str, name: str, *param_decls: str, help: str, **kwargs: Any):
    """A ``typer.Option`` whose default is parameter ``name``'s default in the function ``target``."""
    info = typer.Option(parameter_default(target, name), *param_decls, help=help, **kwargs)
    info.field_source = FieldSource(target, name)
    return info


def str_enum(name: str, values: tuple[str, ...] | list[str]):
    """A ``str`` Enum for a Typer choice option; member names are the values with '-' -> '_'."""
    import enum

    return enum.Enum(name, {v.replace("-", "_"): v for v in values}, type=str)


def fail(msg: str, code: int = 2) -> typer.Exit:
    """Print ``error: msg`` on stderr and return the exit for the caller to raise.

    Every ``nli`` command ends on bad input the same way, one red line and ``code`` (2: bad usage, 1: the
    work failed), never a traceback. Returning instead of raising keeps the stop visible where it happens:
    ``raise fail(f"--out {out}: is a file") from None``.
    """
    typer.secho(f"error: {msg}", err=True, fg=typer.colors.RED)
    return typer.Exit(code)
