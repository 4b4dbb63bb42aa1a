"""The READMEs' examples work: the Python blocks run and say what the README says they say, the fast shell
examples run as written, and every other ``nli`` example is a command line that ``nli`` accepts (the
subcommand exists, every option is in its ``--help``, and the whole line parses with the real CLI).

Every fenced block of the READMEs must be accounted for below (run, or checked with the reason it is not
run): a new example the test does not know fails the test until it is added here.
"""

from __future__ import annotations

import ast
import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO, nli_cli_app, nli_console_script

READMES = ("README.md", "rl_eval/README.md", "annotation/README.md")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.M | re.S)
INLINE = re.compile(r"`((?:nli|make|python|nice -n \d+ nli) [^`]*|nli)`")

RUN = "run"
# Every fenced block, by (README, language, first command): RUN (every command in it runs), or why it is only
# checked. "checked" = each `nli` line parses with the real CLI and uses only options of its --help; `make`
# targets exist in the Makefile; `python benchmarks/...` scripts exist and take the options given.
BLOCKS = {
    (
        "README.md",
        "bash",
        "make demo",
    ): "checked: `make demo` installs everything and runs every part end to end (many minutes); "
    "`make test` is this suite",
    ("README.md", "python", "from nli_taxonomy import Interpreter, load_taxonomy"): RUN,
    (
        "README.md",
        "bash",
        'nli predict "you blew a stop sign"',
    ): "partly run: both `nli predict` lines run (RUN_COMMANDS); `nli train` trains the default model "
    "(7 min) and `nli evaluate --folds 5` cross-validates it: checked",
    (
        "README.md",
        "bash",
        "nli corpus synth --sessions 4 --duration 60 --out runs/sessions --seed 0",
    ): "checked: four minutes of synthetic sessions through TTS, VAD and Whisper, and `nli record` needs a "
    "person at a microphone (`nli corpus demo`, which runs, does the same on 2 short sessions)",
    (
        "README.md",
        "bash",
        "nli annotate runs/dataset",
    ): "checked: starts a web server or an interactive terminal on the pipeline's output "
    "(`nli annotate demo`, which runs, covers the rest on embedded data)",
    (
        "README.md",
        "bash",
        "nli rl compare --config demo --out runs/rl_demo",
    ): "checked: trains agents for minutes (tests/test_rl_compare.py runs the smoke preset), and `nli live` "
    "needs a coach.wav (tests/test_live_e2e.py runs it on a synthesized one)",
    (
        "rl_eval/README.md",
        "bash",
        "nli rl compare --config demo --out runs/rl_demo",
    ): "partly run: `nli rl check-envs` runs; the others train or evaluate agents for minutes to hours",
    (
        "rl_eval/README.md",
        "bash",
        "nice -n 5 nli rl compare --config paper --workers 2 --no-videos --out runs/rl_paper",
    ): "checked: the paper's comparison, 100+ runs (hours)",
    (
        "rl_eval/README.md",
        "bash",
        "nice -n 5 nli rl compare --config paper --methods dyna_ppo,dyna_ppo_nli_text,dyna_ppo_nli_bc_text --workers 2 --no-videos --out runs/rl_paper_bc",
    ): "checked: the paper's comparison with BC, 100+ runs (hours)",
    (
        "rl_eval/README.md",
        "bash",
        "nli rl compare --config benchmarks/data/rl_fresh/traffic2_mean.toml --workers 2 --no-videos --out runs/issue23/traffic2_mean",
    ): "checked: a registered run, 20 agents trained (12 min), then tested under three protocols (14 min)",
    (
        "annotation/README.md",
        "bash",
        "nli annotate runs/dataset",
    ): "partly run: `nli annotate demo` runs; the others serve, wait for a person, or need a labelled dataset",
}
# Shell commands (as written in a README, comment cut) that run, in a scratch folder, with what to check.
RUN_COMMANDS = {
    'nli predict "you blew a stop sign"': "table",
    "printf 'speed up\\noh no\\n' | nli predict -": "jsonl2",
    'nli predict "take a left"': "turn_left",
    "nli rl check-envs": "envs",
    "nli annotate demo --out runs/annotation": "annotate_demo",
    "nli annotate demo --out reports/annotation-demo": "annotate_demo",
    "nli corpus demo --out runs/corpus": "corpus_demo",
}
# What the Python blocks' comments claim, checked on the value of each expression statement (repr).
PY_CLAIMS = {
    "ins.subtype, ins.confidence, ins.command": lambda r: (
        r.startswith("('turn_left', ")
        and float(r.split(", ")[1]) > 0.99
        and "ActionOverride(steer=-0.2," in r
        and "duration_s=1.0" in r
    ),
    "ins.command.apply([0.3, 0.5, 0.0])": lambda r: (
        [round(float(x), 6) for x in re.findall(r"-?\d+\.?\d*", r)] == [-0.2, 0.5, 0.0]
    ),
    "ins.subtype, ins.then": lambda r: r.startswith("('go_straight', (ActionOverride(steer=0.2,"),
    "ins.command": lambda r: "throttle_delta=0.15" not in r and (r.startswith("NoOp(") or "brake=" in r),
}


