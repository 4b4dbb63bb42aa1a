"""Issue 21 (4), team annotation: roles (only an adjudicator decides gold, only on a disagreement or a forced review
logged as such, never in their own favour without a second adjudicator), server-side login sessions that logout
revokes, and failed logins rate-limited per user and per client address."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from annotation.dataset import load_utterances
from annotation.gold import gold_labels
from annotation.server import ServerSecurity, create_app
from annotation.session import AnnotationSession
from annotation.store import AnnotationStore
from annotation.synthetic import make_fixture_dataset
from annotation.users import CSRF_HEADER, UserStore
from nli_coach.cli import app as nli_app
from nli_taxonomy import load_taxonomy

BASE = "http://127.0.0.1:8765"
I0, I1, I2, I3 = "s00-0000", "s00-0001", "s00-0002", "s00-0003"
runner = CliRunner()


@pytest.fixture()
def dataset(tmp_path):
    return make_fixture_dataset(tmp_path / "data", n_sessions=1, per_session=4)


def _team(dataset, users=None):
    utts = load_utterances(dataset)
    db = utts.default_db_path()
    store = AnnotationStore(db)
    users = users or UserStore(db)
    tokens = {n: users.add(n) for n in ("ana", "ben")}
    tokens.update({n: users.add(n, role="adjudicator") for n in ("lead", "lead2")})
    session = AnnotationSession(utts, store, load_taxonomy())
    sec = ServerSecurity(bind_host="127.0.0.1", port=8765, users=users)
    return create_app(session, sec), session, tokens, users


@pytest.fixture()
def team(dataset):
    app, session, tokens, users = _team(dataset)
    return TestClient(app, base_url=BASE), session, tokens, users


def _h(tok):
    return {"Authorization": f"Bearer {tok}"}


def _label(c, tok, item, labels):
    r = c.post(f"/api/items/{item}/label", json={"labels": labels}, headers=_h(tok))
    assert r.status_code == 200, r.text


def _adj(c, tok, item, labels, **kw):
    return c.post(f"/api/items/{item}/adjudicate", json={"labels": labels, **kw}, headers=_h(tok))


# --------------------------------------------------------------------------- roles
def test_users_add_takes_a_role_and_list_shows_it(dataset):
    r = runner.invoke(nli_app, ["annotate", "users", "add", str(dataset), "lead", "--role", "adjudicator"])
    assert r.exit_code == 0 and "adjudicator" in r.output, r.output
    r = runner.invoke(nli_app, ["annotate", "users", "add", str(dataset), "ana"])
    assert r.exit_code == 0 and "annotator" in r.output, r.output
    r = runner.invoke(nli_app, ["annotate", "users", "list", str(dataset)])
    assert r.exit_code == 0
    lines = {ln.split()[0]: ln for ln in r.output.splitlines() if ln.startswith("  ")}
    assert "adjudicator" in lines["lead"] and "annotator" in lines["ana"] and "adjudicator" not in lines["ana"], (
        r.output
    )
    r = runner.invoke(nli_app, ["annotate", "users", "add", str(dataset), "cho", "--role", "boss"])
    assert r.exit_code == 2 and "'boss'" in r.output and "adjudicator" in r.output, r.output
    assert "cho" not in [u["name"] for u in UserStore(dataset / "annotations" / "annotations.sqlite").list()]


def test_a_store_made_before_roles_keeps_working(tmp_path):
    """Users and events written by the version before roles: the users stay annotators with working tokens, and a
    single-user adjudication of a disagreement stays gold."""
    from annotation.users import _hash

    db = tmp_path / "old.sqlite"
    st = AnnotationStore(db)
    st.record("u1", "ana", "label", labels=["stop"])
    st.record("u1", "ben", "label", labels=["good"])
    st.record("u1", "lead", "adjudicate", labels=["stop"])
    st.close()
    conn = sqlite3.connect(db)  # what the previous version left: no role / review columns, schema 1, old users table
    conn.executescript(
        "ALTER TABLE events DROP COLUMN review; ALTER TABLE events DROP COLUMN role; "
        "UPDATE meta SET value='1' WHERE key='schema_version';"
    )
    tok = "nli_0123456789ab_" + "x" * 43
    salt = "00" * 16
    conn.execute(
        "CREATE TABLE users (name TEXT PRIMARY KEY, key_id TEXT NOT NULL UNIQUE, salt TEXT NOT NULL, "
        "token_sha256 TEXT NOT NULL, created_at TEXT NOT NULL)"
    )
    conn.execute(
        "INSERT INTO users VALUES ('zoe', '0123456789ab', ?, ?, '2024-01-01T00:00:00+00:00')", (salt, _hash(salt, tok))
    )
    conn.commit()
    conn.close()
    # a role-less adjudication is a single user's while the database has no accounts; with zoe's account it is
    # nobody's known adjudicator (old team-mode adjudications were any annotator's), so it is not gold
    users = UserStore(db)
    assert users.verify(tok) == "zoe" and users.role("zoe") == "annotator"
    assert [u["role"] for u in users.list()] == ["annotator"]
    st = AnnotationStore(db)
    assert (
        gold_labels(st) == {}
    )  # a role-less adjudication in a database with accounts: nobody knows it was an adjudicator
    users.remove("zoe")
    g = gold_labels(st)
    assert g["u1"].labels == ("stop",) and g["u1"].how == "adjudicated"
    assert st.events()[-1].role is None


def test_only_an_adjudicator_adjudicates_and_the_log_says_who(team):
    c, session, tok, _ = team
    _label(c, tok["ana"], I0, ["stop"])
    _label(c, tok["ben"], I0, ["good"])
    r = _adj(c, tok["ana"], I0, ["stop"])  # the probe: ana decides her own disagreement
    assert r.status_code == 403 and "adjudicator" in r.json()["error"] and "'ana'" in r.json()["error"], r.text
    r = _adj(c, tok["ben"], I0, ["good"])
    assert r.status_code == 403
    assert [e.action for e in session.store.events()] == ["label", "label"]
    r = _adj(c, tok["lead"], I0, ["good"])
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["gold"] == ["good"] and body["event"]["annotator"] == "lead" and body["event"]["role"] == "adjudicator"
    assert body["event"]["review"] == "disagreement"
    assert gold_labels(session.store)[I0].labels == ("good",) and gold_labels(session.store)[I0].annotators == ("lead",)
    assert c.get("/api/session", headers=_h(tok["lead"])).json()["role"] == "adjudicator"
    assert c.get("/api/session", headers=_h(tok["ana"])).json()["role"] == "annotator"


def test_an_item_without_a_disagreement_needs_a_forced_review_logged_as_such(team):
    c, session, tok, _ = team
    r = _adj(c, tok["lead"], I1, ["stop"])  # nobody labeled it
    assert r.status_code == 409 and "no disagreement" in r.json()["error"] and "force" in r.json()["error"], r.text
    _label(c, tok["ana"], I2, ["stop"])
    _label(c, tok["ben"], I2, ["stop"])
    assert _adj(c, tok["lead"], I2, ["good"]).status_code == 409  # they agree: nothing to decide
    r = _adj(c, tok["lead"], I1, ["stop"], force=True)
    assert r.status_code in (400, 422) and "reason" in r.text, r.text
    r = _adj(c, tok["lead"], I1, ["stop"], force=True, reason="spot check of the model's misses")
    assert r.status_code == 200, r.text
    ev = session.store.events(item_id=I1)[-1]
    assert ev.action == "adjudicate" and ev.review == "forced" and ev.note == "spot check of the model's misses"
    assert ev.annotator == "lead" and ev.role == "adjudicator"
    assert gold_labels(session.store)[I1].how == "adjudicated"
    r = _adj(c, tok["ana"], I3, ["stop"], force=True, reason="me")
    assert r.status_code == 403  # forcing does not make an annotator an adjudicator


def test_never_in_their_own_favour_unless_a_second_adjudicator_agrees(team):
    c, session, tok, _ = team
    _label(c, tok["lead2"], I0, ["stop"])  # an adjudicator who also labeled the item
    _label(c, tok["ana"], I0, ["good"])
    r = _adj(c, tok["lead2"], I0, ["stop"])
    assert r.status_code == 200, r.text
    assert r.json()["gold"] is None and "second adjudicator" in r.json()["pending"], r.json()
    assert I0 not in gold_labels(session.store)
    (d,) = c.get("/api/disagreements", headers=_h(tok["lead"])).json()["items"]
    assert d["gold"] is None and d["pending"] and d["pending"][0]["adjudicator"] == "lead2"
    r = _adj(c, tok["lead2"], I0, ["good"])  # against their own label: fine alone
    assert r.status_code == 200 and r.json()["gold"] == ["good"]
    r = _adj(
        c, tok["lead2"], I0, ["stop"]
    )  # back in their own favour: pending again, the earlier gold is replaced by it
    assert r.json()["gold"] is None
    r = _adj(c, tok["lead"], I0, ["stop"])  # a second adjudicator agrees
    assert r.status_code == 200 and r.json()["gold"] == ["stop"]
    g = gold_labels(session.store)[I0]
    assert g.labels == ("stop",) and set(g.annotators) == {"lead", "lead2"}


def test_the_export_writes_adjudicated_only_for_valid_adjudications(dataset, tmp_path):
    """Events already in the log (written by the version before roles, or straight into the store) that break the
    rules are not gold: an annotator's adjudication in their own favour, and gold on an item nobody labelled."""
    app, session, tok, _ = _team(dataset)
    st = session.store
    st.record(I0, "ana", "label", labels=["stop"])
    st.record(I0, "ben", "label", labels=["good"])
    st.record(I0, "ana", "adjudicate", labels=["stop"])  # ana's token did this before roles
    st.record(I1, "ana", "adjudicate", labels=["turn_left"])  # gold on an item nobody labelled
    st.record(I2, "ana", "label", labels=["stop"])
    st.record(I3, "ben", "label", labels=["good"])
    r = runner.invoke(nli_app, ["annotate", "export", str(dataset), "--out", str(tmp_path / "gold"), "--no-model"])
    assert r.exit_code == 0, r.output
    recs = {
        json.loads(x)["id"]: json.loads(x)
        for s in ("train", "validation", "test")
        for x in (tmp_path / "gold" / f"{s}.jsonl").read_text().splitlines()
    }
    assert set(recs) == {I2, I3}, recs
    assert {x["source"] for x in recs.values()} == {"annotation/unanimous"}


