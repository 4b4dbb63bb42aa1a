"""The packages are floors of one house, and each may use only the packages its entry in ``ALLOWED`` names.

    nli_taxonomy (0) <- corpus (1) <- annotation (2)        nli_coach (4, the application) uses them all
                                   <- rl_eval (3)

``annotation`` and ``rl_eval`` are side by side: neither uses the other (a line of floors would let
rl_eval import annotation; the map does not). Every dependency counts:

* imports at module level, inside functions (a lazy import is still a dependency), under ``if TYPE_CHECKING``;
* ``importlib.import_module("...")`` / ``__import__("...")`` with a literal name;
* a string that names a project module as a whole (``"rl_eval.config:ExperimentConfig"``,
  ``"corpus.pipeline:TranscribeConfig"``): the ``module:Name`` targets :mod:`nli_taxonomy.cli_options` reads
  option defaults from, and the dotted names a computed ``import_module`` is fed;
* ``python -m PACKAGE`` in a subprocess's argument list.

An ``import_module`` / ``__import__`` with a computed name cannot be followed: it is refused unless its file is in
``COMPUTED_IMPORTS``, saying where the names come from (strings of the same file, counted above).

Between modules there is no cycle, counting the same imports (lazy and type-only ones too): a cycle is a
module that cannot be understood, tested or moved without the other. Relative imports are resolved. A
violation is named as ``file:line``.
"""

from __future__ import annotations

import ast
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

ROOT = Path(__file__).resolve().parents[1]

ALLOWED: dict[str, frozenset[str]] = {
    "nli_taxonomy": frozenset(),
    "corpus": frozenset({"nli_taxonomy"}),
    "annotation": frozenset({"nli_taxonomy", "corpus"}),
    "rl_eval": frozenset({"nli_taxonomy", "corpus"}),
    "nli_coach": frozenset({"nli_taxonomy", "corpus", "annotation", "rl_eval"}),
}
"""package -> the other project packages it may use"""

COMPUTED_IMPORTS: dict[str, str] = {}  # corpus/cli.py's _default() was one; it reads cli_options' targets now
"""files allowed an ``import_module`` with a computed name -> where the names come from"""

_NAME = re.compile(r"(?P<module>[A-Za-z_]\w*(?:\.\w+)*)(?::\w+)?")


@dataclass(frozen=True, order=True)
class Dependency:
    line: int
    name: str
    """the absolute module name used (for a string or ``-m``: the longest project module it names)"""
    how: str
    """import | dynamic | string | subprocess | computed (``name`` empty: an import_module that cannot be followed)"""


def modules(root: Path = ROOT) -> dict[str, tuple[Path, bool]]:
    """``{dotted module name: (file, is a package __init__)}`` for every module of the project's packages."""
    out = {}
    for package in ALLOWED:
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            is_pkg = parts[-1] == "__init__"
            out[".".join(parts[:-1] if is_pkg else parts)] = (path, is_pkg)
    return out


def _absolute(module: str, is_pkg: bool, node: ast.ImportFrom) -> str:
    """The absolute name of ``from .x import y`` in ``module``."""
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_pkg else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _project_module(text: str, known: dict[str, tuple[Path, bool]]) -> str | None:
    """The longest project module that ``text`` names as a whole (``a.b:C`` or ``a.b.C``), else None."""
    m = _NAME.fullmatch(text)
    if not m or "." not in text and ":" not in text:
        return None
    name = m["module"]
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def dependencies(module: str, known: dict[str, tuple[Path, bool]]) -> Iterator[Dependency]:
    """Every dependency of ``module`` (see the module docstring), however deep in its code."""
    path, is_pkg = known[module]
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    counted: set[int] = set()  # strings already counted as a dynamic import or a `-m` target
    for node in ast.walk(tree):  # breadth first: a call or a list comes before the strings in it
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield Dependency(node.lineno, alias.name, "import")
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(module, is_pkg, node)
            for alias in node.names:  # `from corpus import cluster` uses the submodule corpus.cluster
                sub = f"{base}.{alias.name}"
                yield Dependency(node.lineno, sub if sub in known else base, "import")
        elif isinstance(node, ast.Call):
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if called == "getLogger":  # a logger's name is not a dependency
                counted.update(id(a) for a in node.args)
            elif called in ("import_module", "__import__") and node.args:
                arg = node.args[0]
                if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                    counted.add(id(arg))
                    yield Dependency(node.lineno, arg.value, "dynamic")
                else:
                    yield Dependency(node.lineno, "", "computed")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in counted:
            named = _project_module(node.value, known)
            if named:
                yield Dependency(node.lineno, named, "string")
        if isinstance(node, (ast.List, ast.Tuple)):
            items = node.elts
            for flag, target in zip(items, items[1:]):
                if (
                    isinstance(flag, ast.Constant)
                    and flag.value == "-m"
                    and isinstance(target, ast.Constant)
                    and isinstance(target.value, str)
                ):
                    counted.add(id(target))
                    yield Dependency(flag.lineno, target.value, "subprocess")


