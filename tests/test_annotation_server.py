"""The annotation web API: labeling flow, model suggestions, ordering, and security."""

from __future__ import annotations

import os

import pytest
from fastapi.testclient import TestClient

from annotation.dataset import load_utterances
from annotation.server import RemoteBindError, check_host, create_app
from annotation.session import AnnotationSession, Order
from annotation.shortcuts import label_shortcuts
from annotation.store import AnnotationStore, Suggestion
from annotation.suggest import SuggestionService
from annotation.synthetic import make_fixture_dataset
from nli_taxonomy import load_taxonomy


class KeywordSuggester:
    """A transparent stand-in model for ordering tests: confidence = 1 / (1 + number of words)."""

    name = "keyword-test"

    def suggest(self, texts):
        tax = load_taxonomy()
        out = []
        for t in texts:
            lab = "stop" if "stop" in t.lower() else tax.label_names[-1]
            out.append(Suggestion(lab, (lab,), 1.0 / (1 + len(t.split())), self.name))
        return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_fixture_dataset(tmp_path_factory.mktemp("ds") / "data", n_sessions=2, per_session=5)


def _client(dataset, tmp_path, factory=None, enabled=False):
    utts = load_utterances(dataset)
    store = AnnotationStore(tmp_path / "a.sqlite")
    sugg = SuggestionService(store, [(it.item_id, it.text) for it in utts.items], factory, enabled=enabled)
    sugg.start(background=False)
    session = AnnotationSession(utts, store, load_taxonomy(), sugg)
    # the server answers only its own names (DNS-rebinding check): not TestClient's default "testserver"
    return TestClient(create_app(session), base_url="http://127.0.0.1"), session


def test_label_flow_persists_and_resumes(dataset, tmp_path):
    c, session = _client(dataset, tmp_path)
    q = c.get("/api/queue", params={"annotator": "ana"}).json()
    first = q["resume"]
    r = c.post(f"/api/items/{first}/label", json={"annotator": "ana", "labels": ["stop", "causal"], "note": "sign"})
    assert r.status_code == 200 and r.json()["item"]["mine"]["labels"] == ["stop", "causal"]
    # a new app over the same database (a restart) resumes at the next item and still shows the label
    c2 = TestClient(
        create_app(AnnotationSession(session.utterances, AnnotationStore(session.store.path), session.taxonomy)),
        base_url="http://127.0.0.1",
    )
    q2 = c2.get("/api/queue", params={"annotator": "ana"}).json()
    assert q2["resume"] != first and q2["progress"]["labeled"] == 1
    item = c2.get(f"/api/items/{first}", params={"annotator": "ana"}).json()
    assert item["mine"] == {"status": "labeled", "labels": ["stop", "causal"], "note": "sign"}
    assert c2.get("/api/queue", params={"annotator": "ben"}).json()["resume"] == first  # per annotator


def test_transcript_edit_keeps_original_and_detects_conflicts(dataset, tmp_path):
    c, _ = _client(dataset, tmp_path)
    item = c.get("/api/items/s00-0000", params={"annotator": "ana"}).json()
    r = c.post("/api/items/s00-0000/transcript", json={"annotator": "ana", "text": "Stop here.", "base_version": 0})
    assert r.status_code == 200
    new = r.json()["item"]
    assert new["text"] == "Stop here." and new["original_text"] == item["text"] and new["transcript_version"] > 0
    stale = c.post(
        "/api/items/s00-0000/transcript", json={"annotator": "ben", "text": "Stop there.", "base_version": 0}
    )
    assert stale.status_code == 409 and "changed" in stale.json()["error"]
    lab = c.post("/api/items/s00-0000/label", json={"annotator": "ana", "labels": ["stop"]}).json()
    assert lab["event"]["transcript_version"] == new["transcript_version"]  # the label records which text was seen