def test_single_user_mode_adjudicates_disagreements_only(dataset, tmp_path):
    session = AnnotationSession(load_utterances(dataset), AnnotationStore(tmp_path / "s.sqlite"), load_taxonomy())
    c = TestClient(create_app(session), base_url=BASE)
    c.post(f"/api/items/{I0}/label", json={"annotator": "ana", "labels": ["stop"]})
    c.post(f"/api/items/{I0}/label", json={"annotator": "ben", "labels": ["good"]})
    r = c.post(f"/api/items/{I1}/adjudicate", json={"annotator": "lead", "labels": ["stop"]})
    assert r.status_code == 409
    r = c.post(f"/api/items/{I0}/adjudicate", json={"annotator": "ana", "labels": ["stop"]})
    assert r.status_code == 200 and r.json()["gold"] is None  # her own label: not gold alone
    r = c.post(f"/api/items/{I0}/adjudicate", json={"annotator": "lead", "labels": ["good"]})
    assert r.status_code == 200 and r.json()["gold"] == ["good"] and r.json()["event"]["role"] == "single-user"


def test_cli_adjudicate_refuses_an_annotator_of_a_team_dataset(dataset):
    db = dataset / "annotations" / "annotations.sqlite"
    users = UserStore(db)
    users.add("ana")
    users.add("lead", role="adjudicator")
    st = AnnotationStore(db)
    st.record(I0, "ana", "label", labels=["stop"])
    st.record(I0, "ben", "label", labels=["good"])
    r = runner.invoke(nli_app, ["annotate", "adjudicate", str(dataset), "--annotator", "ana"], input="ana\n")
    assert r.exit_code == 2 and "adjudicator" in r.output and "--role adjudicator" in r.output, r.output
    r = runner.invoke(nli_app, ["annotate", "adjudicate", str(dataset), "--annotator", "nobody"], input="ana\n")
    assert r.exit_code == 2 and "nobody" in r.output, r.output
    r = runner.invoke(nli_app, ["annotate", "adjudicate", str(dataset), "--annotator", "lead"], input="ben\n")
    assert r.exit_code == 0, r.output
    assert gold_labels(AnnotationStore(db))[I0].labels == ("good",)


