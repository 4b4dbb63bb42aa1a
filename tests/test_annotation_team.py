"""Team mode: one token per annotator (`nli annotate users ...`), every write bound to the token's annotator,
CSRF and origin checks, clear 401/403 answers, the refusal to serve a non-loopback address without tokens,
and a short version of the 10-annotator load test with kill -9."""

from __future__ import annotations

import re
import socket
import sqlite3
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from annotation.dataset import load_utterances
from annotation.server import ServerSecurity, create_app
from annotation.session import AnnotationSession
from annotation.store import AnnotationStore
from annotation.synthetic import make_fixture_dataset
from annotation.users import CSRF_HEADER, UserError, UserStore, csrf_for
from nli_coach.cli import app as nli_app
from nli_taxonomy import load_taxonomy

ITEM = "s00-0000"
LABEL = f"/api/items/{ITEM}/label"
BASE = "http://127.0.0.1:8765"
runner = CliRunner()
TOKEN_RE = re.compile(r"\bnli_[0-9a-f]{12}_[A-Za-z0-9_-]{40,}\b")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_fixture_dataset(tmp_path_factory.mktemp("team") / "data", n_sessions=1, per_session=3)


@pytest.fixture()
def team(dataset, tmp_path):
    db = tmp_path / "a.sqlite"
    users = UserStore(db)
    tokens = {n: users.add(n) for n in ("ana", "ben")}
    session = AnnotationSession(load_utterances(dataset), AnnotationStore(db), load_taxonomy())
    app = create_app(session, ServerSecurity(bind_host="127.0.0.1", port=8765, users=users))
    return TestClient(app, base_url=BASE), session, tokens, users


def _bearer(tok):
    return {"Authorization": f"Bearer {tok}"}


# --- the user store -------------------------------------------------------------------------------------


def test_tokens_are_stored_hashed_and_verified(tmp_path):
    db = tmp_path / "u.sqlite"
    users = UserStore(db)
    tok = users.add("ana")
    assert TOKEN_RE.fullmatch(tok), tok
    assert users.verify(tok) == "ana"
    assert users.verify(tok[:-1] + ("A" if tok[-1] != "A" else "B")) is None
    assert users.verify("") is None and users.verify("nli_zz_zz") is None and users.verify("garbage") is None
    raw = (
        db.read_bytes() + (tmp_path / "u.sqlite-wal").read_bytes()
        if (tmp_path / "u.sqlite-wal").exists()
        else db.read_bytes()
    )
    assert tok.encode() not in raw and tok[17:].encode() not in raw  # only a salted hash is kept
    row = sqlite3.connect(db).execute("SELECT * FROM users").fetchone()
    assert tok not in [str(v) for v in row]
    with pytest.raises(UserError, match="already"):
        users.add("ana")
    tok2 = users.add("ana", replace=True)
    assert users.verify(tok) is None and users.verify(tok2) == "ana"
    assert [u["name"] for u in users.list()] == ["ana"]
    assert users.remove("ana") and users.verify(tok2) is None and not users.remove("ana")
    with pytest.raises(UserError):
        users.add("  ")


def test_counting_users_creates_nothing(tmp_path):
    assert UserStore.count_in(tmp_path / "nope" / "a.sqlite") == 0
    assert not (tmp_path / "nope").exists()
    AnnotationStore(tmp_path / "plain.sqlite").close()  # an annotation db without a users table
    assert UserStore.count_in(tmp_path / "plain.sqlite") == 0


def test_users_cli_add_list_remove(dataset):
    r = runner.invoke(nli_app, ["annotate", "users", "add", str(dataset), "cho"])
    assert r.exit_code == 0, r.output
    (tok,) = TOKEN_RE.findall(r.output)
    assert "shown once" in r.output and "Authorization: Bearer" in r.output
    db = dataset / "annotations" / "annotations.sqlite"
    assert UserStore(db).verify(tok) == "cho"
    r = runner.invoke(nli_app, ["annotate", "users", "list", str(dataset)])
    assert r.exit_code == 0 and "cho" in r.output and tok not in r.output and not TOKEN_RE.findall(r.output)
    r = runner.invoke(nli_app, ["annotate", "users", "add", str(dataset), "cho"])
    assert r.exit_code == 2 and "already" in r.output and "--replace" in r.output
    r = runner.invoke(nli_app, ["annotate", "users", "remove", str(dataset), "cho"])
    assert r.exit_code == 0 and "removed" in r.output
    assert UserStore(db).verify(tok) is None
    r = runner.invoke(nli_app, ["annotate", "users", "remove", str(dataset), "cho"])
    assert r.exit_code == 2 and "no annotator" in r.output


# --- serving: non-loopback needs tokens ----------------------------------------------------------------------