# ------------------------------------------------------------------------------------------------ extraction
def _blocks():
    """(readme, language, first command, body) of every fenced block, line continuations joined."""
    out = []
    for name in READMES:
        for m in FENCE.finditer((REPO / name).read_text(encoding="utf-8")):
            body = m.group(2).replace("\\\n", " ")
            first = next(ln for ln in body.splitlines() if ln.strip() and not ln.strip().startswith("#"))
            out.append((name, m.group(1), _strip_comment(first) if m.group(1) == "bash" else first.strip(), body))
    return out


def _strip_comment(line: str) -> str:
    """The command of a shell line without its trailing comment (a # outside quotes), whitespace normalised."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            return " ".join(line[:i].split())
    return " ".join(line.split())


def _shell_commands():
    """(readme, command, block key or None for inline code) of every shell command in the READMEs."""
    out = []
    for name, lang, first, body in _blocks():
        if lang == "bash":
            for ln in body.splitlines():
                cmd = _strip_comment(ln)
                if cmd:
                    out.append((name, cmd, (name, lang, first)))
    for name in READMES:
        for m in INLINE.finditer((REPO / name).read_text(encoding="utf-8")):
            out.append((name, " ".join(m.group(1).split()), None))
    return out


def _nli_args(cmd: str) -> list[str] | None:
    """The arguments after ``nli`` in a shell command (``nice -n 5 nli ...`` and ``... | nli ...`` too)."""
    toks = shlex.split(cmd)
    segments, seg = [], []
    for t in toks:
        if t == "|":
            segments.append(seg)
            seg = []
        else:
            seg.append(t)
    segments.append(seg)
    for seg in segments:
        if seg[:2] == ["nice", "-n"]:
            seg = seg[3:]
        if seg[:1] == ["nli"]:
            return seg[1:]
    return None


def _walk(args):
    """The real CLI's parse of ``args``: (command path, leaf command, its context), as ``nli`` would."""
    import typer.main

    cmd, parent, name = typer.main.get_command(nli_cli_app()), None, "nli"
    while True:
        ctx = cmd.make_context(name, list(args), parent=parent)
        if not hasattr(cmd, "commands"):
            return ctx.command_path, cmd, ctx
        rest = [*getattr(ctx, "_protected_args", getattr(ctx, "protected_args", [])), *ctx.args]
        if not rest:
            return ctx.command_path, cmd, ctx
        name, cmd, args = cmd.resolve_command(ctx, rest)
        parent = ctx