# --------------------------------------------------------------------------- sessions: logout revokes
def test_logout_revokes_the_session_on_the_server(team):
    c, session, tok, users = team
    r = c.post("/api/login", json={"token": tok["ana"]})
    assert r.status_code == 200
    sid = c.cookies.get("nli_annotate_8765")
    assert (
        sid and sid != tok["ana"] and tok["ana"] not in r.headers["set-cookie"]
    )  # the cookie is a session id, not the token
    csrf = r.json()["csrf"]
    raw = b"".join(p.read_bytes() for p in (Path(session.store.path + s) for s in ("", "-wal")) if p.exists())
    assert sid.encode() not in raw  # stored hashed
    old = {"Cookie": f"nli_annotate_8765={sid}"}
    fresh = TestClient(c.app, base_url=BASE)
    assert fresh.get("/api/config", headers=old).status_code == 200
    assert c.post("/api/logout", json={}, headers={CSRF_HEADER: csrf}).status_code == 200
    assert fresh.get("/api/config", headers=old).status_code == 401  # the old cookie no longer works
    r = fresh.post(f"/api/items/{I0}/label", json={"labels": ["stop"]}, headers={**old, CSRF_HEADER: csrf})
    assert r.status_code == 401 and session.store.events() == []
    assert fresh.get("/api/session", headers=old).json()["annotator"] is None
    assert c.get("/api/config", headers=_h(tok["ana"])).status_code == 200  # the token itself still works


