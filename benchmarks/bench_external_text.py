"""The classifier on text written by people outside the project (issue 12). Re-runnable.

``benchmarks/data/external_text/external_text.jsonl`` holds instructions and feedback from public
sources (passengers to self-driving cars, driving examiners and instructors, crowd workers giving
feedback to learning agents; ``SOURCES.md`` names each source and its licence), labelled with the
taxonomy by the DATA_CARD rules. It is for evaluation only: nothing here trains a model.

Reports subtype accuracy (the label the plug-in acts on), type accuracy, command accuracy
(right command or right no-op) and safety inversions (a stop or slow-down applied as a speed-up), overall, per kind and per source, and again without the items
whose normalised text also occurs in the training corpus (short phrases such as "good job" do).

    .venv/bin/python benchmarks/bench_external_text.py [--model DIR] [--out DIR]

``--families`` (issue 24) adds the honest measure of phrasing nobody here wrote for the model: every phrasing
family of the instruction corpus (a source file such as ``v3_praise.txt``, or the slot-filling templates) is
held out in turn, a model is trained on the rest with the default recipe (``--fold-ensemble`` heads; the
validation split minus the family stops it early), and it is scored on every item of the held-out family.
Folds are written to ``families/folds.jsonl`` as they finish, keyed by the recipe and the corpus, so an
interrupted run resumes and a changed recipe or corpus retrains::

    .venv/bin/python benchmarks/bench_external_text.py --families [--fold-ensemble 1] [--workers 2] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))
DATA = ROOT / "benchmarks" / "data" / "external_text" / "external_text.jsonl"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default=None, help="classifier folder (default: the shipped model)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "external_text")
    ap.add_argument(
        "--families",
        nargs="?",
        const="all",
        default=None,
        metavar="NAMES",
        help="also run leave-one-family-out: all families, or a comma-separated list",
    )
    ap.add_argument("--families-only", action="store_true", help="run only the leave-one-family-out measure")
    ap.add_argument("--fold-ensemble", type=int, default=1, help="heads per fold model (the shipped model has 4)")
    ap.add_argument(
        "--groups",
        type=int,
        default=5,
        help="deal the families into this many folds (0: one fold per family, 41 models)",
    )
    ap.add_argument("--workers", type=int, default=2, help="folds trained side by side (one core each)")
    ap.add_argument("--seed", type=int, default=0, help="training seed of every fold")
    ap.add_argument("--data", type=Path, default=None, help="instruction corpus folder (default: the shipped one)")
    ap.add_argument(
        "--train-arg",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a candidate recipe for the fold models: a TrainingArguments field and its value as JSON, e.g. "
        "'pool_layers=[4,5,6]' (repeatable; give another --out to keep the default recipe's figures)",
    )
    args = ap.parse_args(argv)
    if args.families_only and args.families is None:
        args.families = "all"
    if args.families is not None:
        from leave_family_out import run_families  # benchmarks/ is on sys.path

        run_families(args)
        if args.families_only:
            return 0
    from corpus.build_instruction_corpus import dedup_key as normalise
    from corpus.instructions import load_instruction_corpus
    from nli_taxonomy.atomic import atomic_write_text
    from nli_taxonomy.interpreter import Interpreter
    from nli_taxonomy.jsonl import iter_jsonl

    rows = [obj for _, obj in iter_jsonl(DATA)]
    it = Interpreter.from_pretrained(args.model)
    tax = it.taxonomy
    train = {normalise(t) for split in ("train", "validation") for t in load_instruction_corpus()[split]["text"]}
    ins = it.interpret_batch([r["text"] for r in rows])

    def command_ok(r, i) -> bool:
        want = tax.subtype(r["label"]).actionable
        return (not i.is_noop and i.subtype == r["label"]) if want else i.is_noop

    def score(pairs) -> dict:
        n = max(len(pairs), 1)
        return {
            "n": len(pairs),
            "subtype_accuracy": sum(i.subtype == r["label"] for r, i in pairs) / n,
            "safety_inversions": sum(
                r["label"] in ("stop", "slow_down") and not i.is_noop and i.subtype == "speed_up" for r, i in pairs
            ),
            "type_accuracy": sum(i.type == tax.type_of(r["label"]) for r, i in pairs) / n,
            "command_accuracy": sum(command_ok(r, i) for r, i in pairs) / n,
        }

    pairs = list(zip(rows, ins))
    unseen = [(r, i) for r, i in pairs if normalise(r["text"]) not in train]
    by_kind, by_source = defaultdict(list), defaultdict(list)
    for r, i in pairs:
        by_kind[r["kind"]].append((r, i))
        by_source[r["source"]].append((r, i))
    res = {
        "model": args.model or "shipped default",
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "all": score(pairs),
        "not_in_training_text": score(unseen),
        "by_kind": {k: score(v) for k, v in sorted(by_kind.items())},
        "by_source": {k: score(v) for k, v in sorted(by_source.items())},
        "confusions": Counter(f"{r['label']} -> {i.subtype}" for r, i in pairs if i.subtype != r["label"]).most_common(
            20
        ),
        "errors": [
            {"text": r["text"], "label": r["label"], "predicted": i.subtype, "source": r["source"]}
            for r, i in pairs
            if i.subtype != r["label"]
        ],
    }
    lines = [
        "# External text set (issue 12)",
        "",
        f"Model: `{res['model']}`; {res['date']}. Sources: `benchmarks/data/external_text/SOURCES.md`.",
        "",
        "| slice | n | subtype accuracy | type accuracy | command accuracy | stop/slow applied as speed-up |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in (
        [("all", res["all"]), ("not in the training text", res["not_in_training_text"])]
        + [(f"kind: {k}", v) for k, v in res["by_kind"].items()]
        + [(f"source: {k}", v) for k, v in res["by_source"].items()]
    ):
        lines.append(
            f"| {name} | {s['n']} | {100 * s['subtype_accuracy']:.1f}% | {100 * s['type_accuracy']:.1f}% | "
            f"{100 * s['command_accuracy']:.1f}% | {s['safety_inversions']} |"
        )
    lines += [
        "",
        "Most frequent confusions (label -> predicted): " + ", ".join(f"{k} ({n})" for k, n in res["confusions"][:12]),
        "",
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "external_text.json", json.dumps(res, indent=1))
    atomic_write_text(args.out / "external_text.md", "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