def _subcommand_path(args) -> list[str]:
    """The subcommand words a fragment of an example names (``rl compare``), found in the real groups."""
    import typer.main

    cmd, path, args = typer.main.get_command(nli_cli_app()), [], list(args)
    while hasattr(cmd, "commands") and args and args[0] in cmd.commands:
        path.append(args[0])
        cmd, args = cmd.commands[args[0]], args[1:]
    return path


@pytest.fixture(scope="module")
def nli_bin(tmp_path_factory) -> Path:
    """A folder with an ``nli`` that is exactly the console script pyproject.toml declares (so the examples run as
    written, whatever state the installed script is in: test_installed_nli_is_the_declared_console_script)."""
    module, func = nli_console_script()
    d = tmp_path_factory.mktemp("bin")
    (d / "nli").write_text(
        f"#!{sys.executable}\nimport sys\nfrom {module} import {func}\n"  # what pip writes
        f"if __name__ == '__main__':\n    sys.exit({func}())\n"
    )
    (d / "nli").chmod(0o755)
    return d


def _env(nli_bin: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env.update(
        PATH=f"{nli_bin}{os.pathsep}{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}",
        PYTHONPATH=str(REPO),
        COLUMNS="250",
        HF_HUB_OFFLINE="1",
        TRANSFORMERS_OFFLINE="1",
        TOKENIZERS_PARALLELISM="false",
        MPLBACKEND="Agg",
        NO_COLOR="1",
    )
    return env


@pytest.fixture(scope="module")
def help_text(nli_bin):
    """``nli <subcommand> --help``, run for real, once per subcommand."""
    cache: dict[tuple[str, ...], str] = {}

    def get(path: list[str]) -> str:
        key = tuple(path)
        if key not in cache:
            r = subprocess.run(["nli", *path, "--help"], env=_env(nli_bin), capture_output=True, text=True, timeout=120)
            assert r.returncode == 0, f"`nli {' '.join(path)} --help` failed:\n{r.stdout}{r.stderr}"
            cache[key] = r.stdout
        return cache[key]

    return get


# ------------------------------------------------------------------------------------------------ the registry
def test_every_readme_block_is_run_or_listed_with_a_reason():
    found = {(n, lang, first) for n, lang, first, _ in _blocks()}
    assert found, "no code blocks found in the READMEs"
    unlisted = sorted(found - set(BLOCKS))
    assert not unlisted, (
        "README example(s) this test does not know: add each to BLOCKS as RUN, or with the reason "
        f"it is only checked: {unlisted}"
    )
    stale = sorted(set(BLOCKS) - found)
    assert not stale, f"BLOCKS lists example(s) no README has any more: {stale}"
    for key, how in BLOCKS.items():
        assert how == RUN or (how.startswith(("checked: ", "partly run: ")) and len(how) > 30), (key, how)
    commands = {c for _, c, _ in _shell_commands()}
    assert not set(RUN_COMMANDS) - commands, f"RUN_COMMANDS not in any README: {set(RUN_COMMANDS) - commands}"
    for (name, lang, first), how in BLOCKS.items():  # a block marked "partly run" has a command that runs
        if how.startswith("partly run"):
            body = next(b for n, la, f, b in _blocks() if (n, la, f) == (name, lang, first))
            assert any(_strip_comment(ln) in RUN_COMMANDS for ln in body.splitlines()), (name, first)
    for name, lang, _first, _ in _blocks():
        assert lang in ("bash", "python"), f"{name}: a ```{lang} block: teach this test how to check it"


# ------------------------------------------------------------------------------------------------ Python blocks
_RUNNER = r"""
import ast, json, sys
src = sys.stdin.read()
ns = {"__name__": "__readme__"}
out = []
for node in ast.parse(src).body:
    code = ast.get_source_segment(src, node)
    if isinstance(node, ast.Expr):
        out.append({"source": code, "repr": repr(eval(compile(ast.Expression(node.value), "<readme>", "eval"), ns))})
    else:
        exec(compile(ast.Module([node], []), "<readme>", "exec"), ns)
print("READMEVALUES" + json.dumps(out))
"""


@pytest.mark.parametrize("key", [k for k, v in BLOCKS.items() if k[1] == "python"], ids=lambda k: f"{k[0]}:{k[2][:30]}")
def test_python_blocks_run_and_give_what_their_comments_say(key, nli_bin, tmp_path):
    body = next(b for n, la, f, b in _blocks() if (n, la, f) == key)
    ast.parse(body)  # valid Python, whether it runs or not
    if BLOCKS[key] != RUN:
        return
    r = subprocess.run(
        [sys.executable, "-c", _RUNNER],
        input=body,
        env=_env(nli_bin),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, f"{key[0]} block failed:\n{body}\n{r.stderr[-3000:]}"
    values = json.loads(r.stdout[r.stdout.rindex("READMEVALUES") + len("READMEVALUES") :])
    checked = 0
    for v in values:
        claim = PY_CLAIMS.get(v["source"])
        if claim is not None:
            assert claim(v["repr"]), f"{key[0]}: `{v['source']}` gives {v['repr']}, not what its comment says"
            checked += 1
    assert checked == len(values), f"expression(s) without a claim in PY_CLAIMS: {[v['source'] for v in values]}"


# ------------------------------------------------------------------------------------------------ shell examples
def _nli_commands():
    seen, out = set(), []
    for name, cmd, block in _shell_commands():
        args = _nli_args(cmd)
        if args is not None and (name, cmd) not in seen:
            seen.add((name, cmd))
            out.append((name, cmd, args, block))
    return out


def test_the_readmes_have_nli_examples():
    cmds = _nli_commands()
    assert len(cmds) > 30 and {c[2][0] for c in cmds if c[2]} >= {
        "predict",
        "train",
        "corpus",
        "annotate",
        "rl",
        "live",
    }


@pytest.mark.parametrize("name,cmd,args,block", _nli_commands(), ids=lambda x: x if isinstance(x, str) else None)
def test_every_nli_example_uses_a_real_subcommand_and_real_options(name, cmd, args, block, help_text):
    ctx = None
    if block is None:  # inline code is often a fragment (`nli train --data`): its words and options must exist
        path = _subcommand_path(args)
        assert path or args in ([], ["--help"]), f"{name}: `{cmd}` names no nli subcommand"
    else:  # a whole example line: the real CLI parses it (arguments, option values, choices) without running it
        try:
            command_path, _, ctx = _walk(args)
        except Exception as e:  # click's usage errors (typer ships its own click: matched by what they offer)
            if not hasattr(e, "format_message"):
                raise
            pytest.fail(f"{name}: `{cmd}` is not a valid command line: {e.format_message()}")
        path = command_path.split()[1:]
    text = help_text(path)  # `nli <subcommand> --help`, for real
    opts = [t.split("=", 1)[0] for t in args if t.startswith("-") and t != "-" and not re.fullmatch(r"-\d.*", t)]
    for o in opts:
        assert re.search(rf"(?<![\w-]){re.escape(o)}(?![\w-])", text), (
            f"{name}: `{cmd}` uses {o}, which `nli {' '.join(path)} --help` does not list"
        )
    if ctx is None:
        return
    config = ctx.params.get("config") if path[:1] == ["rl"] else None
    if config and (Path(config).suffix not in (".toml", ".json") or (REPO / config).is_file()):
        from rl_eval.ablation import is_ablation, load_ablation
        from rl_eval.config import load_config  # a packaged config the example names (not the reader's own file)

        target = str(REPO / config) if (REPO / config).is_file() else config
        (load_ablation if is_ablation(target) else load_config)(target)  # an ablation file or one comparison
    if path[:1] == ["rl"]:
        from rl_eval.methods import METHOD_LABELS

        named = ",".join(str(ctx.params.get(k) or "") for k in ("methods", "method")).split(",")
        unknown = [m.strip() for m in named if m.strip() and m.strip() not in METHOD_LABELS]
        assert not unknown, f"{name}: `{cmd}`: no such method(s) {unknown}"


def test_make_and_python_examples_name_real_targets_and_scripts():
    makefile = (REPO / "Makefile").read_text()
    targets = set(re.findall(r"^([\w-]+):", makefile, re.M))
    for name, cmd, _ in _shell_commands():
        toks = shlex.split(cmd)
        if toks[:1] == ["make"]:
            assert set(toks[1:]) <= targets, f"{name}: `{cmd}`: no such Makefile target"
        elif toks[:1] == ["python"] and len(toks) > 1:
            if toks[1] == "-m":
                import importlib.util

                spec = importlib.util.find_spec(toks[2])
                assert spec is not None and spec.origin, f"{name}: `{cmd}`: no module {toks[2]}"
                src = Path(spec.origin).read_text()
            else:
                script = REPO / toks[1]
                assert script.is_file(), f"{name}: `{cmd}`: no script {toks[1]}"
                src = script.read_text()
            for o in (t.split("=", 1)[0] for t in toks[2:] if t.startswith("--")):
                assert f'"{o}"' in src or f"'{o}'" in src, f"{name}: `{cmd}`: the script takes no {o}"


def _check_output(kind: str, r, cwd: Path) -> None:
    out = r.stdout
    if kind == "table":  # "a table: type, subtype, confidence, command"
        assert all(h in out for h in ("type", "subtype", "confidence", "command")) and "accident" in out, out
    elif kind == "jsonl2":  # "one JSON object per line"
        rows = [json.loads(x) for x in out.strip().splitlines()]
        assert [r_["text"] for r_ in rows] == ["speed up", "oh no"] and rows[0]["subtype"] == "speed_up", out
    elif kind == "turn_left":
        assert "turn_left" in out, out
    elif kind == "envs":
        from rl_eval.envs import ENV_IDS

        assert all(f"{env_id}: ok" in out for env_id in ENV_IDS.values()), out
    elif kind == "annotate_demo":
        report = next(cwd.glob("*/*/README.md"))
        assert "Fleiss' kappa" in report.read_text() and "report:" in out, out
    elif kind == "corpus_demo":
        reports = list(cwd.glob("runs/corpus/report/report.md"))
        assert reports and "WER" in reports[0].read_text(), out
        assert re.search(r"\b[1-9]\d* utterances in runs/corpus/dataset", out + r.stderr), out + r.stderr
    else:  # pragma: no cover
        raise AssertionError(kind)


@pytest.mark.parametrize("cmd", sorted(RUN_COMMANDS))
def test_fast_shell_examples_run_as_written(cmd, nli_bin, tmp_path):
    r = subprocess.run(
        ["bash", "-c", f"set -o pipefail; {cmd}"],
        env=_env(nli_bin),
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=240,
        stdin=subprocess.DEVNULL,
    )
    assert r.returncode == 0, f"`{cmd}` exited {r.returncode}:\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    _check_output(RUN_COMMANDS[cmd], r, tmp_path)


def test_installed_nli_is_the_declared_console_script():
    """The ``nli`` on the venv's PATH (what a user types) runs pyproject.toml's entry point: after the root CLI
    moves, a stale install (`make install` not rerun) leaves an ``nli`` that cannot start."""
    from importlib.metadata import entry_points

    module, func = nli_console_script()
    installed = [ep.value.replace(" ", "") for ep in entry_points(group="console_scripts", name="nli")]
    assert installed == [f"{module}:{func}"], (
        f"installed `nli` is {installed}, pyproject says {module}:{func}: run `make install`"
    )
    exe = Path(sys.executable).parent / "nli"
    r = subprocess.run(
        [str(exe), "--help"], capture_output=True, text=True, timeout=60, env={**os.environ, "COLUMNS": "200"}
    )
    assert r.returncode == 0 and "rl" in r.stdout and "annotate" in r.stdout, r.stdout + r.stderr