def forbidden_dependencies(root: Path = ROOT) -> list[str]:
    """``file:line: what`` for every dependency of a package on one its ``ALLOWED`` entry does not name."""
    known = modules(root)
    found = []
    for module, (path, _) in known.items():
        package = module.split(".")[0]
        rel = path.relative_to(root).as_posix()
        for dep in sorted(set(dependencies(module, known))):
            if dep.how == "computed":
                if rel not in COMPUTED_IMPORTS:
                    found.append(
                        f"{rel}:{dep.line}: import_module with a computed name (cannot be checked; use a "
                        "literal, or list the file in COMPUTED_IMPORTS saying where its names come from)"
                    )
                continue
            top = dep.name.split(".")[0]
            if top in ALLOWED and top != package and top not in ALLOWED[package]:
                allowed = ", ".join(sorted(ALLOWED[package])) or "none"
                found.append(f"{rel}:{dep.line}: {package} uses {dep.name} ({dep.how}); allowed: {allowed}")
    return found


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """``{module: the project modules it imports}`` (imports and literal dynamic imports; not strings)."""
    known = modules(root)
    graph: dict[str, set[str]] = {m: set() for m in known}
    for module in known:
        for dep in dependencies(module, known):
            if dep.how not in ("import", "dynamic"):
                continue
            name = dep.name
            while name and name not in known:  # `from a.b import function`: the module a.b
                name = name.rpartition(".")[0]
            if name and name != module:
                graph[module].add(name)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import cycles: every strongly connected group of more than one module (Tarjan), sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def test_each_package_uses_only_what_its_entry_allows():
    violations = forbidden_dependencies()
    assert not violations, "dependencies outside the allowed map (tests/test_layering.py ALLOWED):\n" + "\n".join(
        violations
    )


def test_no_import_cycle_between_modules():
    found = cycles(import_graph())
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


def test_every_package_is_in_the_map():
    for package in ALLOWED:
        assert (ROOT / package / "__init__.py").is_file(), f"{package}: not a package here; ALLOWED is out of date"
    tops = {p.parent.name for p in ROOT.glob("*/__init__.py")}
    assert tops <= set(ALLOWED), f"packages missing from ALLOWED: {sorted(tops - set(ALLOWED))}"
    for package, uses in ALLOWED.items():
        assert uses <= set(ALLOWED) - {package}, package


def test_the_computed_imports_listed_exist():
    known = modules()
    for rel in COMPUTED_IMPORTS:
        module = rel.removesuffix(".py").replace("/", ".")
        assert any(d.how == "computed" for d in dependencies(module, known)), f"{rel}: no computed import left"


def test_the_check_finds_every_kind_of_dependency(tmp_path):
    for package in ALLOWED:
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / "rl_eval" / "cli.py").write_text("")
    (tmp_path / "corpus" / "ok.py").write_text("from nli_taxonomy.jsonl import iter_jsonl\nfrom . import ok\n")
    (tmp_path / "nli_taxonomy" / "bad.py").write_text(
        "import json\n\n\ndef f():\n    from rl_eval.live import cli\n\n\n"
        "def g():\n    import importlib\n    return importlib.import_module('nli_coach.cli')\n"
    )
    (tmp_path / "annotation" / "worse.py").write_text("import nli_coach\n")
    (tmp_path / "annotation" / "bench.py").write_text(
        "import subprocess, sys\nsubprocess.Popen([sys.executable, '-m', 'nli_coach', 'annotate'])\n"
    )
    (tmp_path / "corpus" / "opts.py").write_text(
        "TARGET = 'rl_eval.cli:Config'\nHELP = 'rl_eval.cli is not a name, this is prose'\n\n\n"
        "import logging\nlog = logging.getLogger('rl_eval.cli')\n\n\n"
        "def d(name):\n    import importlib\n    return importlib.import_module(name)\n"
    )
    (tmp_path / "rl_eval" / "sideways.py").write_text("from annotation import worse\n")
    assert forbidden_dependencies(tmp_path) == [
        "nli_taxonomy/bad.py:5: nli_taxonomy uses rl_eval.live (import); allowed: none",
        "nli_taxonomy/bad.py:10: nli_taxonomy uses nli_coach.cli (dynamic); allowed: none",
        "corpus/opts.py:1: corpus uses rl_eval.cli (string); allowed: nli_taxonomy",
        "corpus/opts.py:11: import_module with a computed name (cannot be checked; use a literal, or list the file "
        "in COMPUTED_IMPORTS saying where its names come from)",
        "annotation/bench.py:2: annotation uses nli_coach (subprocess); allowed: corpus, nli_taxonomy",
        "annotation/worse.py:1: annotation uses nli_coach (import); allowed: corpus, nli_taxonomy",
        "rl_eval/sideways.py:1: rl_eval uses annotation.worse (import); allowed: corpus, nli_taxonomy",
    ]


def test_the_check_finds_cycles_lazy_and_type_only(tmp_path):
    (tmp_path / "corpus").mkdir()
    (tmp_path / "corpus" / "__init__.py").write_text("")
    (tmp_path / "corpus" / "pipeline.py").write_text("def run():\n    from corpus.cluster import go\n")
    (tmp_path / "corpus" / "cluster.py").write_text("from .pipeline import run\n")
    (tmp_path / "corpus" / "config.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from corpus import methods\n"
    )
    (tmp_path / "corpus" / "methods.py").write_text("from corpus.config import X\n")
    (tmp_path / "corpus" / "fine.py").write_text("from corpus import pipeline\n")
    assert cycles(import_graph(tmp_path)) == [
        ["corpus.cluster", "corpus.pipeline"],
        ["corpus.config", "corpus.methods"],
    ]
