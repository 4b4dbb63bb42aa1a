"""One keymap, from the taxonomy file's ``[keys]``: a key labels the same subtype in the annotation app (web and
terminal mode) and in ``nli live``, and no key is taken twice, the apps' own command keys included."""

from __future__ import annotations

import io
import re
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from annotation.dataset import load_utterances
from annotation.shortcuts import command_keys, label_shortcuts, taxonomy_config
from annotation.store import AnnotationStore
from annotation.synthetic import make_fixture_dataset
from nli_coach.cli import app
from nli_taxonomy import TaxonomyError, load_taxonomy
from nli_taxonomy.keymap import Keymap
from nli_taxonomy.taxonomy import DEFAULT_TAXONOMY_PATH, parse_taxonomy

ROOT = Path(__file__).resolve().parents[1]


def test_every_subtype_has_one_key_and_no_key_is_taken_twice():
    tax = load_taxonomy()
    km = Keymap.of(tax)
    assert list(km.labels) == tax.label_names
    keys = list(km.labels.values()) + list(km.commands)
    assert len(keys) == len(set(keys)), "a key is taken twice"
    assert all(len(k) == 1 and k == k.lower() and not k.isspace() for k in keys)
    assert {"skip", "undo", "help", "quit"} <= set(km.commands.values())


def test_the_annotation_app_and_nli_live_use_the_same_keys():
    pytest.importorskip("gymnasium")
    from rl_eval.commands import InstructionQueue
    from rl_eval.live.loop import KeyboardShortcuts, keymap

    tax = load_taxonomy()
    labels = label_shortcuts(tax)
    assert labels == dict(Keymap.of(tax).labels)
    assert command_keys(tax) == dict(Keymap.of(tax).commands)
    served = {s["id"]: s["key"] for t in taxonomy_config(tax)["types"] for s in t["subtypes"]}
    assert served == labels and taxonomy_config(tax)["reserved_keys"] == command_keys(tax)
    live = keymap(tax)
    assert live == {labels[sid]: sid for sid in tax.actionable_ids()}  # the actionable subtypes, same keys
    queue = InstructionQueue()
    KeyboardShortcuts(tax, queue, stream=io.StringIO(labels["turn_left"] + labels["great"] + "\n"))._run()
    assert [i.instruction.subtype for i in queue.drain()] == ["turn_left", "great"]


def test_the_terminal_mode_labels_with_every_label_key(tmp_path):
    """Each label key typed alone labels its subtype: none is shadowed by a command (``q`` once was a label's
    key and quit instead)."""
    tax = load_taxonomy()
    keys = label_shortcuts(tax)
    data = make_fixture_dataset(tmp_path / "data", n_sessions=2, per_session=len(keys) // 2 + 1)
    quit_key = Keymap.of(tax).command_key("quit")
    answers = "".join(f"{keys[sid]}\n" for sid in tax.label_names) + f"{quit_key}\n"
    r = CliRunner().invoke(app, ["annotate", str(data), "--tui", "--no-model", "--annotator", "ana"], input=answers)
    assert r.exit_code == 0, r.output
    cur = AnnotationStore(data / "annotations" / "annotations.sqlite").current()
    ids = [it.item_id for it in load_utterances(data).items]
    assert [cur[i]["ana"].labels for i in ids[: len(keys)]] == [(sid,) for sid in tax.label_names]


def test_the_web_page_takes_its_own_keys_from_the_config():
    js = (ROOT / "annotation" / "static" / "app.js").read_text(encoding="utf-8")
    on_key = js[
        js.index("function onKey(") : js.index(
            "// ---------------------------------------------------------------- adjudication"
        )
    ]
    assert re.findall(r'case "(.)":', on_key) == [" "], "app.js hard-codes a command key: read reserved_keys"
    actions = set(re.findall(r'case "([a-z ]{2,})":', on_key))
    assert actions and actions <= set(command_keys(load_taxonomy()).values()), actions
    html = (ROOT / "annotation" / "static" / "index.html").read_text(encoding="utf-8")
    hints = re.findall(r"<kbd>([a-z?])</kbd>", html)
    assert hints == [], f"index.html shows command keys {hints} not filled from the config (kbd data-command)"


def _raw() -> dict:
    return tomllib.loads(DEFAULT_TAXONOMY_PATH.read_text(encoding="utf-8"))


@pytest.mark.parametrize(
    "keys, message",
    [
        ({"labels": "1234567890weryuiopdfghjklxcvm", "commands": {"1": "skip"}}, "taken twice"),
        ({"labels": "11234567890weryuiopdfghjkl", "commands": {}}, "taken twice"),
        ({"labels": "123", "commands": {}}, "only 3 label keys"),
        ({"labels": "1234567890weryuiopdfghjklxcvM", "commands": {}}, "not one lowercase key"),
        ({"labels": "1234567890weryuiopdfghjklxcvm"}, "expected a table"),
    ],
)
def test_the_loader_refuses_a_key_taken_twice_or_too_few_keys(keys, message):
    raw = _raw()
    raw["keys"] = keys
    with pytest.raises(TaxonomyError, match=message):
        parse_taxonomy(raw, "t.toml")


def test_a_taxonomy_file_without_keys_gets_the_shipped_keymap():
    raw = _raw()
    del raw["keys"]
    assert Keymap.of(parse_taxonomy(raw, "t.toml")) == Keymap.of(load_taxonomy())
