"""The annotation server under hostile or careless use: DNS rebinding (Host), cross-origin writes (Origin),
oversized bodies, a reused event id, and the serve command's own failure messages (host, port, --db)."""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from annotation.dataset import load_utterances
from annotation.server import RemoteBindError, check_host, create_app
from annotation.session import AnnotationSession
from annotation.store import AnnotationStore
from annotation.synthetic import make_fixture_dataset
from conftest import ServedApp
from nli_coach.cli import app as nli_app
from nli_taxonomy import load_taxonomy

ITEM = "s00-0000"
LABEL = f"/api/items/{ITEM}/label"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_fixture_dataset(tmp_path_factory.mktemp("sec") / "data", n_sessions=1, per_session=3)


def _session(dataset, tmp_path):
    utts = load_utterances(dataset)
    return AnnotationSession(utts, AnnotationStore(tmp_path / "a.sqlite"), load_taxonomy())


@pytest.fixture()
def client(dataset, tmp_path):
    session = _session(dataset, tmp_path)
    return TestClient(create_app(session), base_url="http://127.0.0.1:8765"), session


def _body(**kw):
    return {"annotator": "ana", "labels": ["stop"], **kw}


# --- 1. DNS rebinding: the Host header -------------------------------------------------------------


@pytest.mark.parametrize(
    "host", ["attacker.example", "attacker.example:8765", "evil.localhost.example", "127.0.0.1.nip.io:8765", ""]
)
def test_foreign_host_is_refused_on_every_request(client, host):
    c, session = client
    r = c.post(LABEL, json=_body(), headers={"Host": host})
    assert r.status_code in (400, 421), r.text
    assert "Host" in r.json()["error"]
    for path in (
        "/",
        "/api/config",
        "/api/queue?annotator=ana",
        f"/api/items/{ITEM}?annotator=ana",
        "/media/audio/s00-0000.wav",
    ):
        assert c.get(path, headers={"Host": host}).status_code in (400, 421), path
    assert session.store.events() == []


@pytest.mark.parametrize("host", ["127.0.0.1:8765", "localhost:8765", "[::1]:8765", "127.0.0.1", "LOCALHOST:8765"])
def test_loopback_names_are_accepted(client, host):
    c, session = client
    assert c.get("/api/config", headers={"Host": host}).status_code == 200
    r = c.post(LABEL, json=_body(), headers={"Host": host})
    assert r.status_code == 200, r.text


def test_the_bound_host_is_accepted(dataset, tmp_path):
    from annotation.server import ServerSecurity

    c = TestClient(
        create_app(_session(dataset, tmp_path), ServerSecurity(bind_host="127.0.0.2", port=8765)),
        base_url="http://127.0.0.2:8765",
    )
    assert c.get("/api/config").status_code == 200
    assert c.get("/api/config", headers={"Host": "attacker.example:8765"}).status_code == 421


# --- 1. cross-origin writes: the Origin header -----------------------------------------------------


@pytest.mark.parametrize(
    "origin", ["http://attacker.example", "http://127.0.0.1:9999", "http://localhost:9999", "null", "file://"]
)
def test_cross_origin_write_is_refused(client, origin):
    c, session = client
    r = c.post(LABEL, json=_body(), headers={"Origin": origin})
    assert r.status_code == 403, r.text
    assert "Origin" in r.json()["error"]
    # the form / no-cors fetch a foreign page can send without a preflight: no JSON content type
    r = c.post(LABEL, content=json.dumps(_body()).encode(), headers={"Origin": origin, "Content-Type": "text/plain"})
    assert r.status_code == 403
    r = c.post(LABEL, content=json.dumps(_body()).encode(), headers={"Origin": origin})
    assert r.status_code == 403
    assert session.store.events() == []


def test_same_origin_write_is_accepted(client):
    c, session = client
    for origin, host in (
        ("http://127.0.0.1:8765", "127.0.0.1:8765"),
        ("http://localhost:8765", "localhost:8765"),
        ("http://[::1]:8765", "[::1]:8765"),
    ):
        r = c.post(LABEL, json=_body(), headers={"Origin": origin, "Host": host})
        assert r.status_code == 200, (origin, r.text)
    assert len(session.store.events()) == 3


def test_a_write_without_a_json_content_type_is_refused(client):
    """A page on any origin can POST a body without a preflight when it is not JSON-typed (an HTML form,
    or fetch(no-cors) with a Blob): the API only takes application/json, so such a write never lands."""
    c, session = client
    for headers in ({}, {"Content-Type": "text/plain"}, {"Content-Type": "application/x-www-form-urlencoded"}):
        r = c.post(LABEL, content=json.dumps(_body()).encode(), headers=headers)
        assert r.status_code == 415, (headers, r.text)
        assert "application/json" in r.json()["error"]
    assert session.store.events() == []


