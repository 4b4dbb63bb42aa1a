"""docs/ARCHITECTURE.md is true: each checkable claim it makes is checked here or names the test that checks it.

* every file, folder and dotted module the doc names exists, and every class it places in a file is defined there;
* its floors table is the allowed-dependency map of tests/test_layering.py (``ALLOWED``), and the floor numbers
  agree with that file's docstring;
* its layout table lists every folder of the tree and every package, and each folder it lists exists;
* speech lives in ``corpus/speech/``; ``rl_eval/live/`` only wires it; every path hears commands through the one
  front end;
* a subtype added to a copy of taxonomy.toml reaches the classifier's labels, the annotation buttons, the keymap,
  ``nli live``'s keys, the commands, the safety rules, the speech front end's phrases and the simulated coach;
* the ``nli`` commands it names exist, and each ``(tested: tests/test_x.py::test_name)`` it cites exists.

Nothing here loads a model: files are read with ``ast``, and the imports are the light ones.
"""

from __future__ import annotations

import ast
import re
import subprocess
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from test_layering import ALLOWED, COMPUTED_IMPORTS, dependencies, modules

ROOT = Path(__file__).resolve().parents[1]
DOC_PATH = ROOT / "docs" / "ARCHITECTURE.md"
DOC = DOC_PATH.read_text(encoding="utf-8")

_TEST_REF = re.compile(r"tests/(test_\w+\.py)::(\w+)")
_PATH = re.compile(r"(?<![\w/.\-])((?:\.?[\w\-]+/)*(?:[\w\-]+\.(?:py|toml|md|ipynb)|(?:\.?[\w\-]+/)))(?![\w/])")
_DOTTED = re.compile(r"(?<![\w.])((?:nli_taxonomy|corpus|annotation|rl_eval|nli_coach)(?:\.\w+)+)")


