"""Benchmark the instruction classifier: accuracy, latency, throughput, training time.

    .venv/bin/python benchmarks/bench_classifier.py                 # shipped model, 2 threads
    .venv/bin/python benchmarks/bench_classifier.py --no-train --out /tmp/bench.json

Measures (issue 2, "What to measure"):
  * test-split accuracy / macro-F1 / command accuracy of the model under each runtime (PyTorch fp32,
    ONNX Runtime fp32, ONNX Runtime int8) and of the baselines (TF-IDF + LR, keyword rules);
  * ``Interpreter.interpret`` latency for one utterance (median, p95) per runtime;
  * batched throughput (``interpret_batch``, batches of 64) per runtime;
  * the same latency for a bare PyTorch MiniLM + 3-layer MLP (transformers ``AutoModel``, mean pooling, the
    same threads), measured in the same process and interleaved with the runtimes round by round, so the
    ratio ``interpret / bare`` holds under whatever load the machine has (issue 24: <= 1/3);
    ``--concurrent-load N`` runs N busy processes beside the latency rounds;
  * training time of the default model (frozen encoder): sentence vectors + MLP epochs.
Writes a JSON file and prints a table. The 1-minute load average is recorded next to the numbers:
on a shared machine, re-run on a quiet one before quoting them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def percentile(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    k = min(len(xs) - 1, max(0, round(q / 100 * (len(xs) - 1))))
    return xs[k]


class BarePyTorch:
    """The baseline a user would write: transformers ``AutoModel`` MiniLM, mean pooling, a 3-layer MLP."""

    def __init__(self, encoder_dir: Path, n_labels: int, threads: int) -> None:
        import torch
        from transformers import AutoModel, AutoTokenizer

        torch.set_num_threads(threads)
        self.torch = torch
        self.tok = AutoTokenizer.from_pretrained(str(encoder_dir))
        self.model = AutoModel.from_pretrained(str(encoder_dir)).eval()
        h = self.model.config.hidden_size
        self.mlp = torch.nn.Sequential(
            torch.nn.Linear(h, 256),
            torch.nn.ReLU(),
            torch.nn.Linear(256, 128),
            torch.nn.ReLU(),
            torch.nn.Linear(128, n_labels),
        ).eval()

    def __call__(self, text: str):
        torch = self.torch
        with torch.inference_mode():
            enc = self.tok([text], return_tensors="pt", truncation=True, max_length=128)
            hidden = self.model(**enc).last_hidden_state
            mask = enc["attention_mask"].unsqueeze(-1).float()
            pooled = (hidden * mask).sum(1) / mask.sum(1)
            return torch.softmax(self.mlp(pooled), -1)


def _busy(stop_at: float) -> None:
    """One core's worth of load: float work until ``stop_at``."""
    x = 1.0001
    while time.time() < stop_at:
        for _ in range(100_000):
            x = x * 1.0000001 % 3.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=None, help="model directory (default: the shipped one)")
    ap.add_argument("--threads", type=int, default=2, help="inference threads (the target machine has 2 cores)")
    ap.add_argument("--n-single", type=int, default=300, help="utterances timed one at a time")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--no-train", action="store_true", help="skip the training-time measurement")
    ap.add_argument("--runtimes", default="onnx-fp32,onnx-int8,torch", help="comma-separated runtimes to time")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rounds", type=int, default=10, help="latency rounds, the runtimes and the bare baseline in turn")
    ap.add_argument(
        "--concurrent-load",
        type=int,
        default=0,
        metavar="N",
        help="run N busy processes while the latencies are timed (the 'under load' figure)",
    )
    ap.add_argument("--no-bare", action="store_true", help="skip the bare PyTorch baseline")
    ap.add_argument("--data", default=None, help="labelled data (default: the shipped instruction corpus)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "classifier.json"))
    a = ap.parse_args()

    import torch

    from corpus.instructions import DEFAULT_DATA_DIR

    from nli_taxonomy import load_taxonomy
    from nli_taxonomy.baselines import KeywordMatcher, TfidfLogReg
    from nli_taxonomy.data import load_labeled_splits
    from nli_taxonomy.evaluation import Predictions, evaluate_predictions
    from nli_taxonomy.interpreter import Interpreter

    torch.set_num_threads(a.threads)
    tax = load_taxonomy()
    splits = load_labeled_splits(a.data or DEFAULT_DATA_DIR, tax)
    test = splits["test"]
    texts = test.texts
    result: dict = {
        "machine": {
            "cpus": os.cpu_count(),
            "threads": a.threads,
            "python": platform.python_version(),
            "load_avg_1m_start": os.getloadavg()[0],
        },
        "data": {"train": len(splits["train"]), "validation": len(splits["validation"]), "test": len(test)},
        "runtimes": {},
    }

    def metrics(name: str, probs, multi=None) -> dict:
        r = evaluate_predictions(Predictions(name, probs, multi), test, tax, n_boot=500, seed=a.seed)
        return {k: r[k] for k in ("accuracy", "accuracy_ci95", "macro_f1", "command_accuracy", "type_accuracy", "ece")}

    ref_pred = None
    timed: dict = {}
    for rt in [x.strip() for x in a.runtimes.split(",") if x.strip()]:
        backend = "torch" if rt == "torch" else "onnx"
        it = Interpreter.from_pretrained(a.model, backend=backend, quantize=rt.endswith("int8"), num_threads=a.threads)
        clf = it.classifier
        scores = clf.predict_scores(texts, a.batch_size)
        pred = scores.probs.argmax(1)
        row = metrics(rt, scores.probs, scores.multi)
        if ref_pred is None:
            ref_pred = pred
        row["agreement_with_first"] = float((pred == ref_pred).mean())
        result["runtimes"][rt] = row
        timed[rt] = it.interpret
    if not a.no_bare:
        timed["bare-pytorch"] = BarePyTorch(clf.encoder_dir, len(tax.label_names), a.threads)

    # batch-1 latency: every contender in turn, round by round, so a load that comes and goes hits them alike
    for f in timed.values():
        for t in texts[:20]:  # warm-up
            f(t)
    helpers = []
    if a.concurrent_load:
        import multiprocessing as mp

        stop_at = time.time() + 3600
        helpers = [
            mp.get_context("spawn").Process(target=_busy, args=(stop_at,), daemon=True)
            for _ in range(a.concurrent_load)
        ]
        for h in helpers:
            h.start()
        time.sleep(1.0)
    result["machine"]["load_avg_1m_timing"] = os.getloadavg()[0]
    lat: dict = {k: [] for k in timed}
    per_round = max(1, a.n_single // a.rounds)
    try:
        for r in range(a.rounds):
            for name, f in timed.items():
                for i in range(r * per_round, (r + 1) * per_round):
                    t = texts[i % len(texts)]
                    t0 = time.perf_counter()
                    f(t)
                    lat[name].append((time.perf_counter() - t0) * 1000)
    finally:
        for h in helpers:
            h.terminate()
    if "bare-pytorch" in lat:
        result["bare_pytorch"] = {
            "latency_ms_p50": statistics.median(lat["bare-pytorch"]),
            "latency_ms_p95": percentile(lat["bare-pytorch"], 95),
            "concurrent_load": a.concurrent_load,
        }
    for rt, row in result["runtimes"].items():
        row["latency_ms_p50"] = statistics.median(lat[rt])
        row["latency_ms_p95"] = percentile(lat[rt], 95)
        if "bare_pytorch" in result:
            row["p50_vs_bare_pytorch"] = row["latency_ms_p50"] / result["bare_pytorch"]["latency_ms_p50"]

    for rt, row in result["runtimes"].items():
        backend = "torch" if rt == "torch" else "onnx"
        it = Interpreter.from_pretrained(a.model, backend=backend, quantize=rt.endswith("int8"), num_threads=a.threads)
        reps = max(1, 2000 // len(texts))
        t0 = time.perf_counter()
        for _ in range(reps):
            for s in range(0, len(texts), a.batch_size):
                it.interpret_batch(texts[s : s + a.batch_size], batch_size=a.batch_size)
        row["throughput_utt_per_s"] = reps * len(texts) / (time.perf_counter() - t0)
        print(
            f"{rt}: acc {row['accuracy']:.4f}  p50 {row['latency_ms_p50']:.2f} ms  p95 {row['latency_ms_p95']:.2f} ms  "
            f"{row['throughput_utt_per_s']:.0f} utt/s",
            file=sys.stderr,
        )

    tfidf = TfidfLogReg(tax.label_names, seed=a.seed).fit(splits["train"], tax)
    result["baselines"] = {
        "tfidf_logreg": metrics("tfidf_logreg", tfidf.predict_proba(texts)),
        "keyword_rules": metrics("keyword_rules", KeywordMatcher.from_file(tax).predict_proba(texts)),
    }

    if not a.no_train:
        from nli_taxonomy.model import InstructionClassifier
        from nli_taxonomy.training import EmbeddingCache, TrainingArguments, train_classifier

        shipped = InstructionClassifier.from_pretrained(a.model)
        known = set(TrainingArguments.__dataclass_fields__)
        args = TrainingArguments(**{k: v for k, v in shipped.config.training.items() if k in known})
        t0 = time.perf_counter()
        cold = EmbeddingCache(
            args.encoder, args.max_length, pool_layers=args.pool_layers, persist=False
        )  # time it cold
        clf, res = train_classifier(
            splits["train"], splits["validation"], tax, args, embeddings=cold, on_epoch=lambda e: None, progress=False
        )
        wall = time.perf_counter() - t0
        result["training"] = {
            "mode": args.mode,
            "pool_layers": args.pool_layers,
            "wall_s": wall,
            "embed_s": res.embed_seconds,
            "mlp_epochs_s": res.train_seconds,
            "epochs_run": res.epochs_run,
            "best_epoch": res.best_epoch,
            "val_accuracy": res.val_accuracy,
            "heads": args.ensemble,
            "head_val_accuracy": res.member_val_accuracy,
            "same_as_shipped": bool(
                all((clf.head_weights[k] == shipped.head_weights[k]).all() for k in shipped.head_weights)
            ),
        }
        print(
            f"training ({args.mode}, {args.ensemble} heads): {wall:.1f} s wall ({res.embed_seconds:.1f} s sentence vectors, "
            f"{res.train_seconds:.1f} s for the heads, <= {res.epochs_run} epochs each); "
            f"identical to the shipped model: {result['training']['same_as_shipped']}",
            file=sys.stderr,
        )

    result["machine"]["load_avg_1m_end"] = os.getloadavg()[0]
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from nli_taxonomy.atomic import atomic_write_text

    atomic_write_text(out, json.dumps(result, indent=2) + "\n")

    print(
        f"\nclassifier benchmark ({a.threads} threads, load avg {result['machine']['load_avg_1m_start']:.1f}"
        f" -> {result['machine']['load_avg_1m_end']:.1f}; test n={len(test)})"
    )
    print(f"{'runtime':<14}{'accuracy':>10}{'macro-F1':>10}{'command':>10}{'p50 ms':>9}{'p95 ms':>9}{'utt/s':>9}")
    for rt, r in result["runtimes"].items():
        print(
            f"{rt:<14}{r['accuracy']:>10.4f}{r['macro_f1']:>10.4f}{r['command_accuracy']:>10.4f}"
            f"{r['latency_ms_p50']:>9.2f}{r['latency_ms_p95']:>9.2f}{r['throughput_utt_per_s']:>9.0f}"
        )
    if "bare_pytorch" in result:
        b = result["bare_pytorch"]
        print(
            f"{'bare-pytorch':<14}{'':>30}{b['latency_ms_p50']:>9.2f}{b['latency_ms_p95']:>9.2f}"
            f"   (interpret p50 / bare: "
            + ", ".join(f"{rt} {r['p50_vs_bare_pytorch']:.2f}" for rt, r in result["runtimes"].items())
            + ")"
        )
    for name, r in result["baselines"].items():
        print(f"{name:<14}{r['accuracy']:>10.4f}{r['macro_f1']:>10.4f}{r['command_accuracy']:>10.4f}")
    if "training" in result:
        t = result["training"]
        print(
            f"training: {t['wall_s']:.1f} s ({t['embed_s']:.1f} s vectors + {t['mlp_epochs_s']:.1f} s MLP, {t['epochs_run']} epochs)"
        )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