def test_sessions_expire_and_die_with_their_user(team, monkeypatch):
    import annotation.users as users_mod

    c, _, tok, users = team
    c.post("/api/login", json={"token": tok["ben"]})
    assert c.get("/api/config").status_code == 200
    t0 = users_mod.time.time()
    monkeypatch.setattr(users_mod.time, "time", lambda: t0 + users_mod.SESSION_TTL_S + 1)
    assert c.get("/api/config").status_code == 401
    monkeypatch.undo()
    c.post("/api/login", json={"token": tok["ben"]})
    assert c.get("/api/config").status_code == 200
    users.add("ben", replace=True)  # a new token ends the sessions of the old one
    assert c.get("/api/config").status_code == 401
    c.post("/api/login", json={"token": tok["ana"]})
    assert c.get("/api/config").status_code == 200
    users.remove("ana")
    assert c.get("/api/config").status_code == 401


# --------------------------------------------------------------------------- failed logins are rate-limited
def test_failed_logins_are_limited_per_address(dataset, monkeypatch):
    import annotation.security as sec_mod

    app, _, tok, _ = _team(dataset)
    now = [1000.0]
    monkeypatch.setattr(sec_mod, "_clock", lambda: now[0])
    c = TestClient(app, base_url=BASE, client=("10.0.0.1", 5000))
    for i in range(5):
        r = c.post("/api/login", json={"token": f"nli_00000000000{i}_" + "y" * 43})
        assert r.status_code == 401, (i, r.text)
    r = c.post("/api/login", json={"token": tok["ana"]})  # even the right token: this address is waiting
    assert r.status_code == 429 and "set-cookie" not in r.headers
    assert 1 <= int(r.headers["retry-after"]) <= 60 and "too many failed logins" in r.json()["error"]
    assert c.get("/api/config", headers=_h("nli_000000000009_" + "z" * 43)).status_code == 429  # bearer guesses too
    other = TestClient(app, base_url=BASE, client=("10.0.0.2", 5000))
    assert other.post("/api/login", json={"token": tok["ana"]}).status_code == 200  # another address is not held up
    now[0] += 61
    assert c.post("/api/login", json={"token": tok["ana"]}).status_code == 200


def test_failed_logins_are_limited_per_user(dataset, monkeypatch):
    import annotation.security as sec_mod

    app, _, tok, _ = _team(dataset)
    now = [1000.0]
    monkeypatch.setattr(sec_mod, "_clock", lambda: now[0])
    wrong = (
        tok["ana"][:17] + ("A" if tok["ana"][17] != "A" else "B") + tok["ana"][18:]
    )  # ana's key id, a guessed secret
    for i in range(5):  # from five addresses, so no address reaches its limit
        cl = TestClient(app, base_url=BASE, client=(f"10.0.1.{i}", 5000))
        assert cl.post("/api/login", json={"token": wrong}).status_code == 401
    c = TestClient(app, base_url=BASE, client=("10.0.2.1", 5000))
    r = c.post("/api/login", json={"token": tok["ana"]})
    assert r.status_code == 429 and "'ana'" in r.json()["error"] and int(r.headers["retry-after"]) >= 1, r.text
    assert c.get("/api/config", headers=_h(tok["ana"])).status_code == 429
    assert c.post("/api/login", json={"token": tok["ben"]}).status_code == 200  # ben is not held up
    now[0] += 61
    assert c.post("/api/login", json={"token": tok["ana"]}).status_code == 200


def test_a_retried_adjudication_gets_its_event_back_after_the_disagreement_is_gone(team):
    c, session, tok, _ = team
    _label(c, tok["ana"], I0, ["stop"])
    _label(c, tok["ben"], I0, ["good"])
    first = _adj(c, tok["lead"], I0, ["good"], event_id="adj-1")
    assert first.status_code == 200
    _label(c, tok["ana"], I0, ["good"])  # they agree now: a new adjudication would be refused
    assert _adj(c, tok["lead"], I0, ["stop"]).status_code == 409
    again = _adj(c, tok["lead"], I0, ["good"], event_id="adj-1")  # the lost answer's retry: the same event
    assert again.status_code == 200 and again.json()["event"]["seq"] == first.json()["event"]["seq"]
    assert (
        _adj(c, tok["lead"], I0, ["stop"], event_id="adj-1").status_code == 409
    )  # another payload: the usual conflict
