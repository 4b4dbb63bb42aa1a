"""In a real headless Chromium: a page on another origin cannot write labels (single-user and team mode),
a DNS-rebound name is refused, and a team-mode annotator logs in with a token and labels under their name."""

from __future__ import annotations

import http.server
import threading
import time

import pytest

from annotation.dataset import load_utterances
from annotation.server import create_app
from annotation.session import AnnotationSession
from annotation.shortcuts import label_shortcuts
from annotation.store import AnnotationStore
from annotation.synthetic import make_fixture_dataset
from conftest import ServedApp, free_port, start_chromium, wait_for
from nli_taxonomy import load_taxonomy

pytestmark = pytest.mark.browser

REBIND = "rebind.test"  # Chromium resolves it to 127.0.0.1 (--host-resolver-rules): a DNS-rebinding attacker's name


def _make(tmp_path, team: bool):
    ds = make_fixture_dataset(tmp_path / "data", n_sessions=1, per_session=3)
    utts = load_utterances(ds)
    db = utts.default_db_path()
    store = AnnotationStore(db)
    session = AnnotationSession(utts, store, load_taxonomy())
    port = free_port()
    tokens = {}
    security = None
    if team:
        from annotation.server import ServerSecurity
        from annotation.users import UserStore

        users = UserStore(db)
        tokens = {n: users.add(n) for n in ("ana", "ben")}
        security = ServerSecurity(bind_host="127.0.0.1", port=port, users=users)
    app = create_app(session) if security is None else create_app(session, security)
    return app, port, session, tokens


@pytest.fixture()
def single_server(tmp_path):
    app, port, session, _ = _make(tmp_path, team=False)
    served = ServedApp(app, port)
    yield served.url, session
    served.stop()


@pytest.fixture()
def team_server(tmp_path):
    app, port, session, tokens = _make(tmp_path, team=True)
    served = ServedApp(app, port)
    yield served.url, session, tokens
    served.stop()


ATTACK_PAGE = """<!doctype html><html><body><script>
// What a hostile page can send to another origin without a CORS preflight, plus a credentialed JSON try.
const target = %(target)r;
const body = JSON.stringify({annotator: "ana", labels: ["stop"], event_id: "attack-" + Math.random()});
window.results = [];
async function one(name, opts) {
  try { const r = await fetch(target, opts); window.results.push([name, r.type, r.status]); }
  catch (e) { window.results.push([name, "error", String(e)]); }
}
(async () => {
  await one("no-cors blob (no content type)", {method: "POST", mode: "no-cors", credentials: "include", body: new Blob([body])});
  await one("no-cors text/plain", {method: "POST", mode: "no-cors", credentials: "include", headers: {"Content-Type": "text/plain"}, body});
  await one("cors json", {method: "POST", credentials: "include", headers: {"Content-Type": "application/json"}, body});
  const f = document.createElement("form");  // a classic form post into a hidden frame
  f.method = "POST"; f.action = target; f.target = "sink"; f.enctype = "text/plain";
  const i = document.createElement("input"); i.name = body.slice(0, -1) + ',"x":"'; i.value = '"}'; f.appendChild(i);
  const fr = document.createElement("iframe"); fr.name = "sink"; document.body.appendChild(fr); document.body.appendChild(f);
  fr.onload = () => { window.formDone = true; };
  f.submit();
  setTimeout(() => { window.done = true; }, 1500);
})();
</script></body></html>"""


@pytest.fixture()
def attacker(tmp_path):
    """A tiny page on another local port (another origin) whose script POSTs to the annotation server."""
    pages: dict[str, bytes] = {}

    class H(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            body = pages.get(self.path.split("?")[0], b"not found")
            self.send_response(200 if self.path.split("?")[0] in pages else 404)
            self.send_header("Content-Type", "text/html")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *a):
            pass

    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()

    def page(target_url: str) -> str:
        pages["/attack.html"] = (ATTACK_PAGE % {"target": target_url}).encode()
        return f"http://127.0.0.1:{srv.server_address[1]}/attack.html"

    yield page
    srv.shutdown()


@pytest.fixture()
def driver(tmp_path):
    d = start_chromium(tmp_path, f"--host-resolver-rules=MAP {REBIND} 127.0.0.1")
    yield d
    d.quit()


_wait = wait_for


def _attack(d, page_url):
    d.get(page_url)
    _wait(lambda: d.execute_script("return window.done === true"), what="the attack page to finish")
    return d.execute_script("return window.results")


