"""Annotation benchmarks: click latency, state derivation, agreement speed, and kill -9 durability.

Run: ``python -m annotation.bench --out reports/bench-annotation`` (re-runnable; writes bench.json/.md).
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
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
        res["derive_current_ms"] = {"events": n_events, "items": len(cur), "ms": round(1000 * (time.perf_counter() - t), 1)}
        inc = []
        for i in range(50):  # a click then the state the next page shows: incremental on a 10k-event log
            t = time.perf_counter()
            big.record(f"u{i}", "ana", "label", labels=["stop"])
            big.current()
            inc.append(1000 * (time.perf_counter() - t))
        res["click_then_state_on_big_log_ms"] = {"events": n_events, "p50": round(statistics.median(inc), 2), "p95": round(_pct(inc, 0.95), 2)}
        t = time.perf_counter()
        rep = agreement_report(big, tax)
        res["agreement_report_ms"] = {"items": rep["n_items_labeled"], "annotators": 3, "ms": round(1000 * (time.perf_counter() - t), 1)}

        ds = make_fixture_dataset(td / "ds", n_sessions=2, per_session=10, seed=seed)
        utts = load_utterances(ds)
        session = AnnotationSession(utts, AnnotationStore(td / "api.sqlite"), tax)
        c = TestClient(create_app(session))
        api = []
        for i in range(100):
            it = utts.items[i % len(utts)]
            t = time.perf_counter()
            r = c.post(f"/api/items/{it.item_id}/label", json={"annotator": "ana", "labels": [rng.choice(tax.label_names)]})
            api.append(1000 * (time.perf_counter() - t))
            assert r.status_code == 200
        res["api_label_roundtrip_ms"] = {"p50": round(statistics.median(api), 2), "p95": round(_pct(api, 0.95), 2), "n_items": len(utts)}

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
        res["kill9"] = {"trials": n_kill_trials, "acknowledged_clicks": acked_total, "acknowledged_lost": lost, "committed_not_acknowledged": extra}
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench.json").write_text(json.dumps(res, indent=2), encoding="utf-8")
    md = ["# Annotation benchmarks", "", "Measured with `python -m annotation.bench` (SQLite WAL, synchronous=FULL).", ""]
    md += [f"- {k}: {v}" for k, v in res.items() if k != "config"]
    (out / "bench.md").write_text("\n".join(md) + "\n", encoding="utf-8")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("reports/bench-annotation"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--kill-trials", type=int, default=5)
    a = ap.parse_args()
    print(json.dumps(bench(a.out, n_kill_trials=a.kill_trials, seed=a.seed), indent=2))


if __name__ == "__main__":
    main()
