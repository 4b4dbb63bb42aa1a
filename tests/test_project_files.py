"""The project's own files agree with the code: the Python it declares, the scripts its Makefile runs."""

import ast
import re
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("nli_taxonomy", "corpus", "annotation", "rl_eval", "nli_coach")
STDLIB_SINCE = {"tomllib": (3, 11)}  # modules the code imports that older Pythons lack


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


def test_requires_python_covers_the_stdlib_the_code_imports():
    """requires-python >= 3.10 with `import tomllib` (3.11+) let pip install a toolkit that cannot import."""
    spec = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["requires-python"]
    m = re.fullmatch(r">=\s*(\d+)\.(\d+)", spec.strip())
    assert m, f"requires-python {spec!r}: expected '>=X.Y'"
    floor = (int(m.group(1)), int(m.group(2)))
    used = {
        mod: since
        for p in PACKAGES
        for f in (ROOT / p).rglob("*.py")
        for mod in _imports(f)
        if (since := STDLIB_SINCE.get(mod))
    }
    for mod, since in used.items():
        assert floor >= since, f"the code imports {mod} (Python {since[0]}.{since[1]}+) but requires-python is {spec!r}"
    assert sys.version_info[:2] >= floor


def test_every_script_the_makefile_runs_exists():
    """`make bench` ran benchmarks/run_all.py, which did not exist."""
    text = (ROOT / "Makefile").read_text()
    scripts = re.findall(r"python\S*\s+((?:benchmarks|scripts|tools)/[\w/.-]+\.py)", text)
    modules = re.findall(r"python\S*\s+-m\s+([\w.]+)", text)
    assert scripts or modules
    for s in scripts:
        assert (ROOT / s).is_file(), f"Makefile runs {s}, which does not exist"
    for m in modules:
        top = m.split(".")[0]
        if top in PACKAGES:
            assert (ROOT / Path(*m.split("."))).with_suffix(".py").is_file() or (
                ROOT / Path(*m.split(".")) / "__main__.py"
            ).is_file(), m
    assert "benchmarks/run_all.py" in scripts