def _defined(path: Path) -> dict[str, ast.AST]:
    """The top-level names a file defines (classes, functions, assignments) -> their node."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out: dict[str, ast.AST] = {}
    for node in tree.body:
        if isinstance(node, (ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            out[node.name] = node
        elif isinstance(node, ast.Assign):
            out.update({t.id: node for t in node.targets if isinstance(t, ast.Name)})
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            out[node.target.id] = node
        elif isinstance(node, ast.ImportFrom):  # a re-export counts as defined here
            out.update({a.asname or a.name: node for a in node.names})
    return out


def _section(title: str) -> str:
    start = DOC.index(f"## {title}\n")
    end = DOC.find("\n## ", start + 1)
    return DOC[start : end if end >= 0 else None]


def _table_rows(text: str) -> list[list[str]]:
    """The cells of each body row of the markdown tables in ``text``."""
    rows = []
    for line in text.splitlines():
        if line.startswith("|") and not set(line) <= set("|- "):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    return [r for r in rows if r[0] not in ("floor", "folder")]  # the header rows


# ------------------------------------------------------------------------------------------------
# names
# ------------------------------------------------------------------------------------------------
def test_every_path_the_doc_names_exists():
    """A path is full when its first part is an entry of the repository root; a bare name (``rows.py`` after
    ``corpus/export.py``) is in the folder of the last full path named before it."""
    text = _TEST_REF.sub("", DOC).replace("<br/>", " ")  # cited tests: test_every_test_the_doc_cites_exists
    top = {p.name for p in ROOT.iterdir()}
    context, missing, seen = ROOT, [], 0
    for m in _PATH.finditer(text):
        token = m[1]
        full = token.split("/")[0] in top
        path = (ROOT if full else context) / token
        seen += 1
        if not (path.is_dir() if token.endswith("/") else path.is_file()):
            line = text.count("\n", 0, m.start()) + 1
            missing.append(f"{token} (line {line} of the doc, read as {path.relative_to(ROOT)})")
        elif full:
            context = path if token.endswith("/") else path.parent
    assert seen > 80, f"only {seen} paths found: the pattern no longer reads the doc"
    assert not missing, "docs/ARCHITECTURE.md names what is not there:\n" + "\n".join(missing)


def test_every_dotted_name_the_doc_uses_exists():
    known = modules()
    for name in sorted(set(_DOTTED.findall(DOC))):
        module, attrs = name, []
        while module not in known:
            module, _, attr = module.rpartition(".")
            attrs.insert(0, attr)
            assert module, f"{name}: no such module"
        assert len(attrs) <= 1, f"{name}: {module} has no submodule {attrs[0]}"
        if attrs:
            assert attrs[0] in _defined(known[module][0]), f"{name}: {module} defines no {attrs[0]}"


CLASSES = {
    "nli_taxonomy/keymap.py": ["Keymap"],
    "nli_taxonomy/timed.py": ["TimedInstruction"],
    "nli_taxonomy/config_base.py": ["ConfigBase"],
    "nli_taxonomy/interpreter.py": ["Interpreter"],
    "nli_taxonomy/instruction.py": ["Instruction", "ActionOverride", "VoiceReward", "NoOp"],
    "corpus/speech/vad.py": ["SpeechDetectionOptions", "VadOptions"],
    "corpus/speech/endpointing.py": ["EndpointerOptions"],
    "corpus/speech/listener.py": ["LiveListener"],
    "corpus/rows.py": ["UtteranceRow", "WordRecord", "HypothesisRecord"],
    "corpus/export.py": ["read_session_utterances"],
    "rl_eval/coach.py": ["Says", "CoachSchedule", "SimulatedCoach"],
    "rl_eval/commands.py": ["InstructionQueue", "TimedInstruction"],
    "rl_eval/live/loop.py": ["KeyboardShortcuts"],
    "rl_eval/wrappers.py": ["InstructionWrapper"],
    "rl_eval/coach_step.py": ["CoachStep"],
    "rl_eval/algos/callbacks.py": ["Callback"],
    "rl_eval/algos/ppo.py": ["RolloutRewards"],
    "rl_eval/algos/dyna_ppo.py": ["DynaRewards"],
    "rl_eval/algos/agent.py": ["Agent"],
    "rl_eval/experiment.py": ["LearningCurve"],
    "rl_eval/methods.py": ["Method"],
    "tests/test_layering.py": ["ALLOWED", "COMPUTED_IMPORTS"],
}
"""where the doc places each class (or function, or table)"""


def _methods(cls: ast.ClassDef) -> set[str]:
    names = {n.name for n in cls.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
    names |= {n.target.id for n in cls.body if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)}
    return names


def _bases(cls: ast.ClassDef) -> set[str]:
    return {b.id if isinstance(b, ast.Name) else getattr(b, "attr", "") for b in cls.bases}


def test_each_class_is_where_the_doc_says():
    defs = {rel: _defined(ROOT / rel) for rel in CLASSES}
    for rel, names in CLASSES.items():
        for name in names:
            assert re.search(rf"\b{name}\b", DOC), f"{name}: the doc no longer names it; update CLASSES"
            assert name in defs[rel], f"the doc places {name} in {rel}, which does not define it"
    # the hooks, and the two callbacks a run passes
    callback = defs["rl_eval/algos/callbacks.py"]["Callback"]
    assert _methods(callback) == {"on_training_start", "on_rollout_start", "on_update_end"}
    assert "Callback" in _bases(defs["rl_eval/coach.py"]["CoachSchedule"])
    assert "Callback" in _bases(defs["rl_eval/experiment.py"]["LearningCurve"])
    experiment = (ROOT / "rl_eval" / "experiment.py").read_text(encoding="utf-8")
    assert re.search(r"CallbackList\(\[coach\.schedule\b.*\bcurve\]\)", experiment), (
        "a run passes the schedule and the curve"
    )
    # one speech-detection options class, extended by the offline and the streaming one
    assert "SpeechDetectionOptions" in _bases(defs["corpus/speech/vad.py"]["VadOptions"])
    assert "SpeechDetectionOptions" in _bases(defs["corpus/speech/endpointing.py"]["EndpointerOptions"])
    # the coach's two calls a step and the tick that does both; the override rule; the row's record
    assert {"observe", "decide", "tick", "reset"} <= _methods(defs["rl_eval/coach.py"]["SimulatedCoach"])
    assert "human_action" in _methods(defs["nli_taxonomy/instruction.py"]["ActionOverride"])
    assert {"to_dict", "from_dict"} <= _methods(defs["corpus/rows.py"]["UtteranceRow"])
    assert {"KEY", "of"} <= _methods(defs["rl_eval/coach_step.py"]["CoachStep"])
    from rl_eval.coach_step import CoachStep

    assert CoachStep.KEY == "coach"  # info["coach"]


def test_deep_coach_is_a_short_example():
    lines = (ROOT / "rl_eval" / "baselines" / "deep_coach.py").read_text(encoding="utf-8").count("\n")
    assert "about 100 lines" in DOC and 60 <= lines <= 150, lines


# ------------------------------------------------------------------------------------------------
# floors and layout
# ------------------------------------------------------------------------------------------------
def _floors() -> dict[str, tuple[int, str]]:
    """The doc's floors table: ``{package: (floor, "knows about" cell)}``."""
    out = {}
    for cells in _table_rows(DOC[: DOC.index("## ")]):
        m = re.fullmatch(r"`(\w+)/`", cells[1])
        assert cells[0].isdigit() and m, cells
        out[m[1]] = (int(cells[0]), cells[-1])
    return out