def test_disagreements_and_adjudication_api(dataset, tmp_path):
    c, session = _client(dataset, tmp_path)
    c.post("/api/items/s00-0003/label", json={"annotator": "ana", "labels": ["good"]})
    c.post("/api/items/s00-0003/label", json={"annotator": "ben", "labels": ["great"]})
    (d,) = c.get("/api/disagreements").json()["items"]
    assert d["item_id"] == "s00-0003" and d["labels"] == {"ana": ["good"], "ben": ["great"]} and d["gold"] is None
    assert c.post("/api/items/s00-0003/adjudicate", json={"annotator": "lead", "labels": ["good"]}).status_code == 200
    (d,) = c.get("/api/disagreements").json()["items"]
    assert d["gold"] == ["good"] and d["adjudicator"] == "lead"
    rep = c.get("/api/agreement").json()
    assert rep["n_disagreements_adjudicated"] == 1 and rep["n_gold"] == 1
    # the adjudicator's undo only touches adjudications
    c.post("/api/undo", json={"annotator": "lead", "scope": "adjudicate"})
    assert c.get("/api/disagreements").json()["items"][0]["gold"] is None


def test_video_clip_is_served_around_the_utterance(tmp_path):
    ds = make_fixture_dataset(tmp_path / "v", n_sessions=1, per_session=2)
    (ds / "video.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42")
    import pyarrow.parquet as pq

    t = pq.read_table(ds / "utterances.parquet").to_pylist()
    for r in t:
        r["video_path"] = "video.mp4"
    import pyarrow as pa

    pq.write_table(pa.Table.from_pylist(t), ds / "utterances.parquet")
    c, _ = _client(ds, tmp_path)
    item = c.get("/api/items/s00-0000", params={"annotator": "ana"}).json()
    assert item["video_url"].startswith("/media/video.mp4#t=") and item["image_url"]
    assert c.get("/media/video.mp4").status_code == 200


def test_undo_and_skip(dataset, tmp_path):
    c, _ = _client(dataset, tmp_path)
    c.post("/api/items/s00-0001/skip", json={"annotator": "ana"})
    c.post("/api/items/s00-0002/label", json={"annotator": "ana", "labels": ["good"]})
    r = c.post("/api/undo", json={"annotator": "ana"}).json()
    assert r["item_id"] == "s00-0002" and r["progress"]["labeled"] == 0 and r["progress"]["skipped"] == 1


def test_suggestion_recorded_and_least_confident_first(dataset, tmp_path):
    c, session = _client(dataset, tmp_path, KeywordSuggester, enabled=True)
    cfg = c.get("/api/config").json()
    assert cfg["model"]["status"] == "ready"
    q = c.get("/api/queue", params={"annotator": "ana", "order": "least-confident"}).json()
    ids = [r["item_id"] for r in q["items"]]
    words = [len(session.utterances.get(i).text.split()) for i in ids]
    assert words == sorted(words, reverse=True)  # longest = least confident under this model
    item = c.get(f"/api/items/{ids[0]}", params={"annotator": "ana"}).json()
    assert item["suggestion"]["model"] == "keyword-test"
    ev = c.post(f"/api/items/{ids[0]}/label", json={"annotator": "ana", "labels": ["good"]}).json()["event"]
    assert ev["suggestion"] == item["suggestion"]["labels"] and ev["suggestion_confidence"] == pytest.approx(
        item["suggestion"]["confidence"]
    )


def test_missing_model_degrades_with_a_visible_reason(dataset, tmp_path):
    def broken():
        raise FileNotFoundError("no model in /nowhere")

    c, _ = _client(dataset, tmp_path, broken, enabled=True)
    status = c.get("/api/config").json()["model"]["status"]
    assert status.startswith("unavailable") and "/nowhere" in status
    assert c.get("/api/items/s00-0000", params={"annotator": "ana"}).json()["suggestion"] is None
    assert c.post("/api/items/s00-0000/label", json={"annotator": "ana", "labels": ["stop"]}).status_code == 200