def test_cross_origin_page_cannot_write_single_user(single_server, driver, attacker):
    url, session = single_server
    item = session.utterances.items[0].item_id
    results = _attack(driver, attacker(f"{url}/api/items/{item}/label"))
    assert len(results) == 3, results
    time.sleep(0.5)
    assert session.store.events() == [], (results, session.store.events())
    # DNS rebinding: a script running on a page of the attacker's name, once that name resolves to 127.0.0.1, is
    # same-origin with the server; only the Host check stands between it and the data
    port = url.rsplit(":", 1)[1]
    driver.get(f"http://{REBIND}:{port}/api/config")
    assert "Host" in driver.find_element("tag name", "body").text and "taxonomy" not in driver.page_source
    got = driver.execute_async_script(
        "const done = arguments[arguments.length - 1];"
        "const body = JSON.stringify({annotator: 'ana', labels: ['stop']});"
        f"Promise.all([fetch('/api/items/{item}/label', {{method: 'POST', headers: {{'Content-Type': 'application/json'}}, body}}),"
        " fetch('/api/queue?annotator=ana'), fetch('/media/audio/' + encodeURIComponent('%s.wav'))])"
        ".then(rs => done(rs.map(r => r.status)), e => done(String(e)));" % item
    )
    assert got == [421, 421, 421], got
    assert session.store.events() == []
    # and the app itself, on its own origin, still writes (single-user mode unchanged)
    driver.get(url + "/")
    _wait(lambda: driver.execute_script("return document.getElementById('name-dialog').open"), what="name dialog")


def test_team_login_label_and_cross_origin_refused(team_server, driver, attacker):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    url, session, tokens = team_server
    d = driver
    keys = label_shortcuts(session.taxonomy)
    first = session.utterances.items[0].item_id

    # without a token: the login box, not the name box; a wrong token is refused with a message
    d.get(url + "/")
    _wait(lambda: d.execute_script("return document.getElementById('login-dialog').open"), what="login dialog")
    assert not d.execute_script("return document.getElementById('name-dialog').open")
    box = d.find_element(By.ID, "login-token")
    box.send_keys("nli_000000000000_wrongwrongwrongwrongwrongwrongwrongwrongwro")
    d.find_element(By.ID, "login-ok").click()
    _wait(lambda: "not valid" in d.find_element(By.ID, "login-error").text, what="login error")
    box.clear()
    box.send_keys(tokens["ben"])
    d.find_element(By.ID, "login-ok").click()
    _wait(lambda: d.execute_script("return document.body.dataset.ready === '1'"), what="app ready after login")
    assert d.find_element(By.ID, "annotator-name").text == "ben"

    # a link with the token in the fragment logs in once; the token leaves the address bar
    d.delete_all_cookies()
    d.get("about:blank")
    d.get(url + "/#token=" + tokens["ana"])
    _wait(lambda: d.execute_script("return document.body.dataset.ready === '1'"), what="app ready (fragment login)")
    assert d.find_element(By.ID, "annotator-name").text == "ana"
    assert "token" not in d.current_url
    assert tokens["ana"] not in d.execute_script(
        "return document.cookie + JSON.stringify(sessionStorage) + JSON.stringify(localStorage)"
    )
    assert d.find_element(By.ID, "item-id").text == first
    ActionChains(d).send_keys(keys["stop"]).perform()
    _wait(
        lambda: (
            (session.store.current().get(first, {}).get("ana") or None)
            and session.store.current()[first]["ana"].labels == ("stop",)
        ),
        what="ana's label stored",
    )
    assert [e.annotator for e in session.store.events()] == ["ana"]
    # reload: still logged in (cookie), same state
    d.refresh()
    _wait(lambda: d.execute_script("return document.body.dataset.ready === '1'"), what="app ready after reload")
    assert (
        d.execute_script("return document.querySelector('.label-btn[data-label=stop]').getAttribute('aria-pressed')")
        == "true"
    )

    # a page on another origin, in the same browser where ana is logged in (the cookie is sent along): refused
    n = len(session.store.events())
    results = _attack(d, attacker(f"{url}/api/items/{session.utterances.items[1].item_id}/label"))
    assert len(results) == 3, results
    time.sleep(0.5)
    assert len(session.store.events()) == n, (results, session.store.events())

    # log out: the login box comes back and the API refuses
    d.get(url + "/")
    _wait(lambda: d.execute_script("return document.body.dataset.ready === '1'"), what="app ready")
    d.find_element(By.ID, "change-name").click()
    _wait(
        lambda: d.execute_script("return document.getElementById('login-dialog').open"),
        what="login dialog after log out",
    )
    assert d.execute_script("return fetch('/api/config').then(r => r.status)") == 401
