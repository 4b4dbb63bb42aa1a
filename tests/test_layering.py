"""The packages are floors of one house: a module imports its own floor and those below, never one above.

    nli_taxonomy (0) <- corpus (1) <- annotation (2) <- rl_eval (3) <- nli_coach (4, the application)

Every import counts: at module level, inside functions (a lazy import is still a dependency), under
``if TYPE_CHECKING``, and ``importlib.import_module("...")`` / ``__import__("...")`` with a literal name.
Relative imports stay inside their own package, so they cannot climb. A violation is named as
``file:line``.
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Iterator

ROOT = Path(__file__).resolve().parents[1]
FLOORS = {"nli_taxonomy": 0, "corpus": 1, "annotation": 2, "rl_eval": 3, "nli_coach": 4}


def imported_names(tree: ast.AST) -> Iterator[tuple[int, str]]:
    """``(line, absolute module name)`` for every import in ``tree``, however deep."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level == 0 and node.module:
                yield node.lineno, node.module
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            called = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if called in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                yield node.lineno, node.args[0].value


def upward_imports(root: Path = ROOT) -> list[str]:
    """``file:line: what`` for every import of a higher floor by a module of a lower one under ``root``."""
    found = []
    for package, floor in FLOORS.items():
        for path in sorted((root / package).rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            for line, name in sorted(imported_names(tree)):
                top = name.split(".")[0]
                if FLOORS.get(top, -1) > floor:
                    found.append(f"{path.relative_to(root)}:{line}: {package} (floor {floor}) imports {name} "
                                 f"(floor {FLOORS[top]})")
    return found


def test_no_module_imports_a_higher_floor():
    violations = upward_imports()
    assert not violations, "upward imports (a lower floor must not depend on a higher one):\n" + "\n".join(violations)


def test_every_floor_is_checked():
    for package in FLOORS:
        assert (ROOT / package / "__init__.py").is_file(), f"{package}: not a package here; FLOORS is out of date"


def test_the_check_finds_lazy_and_dynamic_upward_imports(tmp_path):
    for package in FLOORS:
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    (tmp_path / "corpus" / "ok.py").write_text("from nli_taxonomy.jsonl import iter_jsonl\nfrom . import ok\n")
    (tmp_path / "nli_taxonomy" / "bad.py").write_text(
        "import json\n\n\ndef f():\n    from rl_eval.live import cli\n\n\n"
        "def g():\n    import importlib\n    return importlib.import_module('nli_coach.cli')\n")
    (tmp_path / "annotation" / "worse.py").write_text("import nli_coach\n")
    assert upward_imports(tmp_path) == [
        "nli_taxonomy/bad.py:5: nli_taxonomy (floor 0) imports rl_eval.live (floor 3)",
        "nli_taxonomy/bad.py:10: nli_taxonomy (floor 0) imports nli_coach.cli (floor 4)",
        "annotation/worse.py:1: annotation (floor 2) imports nli_coach (floor 4)",
    ]
