"""Annotation benchmarks: click latency, state derivation, agreement speed, and kill -9 durability.

Run: ``python benchmarks/bench_annotation.py --out reports/bench-annotation`` (re-runnable; writes bench.json/.md).

Team load test: ``python benchmarks/bench_annotation.py team-load --annotators 10 --seconds 300 --out benchmarks/results/annotation_team/``
starts the real ``nli annotate --team`` server process, lets N annotators (threads, one keep-alive HTTP connection
and one token each) label at once, measures write and read latency, then kills the server with SIGKILL while they
are still clicking, restarts it and checks that every acknowledged label is there (team_load.json / .md).
"""

from __future__ import annotations

import argparse
import http.client
import json
import os
import platform
import random
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
import uuid
from pathlib import Path

from nli_taxonomy.taxonomy import load_taxonomy


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


_WRITER = textwrap.dedent(
    """
    import sys
    from annotation.store import AnnotationStore
    st = AnnotationStore(sys.argv[1])
    i = 0
    while True:
        ev = st.record(f"u{i % 500}", "ana", "label", labels=["stop"])
        print(ev.seq, flush=True)
        i += 1
    """
)


def bench(out: Path, n_clicks: int = 300, n_events: int = 10_000, n_kill_trials: int = 5, seed: int = 0) -> dict:
    from fastapi.testclient import TestClient

    from annotation.agreement import agreement_report
    from annotation.dataset import load_utterances
    from annotation.server import create_app
    from annotation.session import AnnotationSession
    from annotation.store import AnnotationStore
    from annotation.synthetic import make_fixture_dataset

    tax = load_taxonomy()
    rng = random.Random(seed)
    res: dict = {"config": {"n_clicks": n_clicks, "n_events": n_events, "n_kill_trials": n_kill_trials, "seed": seed}}
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        st = AnnotationStore(td / "click.sqlite")
        lat = []
        for i in range(n_clicks):
            t = time.perf_counter()
            st.record(f"u{i}", "ana", "label", labels=[rng.choice(tax.label_names)])
            lat.append(1000 * (time.perf_counter() - t))
        res["store_record_ms"] = {"p50": round(statistics.median(lat), 3), "p95": round(_pct(lat, 0.95), 3)}

        big = AnnotationStore(td / "big.sqlite")
        names = ["ana", "ben", "cho"]
        rows = []
        for i in range(n_events):
            rows.append((f"e{i}", f"u{i % (n_events // 3)}", names[i % 3], rng.choice(tax.label_names)))
        with big._lock:  # bulk-load through SQL (benchmark setup only), then time the real read paths
            big._conn.execute("BEGIN")
            big._conn.executemany(
                "INSERT INTO events (event_id,item_id,annotator,action,labels,created_at) VALUES (?,?,?,'label',json_array(?),'t')",
                [(e, i, a, lab) for e, i, a, lab in rows],
            )
            big._conn.execute("COMMIT")
        t = time.perf_counter()
        cur = big.current()
        res["derive_current_ms"] = {
            "events": n_events,
            "items": len(cur),
            "ms": round(1000 * (time.perf_counter() - t), 1),
        }
        inc = []
        for i in range(50):  # a click then the state the next page shows: incremental on a 10k-event log
            t = time.perf_counter()
            big.record(f"u{i}", "ana", "label", labels=["stop"])
            big.current()
            inc.append(1000 * (time.perf_counter() - t))
        res["click_then_state_on_big_log_ms"] = {
            "events": n_events,
            "p50": round(statistics.median(inc), 2),
            "p95": round(_pct(inc, 0.95), 2),
        }
        t = time.perf_counter()
        rep = agreement_report(big, tax)
        res["agreement_report_ms"] = {
            "items": rep["n_items_labeled"],
            "annotators": 3,
            "ms": round(1000 * (time.perf_counter() - t), 1),
        }

        ds = make_fixture_dataset(td / "ds", n_sessions=2, per_session=10, seed=seed)
        utts = load_utterances(ds)
        session = AnnotationSession(utts, AnnotationStore(td / "api.sqlite"), tax)
        c = TestClient(create_app(session), base_url="http://127.0.0.1")
        api = []
        for i in range(100):
            it = utts.items[i % len(utts)]
            t = time.perf_counter()
            r = c.post(
                f"/api/items/{it.item_id}/label", json={"annotator": "ana", "labels": [rng.choice(tax.label_names)]}
            )
            api.append(1000 * (time.perf_counter() - t))
            assert r.status_code == 200
        res["api_label_roundtrip_ms"] = {
            "p50": round(statistics.median(api), 2),
            "p95": round(_pct(api, 0.95), 2),
            "n_items": len(utts),
        }

        lost, extra, acked_total = 0, 0, 0
        for k in range(n_kill_trials):
            path = td / f"kill{k}.sqlite"
            AnnotationStore(path).close()
            p = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True)
            target = rng.randint(20, 120)
            acked = []
            for line in p.stdout:
                acked.append(int(line))
                if len(acked) >= target:
                    p.kill()
                    break
            p.wait()
            acked += [int(x) for x in p.stdout.read().split()]
            s2 = AnnotationStore(path)
            if not s2.integrity_ok():
                raise RuntimeError(f"{path}: integrity check failed after kill -9")
            stored = {e.seq for e in s2.events()}
            lost += len(set(acked) - stored)
            extra += len(stored - set(acked))
            acked_total += len(acked)
        res["kill9"] = {
            "trials": n_kill_trials,
            "acknowledged_clicks": acked_total,
            "acknowledged_lost": lost,
            "committed_not_acknowledged": extra,
        }
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps(res, indent=2), encoding="utf-8")
    md = [
        "# Annotation benchmarks",
        "",
        "Measured with `python benchmarks/bench_annotation.py` (SQLite WAL, synchronous=FULL).",
        "",
    ]
    md += [f"- {k}: {v}" for k, v in res.items() if k != "config"]
    (out / "bench.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    return res


def _stats(xs: list[float]) -> dict:
    if not xs:
        return {"n": 0}
    return {
        "n": len(xs),
        "p50": round(statistics.median(xs), 2),
        "p95": round(_pct(xs, 0.95), 2),
        "p99": round(_pct(xs, 0.99), 2),
        "max": round(max(xs), 2),
        "mean": round(statistics.fmean(xs), 2),
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(dataset: Path, db: Path, port: int, log_path: Path) -> tuple[subprocess.Popen, float]:
    """``nli annotate DATASET --team`` as its own process (what a team runs); returns it and the seconds to ready."""
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    log = open(log_path, "ab")
    t = time.perf_counter()
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "nli_coach",
            "annotate",
            str(dataset),
            "--team",
            "--no-model",
            "--port",
            str(port),
            "--db",
            str(db),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
    )
    log.close()
    deadline = time.time() + 120
    while time.time() < deadline:
        if p.poll() is not None:
            raise RuntimeError(
                f"annotation server exited with {p.returncode}: {log_path.read_text(errors='replace')[-2000:]}"
            )
        try:
            c = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
            c.request("GET", "/api/session")
            if c.getresponse().status == 200:
                c.close()
                return p, time.perf_counter() - t
        except OSError:
            time.sleep(0.1)
    p.kill()
    raise RuntimeError("annotation server did not come up in 120 s")


class _Annotator(threading.Thread):
    """One person clicking: label (sometimes skip) an item, open the next one, think, repeat."""

    def __init__(
        self,
        name: str,
        token: str,
        port: int,
        ids: list[str],
        labels: list[str],
        think_ms: tuple[float, float],
        seed: int,
        stop: threading.Event,
        killed: threading.Event,
    ) -> None:
        super().__init__(daemon=True, name=name)
        self.who, self.token, self.port, self.ids, self.labels = name, token, port, ids, labels
        self.think = think_ms
        self.rng = random.Random(seed)
        self.stop, self.killed = stop, killed
        self.acks: list[dict] = []  # acknowledged writes (HTTP 200 received)
        self.write_ms: list[float] = []
        self.read_ms: list[float] = []
        self.attempted = 0
        self.errors: list[str] = []  # before the kill: real failures
        self.in_flight_at_kill = 0
        self.busy = False  # a write is on the wire (the kill waits for one, so it lands mid-write)
        self.conn: http.client.HTTPConnection | None = None

    def _call(self, method: str, path: str, body: dict | None = None) -> tuple[int, dict]:
        if self.conn is None:
            self.conn = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        headers = {"Authorization": f"Bearer {self.token}", "Host": f"127.0.0.1:{self.port}"}
        data = None
        if body is not None:
            data = json.dumps(body).encode()
            headers["Content-Type"] = "application/json"
        try:
            self.conn.request(method, path, body=data, headers=headers)
            r = self.conn.getresponse()
            return r.status, json.loads(r.read() or b"{}")
        except BaseException:
            self.conn.close()
            self.conn = None
            raise

    def run(self) -> None:
        k = self.rng.randrange(len(self.ids))  # people start at different places and overlap
        while not self.stop.is_set():
            item = self.ids[k % len(self.ids)]
            k += 1
            if self.rng.random() < 0.1:
                path, body = f"/api/items/{item}/skip", {"event_id": uuid.uuid4().hex}
                action, labels = "skip", None
            else:
                labels = sorted(self.rng.sample(self.labels, self.rng.choice((1, 1, 1, 2))), key=self.labels.index)
                path, body = f"/api/items/{item}/label", {"labels": labels, "event_id": uuid.uuid4().hex}
                action = "label"
            self.attempted += 1
            t = time.perf_counter()
            self.busy = True
            try:
                status, data = self._call("POST", path, body)
            except Exception as e:
                self.busy = False
                if self.killed.is_set():
                    self.in_flight_at_kill += 1
                    return
                self.errors.append(f"{path}: {type(e).__name__}: {e}")
                continue
            ms = 1000 * (time.perf_counter() - t)
            self.busy = False
            if status != 200:
                self.errors.append(f"{path}: HTTP {status}: {data}")
                continue
            self.write_ms.append(ms)
            self.acks.append(
                {
                    "event_id": body["event_id"],
                    "item_id": item,
                    "annotator": self.who,
                    "action": action,
                    "labels": labels,
                    "seq": data["event"]["seq"],
                }
            )
            nxt = self.ids[k % len(self.ids)]
            t = time.perf_counter()
            try:
                status, _ = self._call("GET", f"/api/items/{nxt}")
            except Exception as e:
                if self.killed.is_set():
                    return
                self.errors.append(f"GET item: {type(e).__name__}: {e}")
                continue
            if status == 200:
                self.read_ms.append(1000 * (time.perf_counter() - t))
            lo, hi = self.think
            if hi > 0:
                self.stop.wait(self.rng.uniform(lo, hi) / 1000)


def team_load(
    out: Path,
    *,
    annotators: int = 10,
    seconds: float = 300.0,
    items: int = 2000,
    think_ms: tuple[float, float] = (200, 1000),
    seed: int = 0,
) -> dict:
    """The team load test (see the module docstring); writes ``team_load.json`` and ``team_load.md`` to ``out``."""
    from annotation.store import AnnotationStore
    from annotation.users import UserStore

    tax = load_taxonomy()
    rng = random.Random(seed)
    examples = [e for s in tax.subtypes for e in s.examples] or ["stop here"]
    res: dict = {
        "config": {
            "annotators": annotators,
            "seconds": seconds,
            "items": items,
            "think_ms": list(think_ms),
            "seed": seed,
            "server": "nli annotate DATASET --team --no-model (one uvicorn process; SQLite WAL, synchronous=FULL)",
            "client": "one thread and one keep-alive HTTP/1.1 connection per annotator, Authorization: Bearer token; "
            "each click = POST label (10% skip), then GET the next item, then think",
        },
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "load_avg_at_start": [round(x, 2) for x in os.getloadavg()],
        },
    }
    with tempfile.TemporaryDirectory() as td:
        td = Path(td)
        ds = td / "utterances.jsonl"
        with ds.open("w", encoding="utf-8") as f:
            for i in range(items):
                f.write(json.dumps({"id": f"u{i:05d}", "text": rng.choice(examples)}) + "\n")
        ids = [f"u{i:05d}" for i in range(items)]
        db = td / "annotations.sqlite"
        AnnotationStore(db).close()
        users = UserStore(db)
        tokens = {f"annotator{i:02d}": users.add(f"annotator{i:02d}") for i in range(annotators)}
        users.close()
        port = _free_port()
        proc, start_s = _start_server(ds, db, port, td / "server.log")
        res["server_start_s"] = round(start_s, 2)
        stop, killed = threading.Event(), threading.Event()
        workers = [
            _Annotator(n, tok, port, ids, tax.label_names, think_ms, seed * 1000 + i, stop, killed)
            for i, (n, tok) in enumerate(tokens.items())
        ]
        t0 = time.perf_counter()
        for w in workers:
            w.start()
        try:
            time.sleep(seconds)
            deadline = time.time() + 10  # kill -9 while at least one write is on the wire, if one comes within 10 s
            while time.time() < deadline and not any(w.busy for w in workers):
                time.sleep(0.0002)
            busy_at_kill = sum(w.busy for w in workers)
            killed.set()
            os.kill(proc.pid, signal.SIGKILL)  # while they are still clicking
            proc.wait(timeout=30)
        finally:
            stop.set()
            if proc.poll() is None:
                proc.kill()
        elapsed = time.perf_counter() - t0
        for w in workers:
            w.join(timeout=60)
        acks = [a for w in workers for a in w.acks]
        write_ms = [x for w in workers for x in w.write_ms]
        res["duration_s"] = round(elapsed, 1)
        res["writes"] = {
            "attempted": sum(w.attempted for w in workers),
            "acknowledged": len(acks),
            "per_s": round(len(acks) / elapsed, 1),
            "latency_ms": _stats(write_ms),
        }
        res["reads"] = {"latency_ms": _stats([x for w in workers for x in w.read_ms])}
        res["per_annotator_acknowledged"] = {w.who: len(w.acks) for w in workers}
        errors = [e for w in workers for e in w.errors]
        res["errors_before_kill"] = len(errors)
        res["error_samples"] = errors[:10]

        # restart on the same database, then check every acknowledged write, in the file and through the API
        port2 = _free_port()
        proc2, restart_s = _start_server(ds, db, port2, td / "server.log")
        try:
            st = AnnotationStore(db)
            events = st.events()
            by_id = {e.event_id: e for e in events}
            missing = [a for a in acks if a["event_id"] not in by_id]
            mismatched = [
                a
                for a in acks
                if a["event_id"] in by_id
                and (
                    (
                        by_id[a["event_id"]].item_id,
                        by_id[a["event_id"]].annotator,
                        by_id[a["event_id"]].action,
                        list(by_id[a["event_id"]].labels) if by_id[a["event_id"]].labels is not None else None,
                    )
                    != (a["item_id"], a["annotator"], a["action"], a["labels"])
                )
            ]
            acked_ids = {a["event_id"] for a in acks}
            expected: dict[str, dict[str, tuple[str, list | None]]] = {}
            for e in events:  # the log in commit order: every acknowledged event plus any committed as the server died
                expected.setdefault(e.annotator, {})[e.item_id] = (
                    "labeled" if e.action == "label" else "skipped",
                    list(e.labels) if e.labels else None,
                )
            api_checked = api_bad = 0
            check = random.Random(seed)
            for name, tok in tokens.items():
                w = _Annotator(name, tok, port2, ids, tax.label_names, (0, 0), 0, threading.Event(), threading.Event())
                status, q = w._call("GET", "/api/queue")
                assert status == 200, q
                mine = expected.get(name, {})
                for row in q["items"]:
                    api_checked += 1
                    if row["status"] != mine.get(row["item_id"], ("todo", None))[0]:
                        api_bad += 1
                for item_id in check.sample(sorted(mine), min(50, len(mine))):  # and the labels themselves
                    status, view = w._call("GET", f"/api/items/{item_id}")
                    want = mine[item_id]
                    if (
                        status != 200
                        or view["mine"] is None
                        or view["mine"]["status"] != want[0]
                        or (want[0] == "labeled" and view["mine"]["labels"] != want[1])
                    ):
                        api_bad += 1
            res["kill9"] = {
                "writes_on_the_wire_at_kill": busy_at_kill,
                "in_flight_at_kill": sum(w.in_flight_at_kill for w in workers),
                "acknowledged": len(acks),
                "acknowledged_present": len(acks) - len(missing),
                "acknowledged_missing": len(missing),
                "payload_mismatches": len(mismatched),
                "committed_not_acknowledged": len([e for e in events if e.event_id not in acked_ids]),
                "events_in_db": len(events),
                "integrity_ok": st.integrity_ok(),
                "restart_s": round(restart_s, 2),
                "api_checked": api_checked,
                "api_mismatches": api_bad,
            }
            st.close()
        finally:
            proc2.terminate()
            try:
                proc2.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc2.kill()
    out.mkdir(parents=True, exist_ok=True)
    (out / "team_load.json").write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
    (out / "team_load.md").write_text(_team_md(res), encoding="utf-8")
    return res