def test_shortcuts_come_from_the_taxonomy(dataset, tmp_path):
    c, _ = _client(dataset, tmp_path)
    tax = load_taxonomy()
    types = c.get("/api/config").json()["taxonomy"]["types"]
    served = {s["id"]: s["key"] for t in types for s in t["subtypes"]}
    assert list(served) == tax.label_names and served == label_shortcuts(tax)
    assert len(set(served.values())) == len(served)


# --- security ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "path",
    [
        "/media/../../../../etc/passwd",
        "/media/%2e%2e/%2e%2e/%2e%2e/etc/passwd",
        "/media/..%2f..%2f..%2fetc%2fpasswd",
        "/media//etc/passwd",
        "/media/audio/../../outside.wav",
        "/media/annotations/a.sqlite",
        "/media/utterances.parquet",
        "/media/audio/missing.wav",
        "/static/../server.py",
    ],
)
def test_path_traversal_is_404(dataset, tmp_path, path):
    (dataset.parent / "outside.wav").write_bytes(b"RIFF")
    c, _ = _client(dataset, tmp_path)
    r = c.get(path)
    assert r.status_code == 404, path


def test_symlink_out_of_the_dataset_is_404(dataset, tmp_path):
    secret = tmp_path / "secret.wav"
    secret.write_bytes(b"RIFF-secret")
    link = dataset / "audio" / "link.wav"
    if not link.exists():
        os.symlink(secret, link)
    c, _ = _client(dataset, tmp_path)
    assert c.get("/media/audio/link.wav").status_code == 404
    assert c.get("/media/audio/s00-0000.wav").status_code == 200


@pytest.mark.parametrize(
    "url,body,code,msg",
    [
        ("/api/items/s00-0000/label", {"annotator": "ana", "labels": ["flying"]}, 400, "unknown label 'flying'"),
        ("/api/items/s00-0000/label", {"annotator": "ana"}, 422, "labels"),
        ("/api/items/s00-0000/label", {"labels": ["stop"]}, 422, "annotator"),
        ("/api/items/s00-0000/label", {"annotator": "", "labels": ["stop"]}, 422, "annotator"),
        ("/api/items/s00-0000/label", {"annotator": "ana", "labels": "stop"}, 422, "labels"),
        ("/api/items/s00-0000/label", {"annotator": "ana", "labels": [3]}, 422, "labels"),
        ("/api/items/nope/label", {"annotator": "ana", "labels": ["stop"]}, 404, "no utterance"),
        ("/api/items/s00-0000/transcript", {"annotator": "ana", "text": ""}, 422, "text"),
        ("/api/items/s00-0000/adjudicate", {"annotator": "ana", "labels": []}, 422, "labels"),
        ("/api/undo", {"annotator": "ana", "scope": "everything"}, 400, "unknown undo scope"),
    ],
)
def test_malformed_requests_get_4xx_with_a_message(dataset, tmp_path, url, body, code, msg):
    c, _ = _client(dataset, tmp_path)
    r = c.post(url, json=body)
    assert r.status_code == code
    assert msg in r.json()["error"]


def test_invalid_json_and_bad_queries(dataset, tmp_path):
    c, _ = _client(dataset, tmp_path)
    r = c.post("/api/items/s00-0000/label", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and "not valid JSON" in r.json()["error"]
    assert c.get("/api/queue").status_code == 422  # no annotator
    r = c.get("/api/queue", params={"annotator": "ana", "order": "sideways"})
    assert r.status_code == 400 and "unknown order" in r.json()["error"]


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.10", "::", "8.8.8.8"])
def test_non_loopback_bind_is_refused(host):
    with pytest.raises(RemoteBindError, match="--allow-remote"):
        check_host(host)
    assert check_host(host, allow_remote=True) == host


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "127.0.0.2"])
def test_loopback_bind_is_allowed(host):
    assert check_host(host) == host


