"""End to end in a real headless Chromium: open an item, play its audio, press a shortcut, reload,
see the label persisted; a second annotator labels the same item and the agreement changes."""

from __future__ import annotations

import os

import pytest

from annotation.dataset import load_utterances
from annotation.server import create_app
from annotation.session import AnnotationSession
from annotation.shortcuts import label_shortcuts
from annotation.store import AnnotationStore
from annotation.synthetic import make_fixture_dataset
from conftest import ServedApp, start_chromium, wait_for
from nli_taxonomy import load_taxonomy

pytestmark = pytest.mark.browser


@pytest.fixture()
def server(tmp_path):
    ds = make_fixture_dataset(tmp_path / "data", n_sessions=1, per_session=4)
    utts = load_utterances(ds)
    store = AnnotationStore(utts.default_db_path())
    session = AnnotationSession(utts, store, load_taxonomy())
    served = ServedApp(create_app(session))
    yield served.url, session
    served.stop()


@pytest.fixture()
def driver(tmp_path):
    d = start_chromium(tmp_path)
    yield d
    d.quit()


_wait = wait_for


def _enter_name(d, name):
    from selenium.webdriver.common.by import By

    _wait(lambda: d.execute_script("return document.getElementById('name-dialog').open"), what="name dialog")
    box = d.find_element(By.ID, "name-input")
    box.clear()
    box.send_keys(name)
    d.find_element(By.ID, "name-ok").click()


def _press(d, key):
    from selenium.webdriver.common.action_chains import ActionChains

    ActionChains(d).send_keys(key).perform()


def _pressed(d, label):
    return (
        d.execute_script(
            f"return document.querySelector('.label-btn[data-label={label}]').getAttribute('aria-pressed')"
        )
        == "true"
    )


def _agreement(d, expect):
    """The agreement tab's pair table once it shows ``expect`` (it re-renders after each fetch: read it in JS,
    so a replaced element is never a stale reference)."""
    from selenium.webdriver.common.by import By

    d.find_element(By.ID, "tab-agreement").click()
    read = "const e = document.getElementById('pairs'); return e ? e.innerText : '';"
    text = _wait(
        lambda: (lambda t: t if expect in t else "")(d.execute_script(read)), what=f"agreement table with {expect!r}"
    )
    d.find_element(By.ID, "tab-annotate").click()
    return text