def test_the_floors_table_is_the_allowed_dependency_map():
    floors = _floors()
    assert set(floors) == set(ALLOWED), "the floors table and ALLOWED name different packages"
    level = {p: f for p, (f, _) in floors.items()}
    for package, (floor, knows) in floors.items():
        if knows == "everything":
            said = {p for p in floors if level[p] < floor}
        elif knows == "itself":
            said = set()
        else:
            m = re.fullmatch(r"floors? (\d)(?:-(\d))?", knows)
            assert m, f"{package}: cannot read {knows!r}"
            lo, hi = int(m[1]), int(m[2] or m[1])
            said = {p for p in floors if lo <= level[p] <= hi}
        assert said == set(ALLOWED[package]), (
            f"{package}: the doc says {knows!r} = {sorted(said)}, ALLOWED {sorted(ALLOWED[package])}"
        )
        assert all(level[u] < floor for u in ALLOWED[package]), f"{package} uses a package on its floor or above"
    # the same floors in tests/test_layering.py's docstring, and the two side by side
    import test_layering

    assert dict((p, int(n)) for p, n in re.findall(r"(\w+) \((\d)", test_layering.__doc__)) == level
    assert "rl_eval" not in ALLOWED["annotation"] and "annotation" not in ALLOWED["rl_eval"]
    assert "neither uses the other" in DOC
    assert not COMPUTED_IMPORTS and "`COMPUTED_IMPORTS`, empty today" in DOC


def _tracked_folders() -> set[str]:
    """The folders (first and second level) holding a file git knows; the tree's own folders without git."""
    try:
        files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", ".venv", ".pytest_cache", ".ruff_cache", "runs", "reports", "out", "build", "dist"}
        return {
            p.name for p in ROOT.iterdir() if p.is_dir() and p.name not in skip and not p.name.endswith(".egg-info")
        }
    out = set()
    for f in files:
        parts = f.split("/")[:-1]
        out.update("/".join(parts[:n]) for n in (1, 2) if len(parts) >= n)
    return out


def test_the_layout_table_lists_every_folder_and_each_exists():
    listed = []
    for cells in _table_rows(_section("Layout")):
        m = re.fullmatch(r"`(\.?[\w/]+)/`", cells[0])
        assert m, f"layout row {cells}: the first cell is one `folder/`"
        listed.append(m[1])
    assert len(listed) == len(set(listed)), "a folder is listed twice"
    absent = [f for f in listed if not (ROOT / f).is_dir()]
    assert not absent, f"the layout table lists folders that are not there: {absent}"
    packages = {p.parent.relative_to(ROOT).as_posix() for top in ALLOWED for p in (ROOT / top).rglob("__init__.py")}
    missing = sorted((_tracked_folders() | packages) - set(listed))
    assert not missing, f"folders missing from the layout table of docs/ARCHITECTURE.md: {missing}"