def test_reads_need_no_origin_check_but_set_protective_headers(client):
    c, _ = client
    r = c.get("/api/config", headers={"Origin": "http://attacker.example"})
    assert r.status_code == 200  # a cross-origin read cannot see the answer: no CORS headers are ever sent
    assert "access-control-allow-origin" not in r.headers
    assert r.headers["x-frame-options"] == "DENY" and r.headers["cross-origin-resource-policy"] == "same-origin"
    assert r.headers["x-content-type-options"] == "nosniff"
    pre = c.options(LABEL, headers={"Origin": "http://attacker.example", "Access-Control-Request-Method": "POST"})
    assert "access-control-allow-origin" not in pre.headers


# --- 2. request size --------------------------------------------------------------------------------


def test_oversized_body_is_413(client):
    c, session = client
    r = c.post(LABEL, json=_body(note="x" * 1_200_000))
    assert r.status_code == 413, r.status_code
    assert "too large" in r.json()["error"] and "1000000" in r.json()["error"].replace(",", "")
    assert session.store.events() == []


def test_size_limit_is_configurable(dataset, tmp_path):
    from annotation.server import ServerSecurity

    c = TestClient(
        create_app(_session(dataset, tmp_path), ServerSecurity(max_body_bytes=200)), base_url="http://127.0.0.1"
    )
    assert c.post(LABEL, json=_body()).status_code == 200
    assert c.post(LABEL, json=_body(note="n" * 300)).status_code == 413


@pytest.fixture()
def live(dataset, tmp_path):
    """A real uvicorn server (the raw-socket tests need a real HTTP parser)."""
    session = _session(dataset, tmp_path)
    served = ServedApp(create_app(session))
    yield served.port, session
    served.stop()


def _raw(port, head: bytes, chunks, timeout=8.0):
    """Send ``head`` then ``chunks`` on one connection while a reader collects the answer; returns
    (answer bytes, body bytes sent before the answer came)."""
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    got = bytearray()
    answered = threading.Event()
    sent = [0]
    sent_at_answer = [None]

    def reader():
        try:
            while True:
                b = s.recv(65536)
                if not b:
                    break
                if not got:
                    sent_at_answer[0] = sent[0]
                got.extend(b)
                answered.set()
        except OSError:
            pass
        answered.set()

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    try:
        s.sendall(head)
        for ch in chunks:
            if answered.is_set():
                break
            s.sendall(ch)
            sent[0] += len(ch)
    except OSError:  # the server closed the connection after answering: expected
        pass
    th.join(timeout)
    s.close()
    return bytes(got), sent_at_answer[0]