def test_label_play_reload_second_annotator(server, driver, tmp_path):
    from selenium.webdriver.common.by import By

    url, session = server
    keys = label_shortcuts(session.taxonomy)
    d = driver
    d.get(url + "/")
    _enter_name(d, "ana")
    _wait(lambda: d.execute_script("return document.body.dataset.ready === '1'"), what="app ready")
    first = session.utterances.items[0].item_id
    assert d.find_element(By.ID, "item-id").text == first

    # the page offers exactly the taxonomy's subtypes, grouped by type, in file order, each with its key
    tax = session.taxonomy
    drawn = d.execute_script(
        "return [...document.querySelectorAll('#labels .label-group')].map(g => ({"
        " name: g.querySelector('.group-name').textContent,"
        " buttons: [...g.querySelectorAll('.label-btn')].map(b => [b.dataset.label, b.querySelector('kbd').textContent,"
        " b.querySelector('span').textContent])}))"
    )
    assert [g["name"] for g in drawn] == [t.name for t in tax.types]
    assert [b for g in drawn for b in g["buttons"]] == [
        [s.id, keys[s.id], s.name] for t in tax.types for s in t.subtypes
    ]
    orders = d.execute_script("return [...document.querySelectorAll('#order option')].map(o => o.value)")
    from annotation.session import Order

    assert orders == [o.value for o in Order]

    # play the audio slice: the element really plays (currentTime advances)
    d.find_element(By.ID, "play").click()
    _wait(
        lambda: d.execute_script(
            "const a=document.getElementById('audio'); return !a.paused && a.currentTime > 0.05 || a.ended"
        ),
        what="audio playing",
    )
    assert d.execute_script("return document.getElementById('audio').duration") > 0.3

    # press the Stop and Causal shortcuts in quick succession (multi-label): each is saved at once, none lost
    _press(d, keys["stop"] + keys["causal"])
    _wait(lambda: _pressed(d, "stop") and _pressed(d, "causal"), what="stop + causal selected")
    _wait(
        lambda: (
            (session.store.current().get(first, {}).get("ana") or None)
            and session.store.current()[first]["ana"].labels == ("stop", "causal")
        ),
        what="label stored",
    )

    # fix the transcript (t, type, Enter): saved as a new version, the original is kept and shown
    original = session.utterances.items[0].text
    _press(d, "t")
    box = d.find_element(By.ID, "transcript")
    box.clear()
    box.send_keys("Stop at the sign, there is a sign.\n")
    _wait(lambda: first in session.store.transcripts(), what="transcript saved")
    assert session.store.transcripts()[first][0] == "Stop at the sign, there is a sign."
    _wait(lambda: original in d.find_element(By.ID, "original").text, what="original shown")
    # undo (z) takes back the last action (the edit), not the labels
    _press(d, "z")
    _wait(lambda: first not in session.store.transcripts(), what="edit undone")
    assert session.store.current()[first]["ana"].labels == ("stop", "causal")

    # reload: the same item comes back with the label on
    d.refresh()
    _wait(lambda: d.execute_script("return document.body.dataset.ready === '1'"), what="app ready after reload")
    assert d.find_element(By.ID, "item-id").text == first
    assert (
        _pressed(d, "stop") and _pressed(d, "causal") and "1/4 labeled" in d.find_element(By.ID, "progress-text").text
    )
    assert "needs two annotators" in _agreement(d, "needs two annotators")

    # a second annotator on the same item: first disagrees, then agrees; the agreement follows
    d.find_element(By.ID, "change-name").click()
    _enter_name(d, "ben")
    _wait(lambda: d.find_element(By.ID, "annotator-name").text == "ben", what="ben")
    _wait(
        lambda: d.find_element(By.ID, "item-id").text == first and not _pressed(d, "stop"),
        what="ben's view of the item",
    )
    _press(d, keys["good"])
    _wait(lambda: session.store.current()[first].get("ben") is not None, what="ben's label stored")
    row = _agreement(d, "0.000")
    assert "ana / ben" in row and "0.000" in row  # 1 item, they disagree
    _press(d, keys["good"])  # toggle off
    _wait(lambda: "ben" not in session.store.current()[first], what="ben's label cleared")
    _press(d, keys["stop"])
    _wait(lambda: session.store.current()[first].get("ben") is not None, what="ben agrees")
    row = _agreement(d, "1.000")
    assert "ana / ben" in row and "1.000" in row

    # same primary label but ana also said Causal: the item is listed in the disagreements view
    d.find_element(By.ID, "tab-adjudicate").click()
    _wait(lambda: first in d.find_element(By.ID, "dis-list").text, what="the item among the disagreements")
    # adjudicate it in the web view: choose Stop + Causal and save the gold label
    card = d.find_element(By.CSS_SELECTOR, f".dis[data-item='{first}']")
    for lab in ("stop", "causal"):
        card.find_element(By.CSS_SELECTOR, f".gold-row .label-btn[data-label={lab}]").click()
    card.find_element(By.CSS_SELECTOR, ".save-gold").click()
    _wait(lambda: session.store.adjudications().get(first) == (("stop", "causal"), "ben"), what="gold label stored")
    d.find_element(By.ID, "tab-annotate").click()
    _press(d, keys["causal"])
    _wait(lambda: session.store.current()[first]["ben"].labels == ("stop", "causal"), what="ben adds causal")
    d.find_element(By.ID, "tab-adjudicate").click()
    _wait(lambda: "No disagreements" in d.find_element(By.ID, "dis-list").text, what="no disagreements")
    d.find_element(By.ID, "tab-annotate").click()
    shot = os.environ.get("NLI_SCREENSHOT_DIR")
    d.save_screenshot(str((shot and os.path.join(shot, "annotate.png")) or tmp_path / "annotate.png"))