def _team_md(r: dict) -> str:
    c, w, k = r["config"], r["writes"], r["kill9"]
    lat, rd = w["latency_ms"], r["reads"]["latency_ms"]
    return "\n".join(
        [
            "# Annotation server: team load test",
            "",
            f"`python benchmarks/bench_annotation.py team-load --annotators {c['annotators']} --seconds {c['seconds']:g} --items {c['items']} "
            f"--think-ms {c['think_ms'][0]:g} {c['think_ms'][1]:g} --seed {c['seed']}`",
            "",
            f"{c['annotators']} annotators, each with their own token and connection, labeled at once for {r['duration_s']} s "
            f"against the real `nli annotate DATASET --team` process ({c['items']} utterances; think time {c['think_ms'][0]:g}-{c['think_ms'][1]:g} ms "
            f"between clicks). Machine: {r['machine']['cpus']} CPUs, {r['machine']['platform']}, load average at start "
            f"{r['machine']['load_avg_at_start']}.",
            "",
            "| | |",
            "| --- | --- |",
            f"| writes acknowledged | {w['acknowledged']} ({w['per_s']}/s), {r['errors_before_kill']} errors |",
            f"| write latency (POST label/skip, ms) | p50 {lat.get('p50')}, **p95 {lat.get('p95')}**, p99 {lat.get('p99')}, max {lat.get('max')} |",
            f"| read latency (GET next item, ms) | p50 {rd.get('p50')}, p95 {rd.get('p95')} |",
            f"| kill -9 while clicking (timed to land mid-write) | {k['writes_on_the_wire_at_kill']} write(s) on the wire; "
            f"{k['in_flight_at_kill']} request(s) cut off, never acknowledged |",
            f"| after restart: acknowledged labels present | **{k['acknowledged_present']} / {k['acknowledged']}** "
            f"(missing {k['acknowledged_missing']}, payload mismatches {k['payload_mismatches']}) |",
            f"| committed but not acknowledged (in flight at the kill) | {k['committed_not_acknowledged']} |",
            f"| API after restart (queue status of every item, labels of a sample) | {k['api_checked']} checked, {k['api_mismatches']} mismatches |",
            f"| SQLite integrity check | {'ok' if k['integrity_ok'] else 'FAILED'} |",
            f"| server start / restart | {r['server_start_s']} s / {k['restart_s']} s |",
            "",
            "Per annotator (acknowledged writes): "
            + ", ".join(f"{a} {n}" for a, n in r["per_annotator_acknowledged"].items()),
            "",
        ]
    )


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["team-load"]:
        ap = argparse.ArgumentParser(
            prog="python benchmarks/bench_annotation.py team-load",
            description="N annotators label at once against `nli annotate --team`, then kill -9 and check.",
        )
        ap.add_argument("--annotators", type=int, default=10)
        ap.add_argument("--seconds", type=float, default=300.0)
        ap.add_argument("--items", type=int, default=2000)
        ap.add_argument(
            "--think-ms",
            type=float,
            nargs=2,
            default=(200.0, 1000.0),
            metavar=("MIN", "MAX"),
            help="pause between one annotator's clicks, uniform in [MIN, MAX] ms (0 0: as fast as the server answers)",
        )
        ap.add_argument("--seed", type=int, default=0)
        ap.add_argument("--out", type=Path, default=Path("benchmarks/results/annotation_team"))
        a = ap.parse_args(argv[1:])
        res = team_load(
            a.out, annotators=a.annotators, seconds=a.seconds, items=a.items, think_ms=tuple(a.think_ms), seed=a.seed
        )
        print(json.dumps(res, indent=2))
        print(f"report: {a.out / 'team_load.md'}")
        ok = (
            res["kill9"]["acknowledged_missing"] == 0
            and res["kill9"]["payload_mismatches"] == 0
            and res["errors_before_kill"] == 0
        )
        raise SystemExit(0 if ok else 1)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("reports/bench-annotation"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kill-trials", type=int, default=5)
    a = ap.parse_args(argv)
    print(json.dumps(bench(a.out, n_kill_trials=a.kill_trials, seed=a.seed), indent=2))


if __name__ == "__main__":
    main()