# ------------------------------------------------------------------------------------------------
# speech in one room
# ------------------------------------------------------------------------------------------------
SPEECH = (
    "audio",
    "vad",
    "endpointing",
    "sources",
    "stt",
    "vosk_stream",
    "short_window",
    "commands",
    "frontend",
    "listener",
)


def test_speech_lives_in_corpus_speech_and_rl_eval_live_only_wires_it():
    for name in SPEECH:
        assert (ROOT / "corpus" / "speech" / f"{name}.py").is_file(), name
        assert f"`{name}.py`" in _section("Layout"), f"{name}.py: not in the layout row of corpus/speech/"
    left = [
        f"{where}/{n}.py" for where in ("corpus", "rl_eval/live") for n in SPEECH if (ROOT / where / f"{n}.py").exists()
    ]
    assert not left, f"speech modules outside corpus/speech/: {left}"
    # rl_eval/live keeps the wiring: the listener, endpointer, sources and engines are corpus.speech's
    speech_classes = {
        n
        for f in (ROOT / "corpus" / "speech").glob("*.py")
        for n, node in _defined(f).items()
        if isinstance(node, ast.ClassDef)
    }
    for f in sorted((ROOT / "rl_eval" / "live").glob("*.py")):
        again = {n for n, node in _defined(f).items() if isinstance(node, ast.ClassDef)} & speech_classes
        assert not again, f"{f.relative_to(ROOT)} defines speech classes again: {sorted(again)}"
    known = modules()
    listener_uses = {d.name for d in dependencies("corpus.speech.listener", known)}
    assert not [u for u in listener_uses if u.split(".")[0] == "rl_eval"], "the listener knows of RL"
    import corpus.speech.listener as listener
    import nli_taxonomy.timed as timed
    import rl_eval.commands as commands
    import rl_eval.live.loop as loop

    assert loop.LiveListener is listener.LiveListener and loop.describe_command is listener.describe_command
    assert commands.TimedInstruction is timed.TimedInstruction


def test_every_path_hears_commands_through_the_one_front_end():
    """nli transcribe (corpus.pipeline), nli live (rl_eval.live.session) and the RL voice channel
    (rl_eval.voice_cache) each use corpus.speech.frontend (a lazy import counts)."""
    known = modules()
    for user in ("corpus.pipeline", "rl_eval.live.session", "rl_eval.voice_cache"):
        used = {d.name for d in dependencies(user, known)}
        assert any(u == "corpus.speech.frontend" or u.startswith("corpus.speech.frontend.") for u in used), user


# ------------------------------------------------------------------------------------------------
# one source of truth
# ------------------------------------------------------------------------------------------------
NEW_SUBTYPE = """
  [[types.subtypes]]
  id = "pull_over"
  name = "Pull Over"
  description = "Brake to a stop at the side of the road."
  examples = ["Pull over here."]
  spoken = ["pull over"]
  implementation = { brake = 0.4, duration_s = 2.0 }

"""


def _taxonomy_with_a_new_subtype(tmp_path: Path):
    from nli_taxonomy.taxonomy import DEFAULT_TAXONOMY_PATH, load_taxonomy

    text = DEFAULT_TAXONOMY_PATH.read_text(encoding="utf-8")
    second_type = text.index("[[types]]", text.index("[[types]]") + 1)  # the end of the action type
    text = text[:second_type] + NEW_SUBTYPE.lstrip("\n") + text[second_type:]
    text = text.replace(
        "[safety]\n",
        '[safety]\npull_over = { min_confidence = 0.7, fallback = "slow_down", '
        'heard_near_nats = 2.0, heard_at_least = "slow_down" }\n',
        1,
    )
    path = tmp_path / "taxonomy.toml"
    path.write_text(text, encoding="utf-8")
    return load_taxonomy(path)