def test_public_host_without_tokens_is_refused_and_says_how(tmp_path):
    ds = make_fixture_dataset(tmp_path / "d", n_sessions=1, per_session=2)
    for extra in ([], ["--allow-remote"], ["--team"]):
        host = "127.0.0.1" if extra == ["--team"] else "0.0.0.0"
        r = runner.invoke(nli_app, ["annotate", str(ds), "--host", host, "--no-model", *extra])
        assert r.exit_code == 2, r.output
        assert "nli annotate users add" in r.output and "token" in r.output, r.output
    assert not (ds / "annotations").exists()  # refused before creating anything


def test_public_host_with_tokens_gets_past_the_auth_check(tmp_path):
    ds = make_fixture_dataset(tmp_path / "d", n_sessions=1, per_session=2)
    UserStore(ds / "annotations" / "annotations.sqlite").add("ana")
    with socket.socket() as s:  # stop at the port check, so no public socket is ever opened by the test
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        r = runner.invoke(nli_app, ["annotate", str(ds), "--host", "0.0.0.0", "--port", str(port), "--no-model"])
    assert r.exit_code != 0 and "in use" in r.output and "users add" not in r.output, r.output


def test_allowed_host_needs_team_mode(dataset):
    r = runner.invoke(nli_app, ["annotate", str(dataset), "--allowed-host", "annot.lab", "--no-model"])
    assert r.exit_code == 2 and "--team" in r.output


# --- the API in team mode -------------------------------------------------------------------------------


def test_unauthenticated_requests_are_401_with_a_message(team):
    c, session, _, _ = team
    for method, path in (
        ("get", "/api/config"),
        ("get", "/api/queue?annotator=ana"),
        ("get", f"/api/items/{ITEM}?annotator=ana"),
        ("get", "/media/audio/s00-0000.wav"),
        ("get", "/api/agreement"),
        ("get", "/api/disagreements"),
    ):
        r = getattr(c, method)(path)
        assert r.status_code == 401, path
        assert "token" in r.json()["error"] and r.headers["www-authenticate"].startswith("Bearer")
    for path, body in (
        (LABEL, {"annotator": "ana", "labels": ["stop"]}),
        ("/api/undo", {"annotator": "ana"}),
        (f"/api/items/{ITEM}/skip", {"annotator": "ana"}),
        (f"/api/items/{ITEM}/adjudicate", {"labels": ["stop"]}),
    ):
        r = c.post(path, json=body)
        assert r.status_code == 401, path
    r = c.post(LABEL, json={"labels": ["stop"]}, headers=_bearer("nli_000000000000_" + "x" * 43))
    assert r.status_code == 401 and "not valid" in r.json()["error"]
    assert session.store.events() == []
    # the page itself loads, so the login box can be shown
    assert c.get("/").status_code == 200 and c.get("/static/app.js").status_code == 200
    assert c.get("/api/session").json() == {"team": True, "annotator": None, "role": None, "csrf": None}


def test_writes_are_bound_to_the_tokens_annotator(team):
    c, session, tokens, _ = team
    r = c.post(LABEL, json={"labels": ["stop"]}, headers=_bearer(tokens["ana"]))
    assert r.status_code == 200 and r.json()["event"]["annotator"] == "ana"
    r = c.post(LABEL, json={"annotator": "ana", "labels": ["stop", "causal"]}, headers=_bearer(tokens["ana"]))
    assert r.status_code == 200
    r = c.post(LABEL, json={"annotator": "ben", "labels": ["good"]}, headers=_bearer(tokens["ana"]))
    assert r.status_code == 403 and "'ana'" in r.json()["error"] and "'ben'" in r.json()["error"]
    r = c.post(
        f"/api/items/{ITEM}/adjudicate", json={"annotator": "lead", "labels": ["stop"]}, headers=_bearer(tokens["ben"])
    )
    assert r.status_code == 403
    r = c.post(f"/api/items/{ITEM}/adjudicate", json={"labels": ["stop"]}, headers=_bearer(tokens["ben"]))
    assert r.status_code == 403 and "only an adjudicator" in r.json()["error"]  # ben is an annotator (issue 21, 4)
    r = c.post("/api/undo", json={}, headers=_bearer(tokens["ana"]))
    assert r.status_code == 200 and r.json()["item_id"] == ITEM
    assert c.get("/api/queue", params={"annotator": "ben"}, headers=_bearer(tokens["ana"])).status_code == 403
    q = c.get("/api/queue", headers=_bearer(tokens["ana"])).json()  # no annotator: the token's
    assert q["progress"]["labeled"] == 1
    assert session.store.current()[ITEM]["ana"].labels == ("stop",)
    assert {e.annotator for e in session.store.events()} == {"ana"}


def test_removed_annotator_is_locked_out_at_once(team):
    c, _, tokens, users = team
    assert c.post(LABEL, json={"labels": ["stop"]}, headers=_bearer(tokens["ben"])).status_code == 200
    users.remove("ben")
    r = c.post(LABEL, json={"labels": ["good"]}, headers=_bearer(tokens["ben"]))
    assert r.status_code == 401