def test_huge_content_length_is_refused_before_reading_the_body(live):
    port, session = live
    size = 46_000_000
    head = (
        f"POST {LABEL} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
        f"Content-Length: {size}\r\n\r\n"
    ).encode()
    t = time.time()
    got, sent = _raw(port, head, (b" " * 65536 for _ in range(size // 65536)))
    assert got.startswith(b"HTTP/1.1 413"), got[:200]
    assert sent is not None and sent < 8_000_000, sent  # answered long before the 46 MB were sent
    assert time.time() - t < 8
    assert session.store.events() == []


def test_chunked_body_is_capped_while_streaming(live):
    port, session = live
    head = (
        f"POST {LABEL} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
        "Transfer-Encoding: chunked\r\n\r\n"
    ).encode()
    piece = b" " * 65536
    chunk = f"{len(piece):x}\r\n".encode() + piece + b"\r\n"
    got, sent = _raw(port, head, (chunk for _ in range(46_000_000 // 65536)))
    assert got.startswith(b"HTTP/1.1 413"), got[:200]
    assert sent is not None and sent < 8_000_000, sent
    assert session.store.events() == []


# --- 3. a reused event id -----------------------------------------------------------------------------


def test_same_event_id_same_payload_is_idempotent(client):
    c, session = client
    a = c.post(LABEL, json=_body(event_id="e1", note="n"))
    b = c.post(LABEL, json=_body(event_id="e1", note="n"))
    assert a.status_code == b.status_code == 200
    assert a.json()["event"]["seq"] == b.json()["event"]["seq"]
    assert len(session.store.events()) == 1


@pytest.mark.parametrize(
    "url,body",
    [
        (LABEL, _body(event_id="e1", labels=["good"])),  # other labels
        (LABEL, _body(event_id="e1", note="another note")),
        ("/api/items/s00-0001/label", _body(event_id="e1")),  # other item
        (LABEL, _body(event_id="e1", annotator="ben")),  # other annotator
        (f"/api/items/{ITEM}/skip", {"annotator": "ana", "event_id": "e1"}),  # other action
        ("/api/undo", {"annotator": "ana", "event_id": "e1"}),
        (f"/api/items/{ITEM}/adjudicate", _body(event_id="e1")),
    ],
)
def test_same_event_id_other_payload_is_409(client, url, body):
    c, session = client
    assert c.post(LABEL, json=_body(event_id="e1")).status_code == 200
    r = c.post(url, json=body)
    assert r.status_code == 409, r.text
    err = r.json()["error"]
    assert "'e1'" in err and "event_id" in err
    evs = session.store.events()
    assert len(evs) == 1 and evs[0].labels == ("stop",) and evs[0].annotator == "ana"


def test_store_refuses_a_conflicting_event_id(tmp_path):
    from annotation.store import EventConflictError, StoreError

    st = AnnotationStore(tmp_path / "s.sqlite")
    ev = st.record("u1", "ana", "label", labels=["stop"], event_id="x")
    assert st.record("u1", "ana", "label", labels=["stop"], event_id="x") == ev
    with pytest.raises(EventConflictError, match="'x'") as e:
        st.record("u1", "ana", "label", labels=["go"], event_id="x")
    assert isinstance(e.value, StoreError)
    u = st.undo("ana", event_id="y")
    assert st.undo("ana", event_id="y") == u  # a retried undo is not a second undo
    with pytest.raises(EventConflictError):
        st.undo("ben", event_id="y")
    with pytest.raises(EventConflictError):
        st.undo("ana", event_id="x")  # x is a label, not an undo


# --- 4. the serve command's own errors -------------------------------------------------------------


runner = CliRunner()


@pytest.mark.parametrize("given,want", [("[127.0.0.1]", "127.0.0.1"), ("[::1]", "::1"), (" 127.0.0.1 ", "127.0.0.1")])
def test_bracketed_host_is_normalised(given, want):
    assert check_host(given) == want


@pytest.mark.parametrize("given", ["[localhost]", "[]", "", "[0.0.0.0", "http://127.0.0.1"])
def test_malformed_host_is_refused_clearly(given):
    with pytest.raises(RemoteBindError, match="host"):
        check_host(given)


def test_port_in_use_fails_before_printing_the_url(dataset, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        r = runner.invoke(
            nli_app, ["annotate", str(dataset), "--port", str(port), "--no-model", "--db", str(tmp_path / "p.sqlite")]
        )
    assert r.exit_code != 0
    assert "open http" not in r.output, r.output
    assert f"port {port}" in r.output and "in use" in r.output and "--port" in r.output, r.output


def test_bracketed_host_serves(dataset, tmp_path):
    """``--host [127.0.0.1]`` used to pass the loopback check and then fail in uvicorn: it is normalised
    (shown here by getting as far as the port check)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        r = runner.invoke(
            nli_app,
            [
                "annotate",
                str(dataset),
                "--host",
                "[127.0.0.1]",
                "--port",
                str(port),
                "--no-model",
                "--db",
                str(tmp_path / "b.sqlite"),
            ],
        )
    assert r.exit_code != 0 and f"port {port} on 127.0.0.1" in r.output and "in use" in r.output, r.output


def test_garbage_db_names_the_db_file(dataset, tmp_path):
    bad = tmp_path / "garbage.sqlite"
    bad.write_bytes(b"this is not sqlite at all" * 100)
    for cmd in (
        ["annotate", "agreement", str(dataset), "--db", str(bad), "--out", str(tmp_path / "r")],
        ["annotate", str(dataset), "--db", str(bad), "--no-model", "--port", "1"],
    ):
        r = runner.invoke(nli_app, cmd)
        assert r.exit_code == 2, r.output
        assert str(bad) in r.output and "not an SQLite database" in r.output, r.output


def test_db_that_is_a_folder_names_the_db_file(dataset, tmp_path):
    folder = tmp_path / "afolder"
    folder.mkdir()
    r = runner.invoke(
        nli_app, ["annotate", "agreement", str(dataset), "--db", str(folder), "--out", str(tmp_path / "r")]
    )
    assert r.exit_code == 2 and str(folder) in r.output and "cannot open" in r.output, r.output


def test_serve_answers_keep_alive_requests_without_nagle_delay(dataset, tmp_path):
    """serve() binds the port itself (to fail before printing the address): the socket must still get TCP_NODELAY,
    or each request after the first on a keep-alive connection waits ~40 ms for a delayed ACK."""
    import http.client

    from annotation.server import serve

    session = _session(dataset, tmp_path)
    ready = threading.Event()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t = threading.Thread(target=serve, args=(session, "127.0.0.1", port), kwargs={"on_ready": ready.set}, daemon=True)
    t.start()
    assert ready.wait(30), "serve() never called on_ready"
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    times = []
    for i in range(12):
        t0 = time.perf_counter()
        c.request("GET", f"/api/items/{ITEM}?annotator=ana")
        r = c.getresponse()
        r.read()
        assert r.status == 200
        times.append(time.perf_counter() - t0)
    c.close()
    assert sorted(times)[len(times) // 2] < 0.025, times