def test_a_new_subtype_reaches_every_part_from_the_taxonomy_file(tmp_path):
    from annotation.shortcuts import label_shortcuts, taxonomy_config, validate_labels
    from corpus.speech.frontend import command_phrases
    from nli_taxonomy import load_taxonomy
    from nli_taxonomy.instruction import ActionOverride, command_for
    from nli_taxonomy.interpreter import Interpreter
    from nli_taxonomy.keymap import Keymap
    from nli_taxonomy.model import ClassifierConfig
    from rl_eval.coach import SAYS, CoachConfig, SimulatedCoach
    from rl_eval.commands import InstructionQueue
    from rl_eval.live.loop import keymap

    tax = _taxonomy_with_a_new_subtype(tmp_path)
    shipped = load_taxonomy()
    assert "pull_over" not in shipped.label_names
    # the classifier's output names
    assert "pull_over" in tax.label_names and tax.type_of("pull_over") == "action"
    assert ClassifierConfig.for_taxonomy(tax).label_names == tax.label_names
    # one keymap: the annotation buttons, the terminal mode's keys, nli live's keys; no key taken twice
    km = Keymap.of(tax)
    key = km.labels["pull_over"]
    assert key not in km.commands and list(km.labels.values()).count(key) == 1
    buttons = {s["id"]: s["key"] for t in taxonomy_config(tax)["types"] for s in t["subtypes"]}
    assert buttons["pull_over"] == key == label_shortcuts(tax)["pull_over"]
    assert validate_labels(tax, ["pull_over"]) == ("pull_over",)
    assert keymap(tax)[key] == "pull_over"
    # its command, as the interpreter gives it; its safety rule, as the interpreter applies it
    cmd = command_for(tax, "pull_over")
    assert cmd == ActionOverride(steer=None, throttle_delta=None, brake=0.4, duration_s=2.0)
    stub = SimpleNamespace(label_names=tax.label_names, config=ClassifierConfig.for_taxonomy(tax), encoder_dir=tmp_path)
    interp = Interpreter(stub, tax, threshold=0.0, margin=0.0)
    names = tax.label_names

    def probs(p: float) -> np.ndarray:
        v = np.full(len(names), (1.0 - p) / (len(names) - 1))
        v[names.index("pull_over")] = p
        return v

    assert interp.decide(probs(0.9)) == ("pull_over", 0.9, cmd)
    doubtful, _, fallback = interp.decide(probs(0.5))
    assert doubtful == "slow_down" and fallback == command_for(tax, "slow_down")
    # the speech front end scores its spoken phrase, on every short utterance (an acoustic safety rule watches it)
    phrases, watched = command_phrases(tax)
    assert "pull over" in phrases and "pull over" in watched
    # the simulated coach can say it, and says it with the file's command
    says = replace(SAYS, about_to_hit="pull_over")
    coach = SimulatedCoach(CoachConfig(channel="oracle"), InstructionQueue(), taxonomy=tax, says=says)
    said = coach.speaker.say(coach.says.about_to_hit)
    assert said.subtype == "pull_over" and said.command == cmd


# ------------------------------------------------------------------------------------------------
# what the doc cites
# ------------------------------------------------------------------------------------------------
def test_the_nli_commands_named_exist():
    import click
    import typer

    from nli_coach.cli import app

    root = typer.main.get_command(app)
    named = set(re.findall(r"`nli ([a-z][\w-]*(?: [a-z][\w-]*)*)", DOC))
    assert {"transcribe", "train", "live", "rl compare", "corpus predict"} <= named, named
    for words in sorted(named):
        cmd = root
        for word in words.split():
            if not isinstance(cmd, click.Group):
                break  # an argument after the command
            assert word in cmd.commands, f"`nli {words}`: no command {word!r}"
            cmd = cmd.commands[word]


def test_every_test_the_doc_cites_exists():
    cited = _TEST_REF.findall(DOC)
    assert len(cited) >= 30, len(cited)
    for file, name in sorted(set(cited)):
        path = ROOT / "tests" / file
        assert path.is_file(), f"the doc cites {file}, which does not exist"
        node = _defined(path).get(name)
        assert isinstance(node, ast.FunctionDef), f"the doc cites tests/{file}::{name}, which does not exist"