def test_cookie_login_needs_the_csrf_header_for_writes(team):
    c, session, tokens, _ = team
    r = c.post("/api/login", json={"token": "nope"})
    assert r.status_code == 401 and "not valid" in r.json()["error"]
    r = c.post("/api/login", json={"token": tokens["ana"]})
    assert r.status_code == 200 and r.json()["annotator"] == "ana"
    csrf = r.json()["csrf"]
    cookie = r.headers["set-cookie"]
    sid = c.cookies.get("nli_annotate_8765")  # a server-side session id, not the token
    assert csrf == csrf_for(sid) and csrf != tokens["ana"] and tokens["ana"] not in cookie
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie.replace("Strict", "strict")
    assert c.get("/api/config").status_code == 200  # reads ride on the cookie (media too)
    assert c.get("/media/audio/s00-0000.wav").status_code == 200
    assert c.get("/api/session").json() == {"team": True, "annotator": "ana", "role": "annotator", "csrf": csrf}
    r = c.post(LABEL, json={"labels": ["stop"]})
    assert r.status_code == 403 and CSRF_HEADER in r.json()["error"]
    r = c.post(LABEL, json={"labels": ["stop"]}, headers={CSRF_HEADER: "0" * len(csrf)})
    assert r.status_code == 403
    r = c.post(LABEL, json={"labels": ["stop"]}, headers={CSRF_HEADER: csrf, "Origin": "http://127.0.0.1:9999"})
    assert r.status_code == 403 and "Origin" in r.json()["error"]
    assert session.store.events() == []
    r = c.post(LABEL, json={"labels": ["stop"]}, headers={CSRF_HEADER: csrf, "Origin": BASE})
    assert r.status_code == 200 and r.json()["event"]["annotator"] == "ana"
    assert c.post("/api/logout", json={}, headers={CSRF_HEADER: csrf}).status_code == 200
    assert c.get("/api/config").status_code == 401


def test_login_from_another_origin_is_refused(team):
    c, _, tokens, _ = team
    r = c.post("/api/login", json={"token": tokens["ana"]}, headers={"Origin": "http://attacker.example"})
    assert r.status_code == 403 and "set-cookie" not in r.headers


def test_team_mode_host_names(dataset, tmp_path):
    db = tmp_path / "h.sqlite"
    users = UserStore(db)
    tok = users.add("ana")
    session = AnnotationSession(load_utterances(dataset), AnnotationStore(db), load_taxonomy())
    sec = ServerSecurity(bind_host="0.0.0.0", port=8765, users=users, allowed_hosts=("annot.lab",))
    c = TestClient(create_app(session, sec), base_url="http://annot.lab:8765")
    h = _bearer(tok)
    assert c.get("/api/config", headers=h).status_code == 200
    assert (
        c.get("/api/config", headers={**h, "Host": "192.168.1.10:8765"}).status_code == 200
    )  # an IP literal cannot be rebound
    assert c.get("/api/config", headers={**h, "Host": "attacker.example:8765"}).status_code == 421
    r = c.post(LABEL, json={"labels": ["stop"]}, headers={**h, "Origin": "https://annot.lab"})  # behind a TLS proxy
    assert r.status_code == 200
    r = c.post(LABEL, json={"labels": ["stop"]}, headers={**h, "Origin": "http://attacker.example:8765"})
    assert r.status_code == 403


def test_single_user_mode_is_unchanged(dataset, tmp_path):
    session = AnnotationSession(load_utterances(dataset), AnnotationStore(tmp_path / "s.sqlite"), load_taxonomy())
    c = TestClient(create_app(session), base_url=BASE)
    assert c.get("/api/session").json() == {"team": False}
    assert c.post(LABEL, json={"annotator": "zoe", "labels": ["stop"]}).status_code == 200
    assert c.post("/api/login", json={"token": "x"}).status_code == 404


# --- load: 10 annotators at once, then kill -9 ------------------------------------------------------------


def test_team_load_short_run_keeps_every_acknowledged_label(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_annotation import team_load  # benchmarks/bench_annotation.py

    res = team_load(tmp_path / "out", annotators=10, seconds=5, items=300, seed=1)
    w = res["writes"]
    assert w["acknowledged"] >= 50, w
    assert res["errors_before_kill"] == 0, res["error_samples"]
    k = res["kill9"]
    assert k["acknowledged_missing"] == 0 and k["payload_mismatches"] == 0 and k["integrity_ok"], k
    assert k["api_mismatches"] == 0, k
    assert w["latency_ms"]["p95"] > 0 and set(res["per_annotator_acknowledged"]) == {
        f"annotator{i:02d}" for i in range(10)
    }
    assert (tmp_path / "out" / "team_load.json").exists() and (tmp_path / "out" / "team_load.md").exists()