def test_order_enum_values_match_ui(dataset, tmp_path):
    assert [o.value for o in Order] == ["dataset", "least-confident", "random"]
    # the UI's <select id="order"> is filled from /api/config "orders" (read from the served app.js), so what
    # it offers is what the server serves, and every offered order is one /api/queue accepts
    c, session = _client(dataset, tmp_path)
    html = c.get("/").text
    js = c.get("/static/app.js").text
    assert '<select id="order">' in html
    assert "for (const o of S.config.orders)" in js and "S.config.default_order" in js
    cfg = c.get("/api/config").json()
    assert cfg["orders"] == [o.value for o in Order] and cfg["default_order"] in cfg["orders"]
    import re

    assert set(re.findall(r'o === "([a-z-]+)"', js)) <= set(cfg["orders"])  # the labels special-cased in the UI
    everything = sorted(it.item_id for it in session.utterances.items)
    for o in cfg["orders"]:
        q = c.get("/api/queue", params={"annotator": "ana", "order": o})
        assert q.status_code == 200, (o, q.text)
        assert sorted(r["item_id"] for r in q.json()["items"]) == everything, o


def _served_ui(c):
    html = c.get("/")
    js = c.get("/static/app.js")
    assert html.status_code == 200 and js.status_code == 200
    assert '<script src="/static/app.js"></script>' in html.text and '<div id="labels"' in html.text
    return html.text, js.text


def test_the_ui_offers_exactly_the_taxonomys_labels_and_shortcuts(dataset, tmp_path):
    """The buttons come from the taxonomy file through /api/config, nowhere else: the served app.js draws one
    button per subtype of ``config.taxonomy.types`` with its id and key and hard-codes no label; the config it
    reads holds exactly the taxonomy's subtypes, names and keys in file order; the keys the page keeps for its
    own actions are the reserved ones and never shadow a label key."""
    import re

    from annotation.shortcuts import command_keys

    c, _ = _client(dataset, tmp_path)
    tax = load_taxonomy()
    _, js = _served_ui(c)
    build = js[js.index("function buildLabels()") : js.index("function escapeHtml(")]
    for code in (
        "for (const t of S.config.taxonomy.types)",
        "for (const s of t.subtypes)",
        "b.dataset.label = s.id",
        "<kbd>${s.key}</kbd>",
        "escapeHtml(s.name)",
        "S.keyToLabel[s.key] = s.id",
        "h.textContent = t.name",
    ):
        assert code in build, f"app.js buildLabels no longer does {code!r}"
    hard_coded = [l for l in tax.label_names if re.search(rf'(?<![=\w])["\'`]{l}["\'`]', js)]
    assert hard_coded == [], f"app.js hard-codes taxonomy labels {hard_coded}: they must come from /api/config"
    # what the page receives: exactly the taxonomy, in file order, with the generated keys
    cfg = c.get("/api/config").json()["taxonomy"]
    assert cfg["label_names"] == tax.label_names
    assert [t["id"] for t in cfg["types"]] == [t.id for t in tax.types]
    assert [t["name"] for t in cfg["types"]] == [t.name for t in tax.types]
    served = [(s["id"], s["name"], s["key"]) for t in cfg["types"] for s in t["subtypes"]]
    keys = label_shortcuts(tax)
    assert served == [(s.id, s.name, keys[s.id]) for t in tax.types for s in t.subtypes]
    # the page lower-cases ev.key before looking a label up, and checks labels before its own keys
    assert all(len(k) == 1 and k == k.lower() and k != " " for k in keys.values())
    on_key = js[
        js.index("function onKey(") : js.index(
            "// ---------------------------------------------------------------- adjudication"
        )
    ]
    assert "const k = ev.key.toLowerCase();" in on_key and "S.keyToLabel[k]" in on_key
    own = set(re.findall(r'case "([a-z ]{2,})":', on_key))  # the page's own keys, by action ([keys] commands)
    assert own == set(command_keys(tax).values()) - {"back", "help", "quit"}, own  # those are the terminal mode's
    assert not set(command_keys(tax)) & set(keys.values()), "a label key shadows one of the page's own keys"
