"""The annotation store never loses work: append-only, derived state, undo, concurrency, kill -9."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap
import threading

import pytest

from annotation.store import AnnotationStore, StoreError


def test_current_label_is_derived_from_history(tmp_path):
    st = AnnotationStore(tmp_path / "a.sqlite")
    st.record("u1", "ana", "label", labels=["stop"])
    st.record("u1", "ana", "label", labels=["stop", "causal"], note="sign visible")
    st.record("u2", "ana", "skip")
    st.record("u1", "ben", "label", labels=["slow_down"])
    cur = st.current()
    assert cur["u1"]["ana"].labels == ("stop", "causal")
    assert cur["u1"]["ana"].note == "sign visible"
    assert cur["u1"]["ben"].labels == ("slow_down",)
    assert cur["u2"]["ana"].status == "skipped"
    assert len(st.events()) == 4  # nothing overwritten: every click is in the log


def test_log_is_append_only_and_wal(tmp_path):
    path = tmp_path / "a.sqlite"
    st = AnnotationStore(path)
    st.record("u1", "ana", "label", labels=["stop"])
    raw = sqlite3.connect(path)
    assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        raw.execute("UPDATE events SET labels='[\"good\"]'")
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        raw.execute("DELETE FROM events")


def test_undo_cancels_the_annotators_latest_event_only(tmp_path):
    st = AnnotationStore(tmp_path / "a.sqlite")
    st.record("u1", "ana", "label", labels=["stop"])
    st.record("u2", "ana", "label", labels=["good"])
    st.record("u2", "ben", "label", labels=["great"])
    ev = st.undo("ana")
    assert ev is not None and ev.item_id == "u2"
    cur = st.current()
    assert "ana" not in cur["u2"] and cur["u2"]["ben"].labels == ("great",)  # ben's label untouched
    assert st.undo("ana").item_id == "u1"
    assert st.undo("ana") is None  # nothing left
    assert "u1" not in st.current()


def test_same_event_id_is_stored_once(tmp_path):
    st = AnnotationStore(tmp_path / "a.sqlite")
    a = st.record("u1", "ana", "label", labels=["stop"], event_id="click-1")
    b = st.record("u1", "ana", "label", labels=["stop"], event_id="click-1")  # a retried request
    assert a.seq == b.seq and len(st.events()) == 1


def test_clearing_all_labels_unlabels_the_item(tmp_path):
    st = AnnotationStore(tmp_path / "a.sqlite")
    st.record("u1", "ana", "label", labels=["stop"])
    st.record("u1", "ana", "label", labels=[])
    assert st.current() == {}


@pytest.mark.parametrize("name,msg", [("", "empty"), ("x" * 65, "at most 64"), ("a\x07b", "control")])
def test_bad_annotator_names_are_refused(tmp_path, name, msg):
    st = AnnotationStore(tmp_path / "a.sqlite")
    with pytest.raises(StoreError, match=msg):
        st.record("u1", name, "label", labels=["stop"])


def test_unknown_action_is_refused(tmp_path):
    st = AnnotationStore(tmp_path / "a.sqlite")
    with pytest.raises(StoreError, match="unknown action"):
        st.record("u1", "ana", "delete_everything")


def test_restart_resumes_the_same_state(tmp_path):
    path = tmp_path / "a.sqlite"
    st = AnnotationStore(path)
    st.record("u1", "ana", "label", labels=["stop"])
    st.record("u3", "ben", "skip")
    before = st.current()
    st.close()
    assert AnnotationStore(path).current() == before


def test_two_threads_labeling_at_once_keep_every_label(tmp_path):
    st = AnnotationStore(tmp_path / "a.sqlite")

    def work(who):
        for i in range(40):
            st.record(f"u{i}", who, "label", labels=["good" if who == "ana" else "bad"])

    ts = [threading.Thread(target=work, args=(w,)) for w in ("ana", "ben")]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    cur = st.current()
    assert len(cur) == 40
    assert all(cur[f"u{i}"]["ana"].labels == ("good",) and cur[f"u{i}"]["ben"].labels == ("bad",) for i in range(40))


_WRITER = textwrap.dedent(
    """
    import sys
    from annotation.store import AnnotationStore
    st = AnnotationStore(sys.argv[1])
    who, n = sys.argv[2], int(sys.argv[3])
    for i in range(n):
        ev = st.record(f"u{i % 25}", who, "label", labels=["stop" if i % 2 else "good"])
        print(ev.seq, flush=True)
    """
)


def test_two_processes_share_one_database(tmp_path):
    path = tmp_path / "a.sqlite"
    AnnotationStore(path).close()
    procs = [
        subprocess.Popen([sys.executable, "-c", _WRITER, str(path), who, "60"], stdout=subprocess.PIPE)
        for who in ("ana", "ben")
    ]
    for p in procs:
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 0
        assert len(out.split()) == 60
    st = AnnotationStore(path)
    assert len(st.events(annotator="ana")) == 60 and len(st.events(annotator="ben")) == 60
    assert all(set(per) == {"ana", "ben"} for per in st.current().values())


def test_kill_9_loses_at_most_the_click_in_flight(tmp_path):
    path = tmp_path / "a.sqlite"
    AnnotationStore(path).close()
    p = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), "ana", "100000"], stdout=subprocess.PIPE, text=True)
    acknowledged = []
    for line in p.stdout:
        acknowledged.append(int(line))
        if len(acknowledged) >= 30:
            p.kill()  # SIGKILL mid-stream: no cleanup, no atexit, maybe mid-transaction
            break
    p.wait(timeout=30)
    acknowledged += [int(x) for x in p.stdout.read().split()]
    st = AnnotationStore(path)
    assert st.integrity_ok()
    stored = {e.seq for e in st.events()}
    assert set(acknowledged) <= stored  # every click the app had confirmed is there
    assert len(stored) - len(acknowledged) <= 1  # at most the one in flight (committed, not yet printed)
