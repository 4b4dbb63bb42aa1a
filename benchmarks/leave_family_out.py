"""Leave-one-family-out evaluation of the classifier (issue 24): how it reads phrasing it was not trained on.

A *family* is where a phrasing came from: one source file of the instruction corpus
(``corpus/data/instructions/sources/*.txt``; ``stop`` is the first hand-written stop file, ``v3_praise`` a later
round of praise) or the slot-filling templates. For each family F a model is trained with the default recipe on
the train split minus F, early-stopped on the validation split minus F, and scored on every item of F (all
three splits: none of them was seen). Run through ``benchmarks/bench_external_text.py --families``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections import Counter
from pathlib import Path
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Any

import numpy as np

GOOD_GREAT = {("good", "great"), ("great", "good")}


def _fingerprint(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _score(rows: list[dict], tax) -> dict:
    """Command / subtype / type accuracy and good<->great confusions over scored rows."""
    n = max(len(rows), 1)

    def command_ok(r: dict) -> bool:
        return (not r["noop"] and r["predicted"] == r["label"]) if tax.subtype(r["label"]).actionable else r["noop"]

    return {
        "n": len(rows),
        "command_accuracy": sum(command_ok(r) for r in rows) / n,
        "subtype_accuracy": sum(r["predicted"] == r["label"] for r in rows) / n,
        "type_accuracy": sum(tax.type_of(r["predicted"]) == tax.type_of(r["label"]) for r in rows) / n,
        "good_great_confusions": sum((r["label"], r["predicted"]) in GOOD_GREAT for r in rows),
        "safety_inversions": sum(
            r["label"] in ("stop", "slow_down") and not r["noop"] and r["predicted"] == "speed_up" for r in rows
        ),
    }


class _CachedClassifier:
    """The fold's classifier reading sentence vectors from the shared cache (the same vectors the plug-in
    computes one utterance at a time), so scoring a family does not encode its items again."""

    def __init__(self, clf, cache) -> None:
        self._clf, self._cache = clf, cache
        self.config, self.label_names, self.encoder_dir = clf.config, clf.label_names, clf.encoder_dir

    def predict_scores(self, texts, batch_size: int = 64):
        return self._clf.scores_from_embeddings(self._cache(list(texts)))


def family_folds(sizes: dict[str, int], groups: int) -> list[list[str]]:
    """The folds: one family each (``groups == 0``), or the families dealt into ``groups`` folds of about equal
    size (largest first, each to the smallest fold so far; ties by name), so every family is still scored by a
    model that saw none of it, at a fraction of the cost."""
    names = sorted(sizes)
    if groups <= 0 or groups >= len(names):
        return [[f] for f in names]
    folds: list[list[str]] = [[] for _ in range(groups)]
    load = [0] * groups
    for f in sorted(names, key=lambda f: (-sizes[f], f)):
        j = min(range(groups), key=lambda j: (load[j], j))
        folds[j].append(f)
        load[j] += sizes[f]
    return [sorted(fold) for fold in folds]


def _train_args(pairs: list[str]) -> dict[str, Any]:
    """``["pool_layers=[4,5,6]", "dropout=0.5"]`` -> TrainingArguments overrides; an unknown field or a value that
    is not JSON is refused, naming it."""
    from nli_taxonomy.training import TrainingArguments

    known = {f.name for f in dataclasses.fields(TrainingArguments)}
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or key not in known or key in ("ensemble", "seed"):
            raise SystemExit(
                f"--train-arg {pair!r}: expected KEY=VALUE with KEY a TrainingArguments field other than ensemble and "
                f"seed (--fold-ensemble, --seed): {', '.join(sorted(known - {'ensemble', 'seed'}))}"
            )
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            raise SystemExit(f"--train-arg {pair!r}: the value must be JSON (a string in double quotes)") from None
    return out


def run_families(args) -> dict:
    """Train and score one fold per family (resumable); write ``families.json`` / ``families.md``."""
    from corpus.build_instruction_corpus import record_families
    from corpus.instructions import DEFAULT_DATA_DIR
    from nli_taxonomy.atomic import atomic_write_json, atomic_write_text
    from nli_taxonomy.data import load_labeled_splits
    from nli_taxonomy.interpreter import Interpreter, split_clauses
    from nli_taxonomy.taxonomy import load_taxonomy
    from nli_taxonomy.training import EmbeddingCache, TrainingArguments, train_classifier

    tax = load_taxonomy()
    data_dir = args.data or DEFAULT_DATA_DIR
    splits = load_labeled_splits(data_dir, tax)
    families = record_families(data_dir / "sources", tax)
    fam_of = {split: [families.get(i, "unknown") for i in ex.ids] for split, ex in splits.items()}
    names = sorted({f for fs in fam_of.values() for f in fs})
    if args.families != "all":
        wanted = [f.strip() for f in args.families.split(",") if f.strip()]
        unknown = sorted(set(wanted) - set(names))
        if unknown:
            raise SystemExit(f"--families: unknown family {unknown}; the corpus has: {', '.join(names)}")
        names = wanted
    folds = family_folds({f: sum(f == g for fs in fam_of.values() for g in fs) for f in names}, args.groups)
    targs = TrainingArguments(
        ensemble=args.fold_ensemble, seed=args.seed, **_train_args(getattr(args, "train_arg", []))
    )
    corpus_hash = _fingerprint(
        {
            s: hashlib.sha256(
                "\n".join(f"{i}\t{t}\t{l}" for i, t, l in zip(ex.ids, ex.texts, ex.label)).encode()
            ).hexdigest()
            for s, ex in splits.items()
        }
    )
    import inspect

    import nli_taxonomy.model
    import nli_taxonomy.onnx_runtime
    import nli_taxonomy.training
    from nli_taxonomy.encoder import resolve_encoder
    from nli_taxonomy.onnx_runtime import encoder_fingerprint

    def source_hash(*modules) -> str:
        return hashlib.sha256("".join(inspect.getsource(m) for m in modules).encode()).hexdigest()

    models_key = _fingerprint(
        {
            "training": dataclasses.asdict(targs),
            "corpus": corpus_hash,
            "families": families,
            "folds": folds,
            # the sentence vectors (weights, exported graph, pooling) and the trainer's code: a fold model made
            # under another of either is not reused
            "encoder": encoder_fingerprint(resolve_encoder(targs.encoder), targs.pool_layers),
            "trainer": source_hash(nli_taxonomy.training),
        }
    )
    # the scores also depend on how the plug-in reads the model's outputs (clauses, safety rules, thresholds):
    # a change there re-scores the saved fold models without training them again
    taxonomy_file = Path(tax.source)
    reading = {
        "interpreter": source_hash(inspect.getmodule(Interpreter)),
        "head": source_hash(nli_taxonomy.model, nli_taxonomy.onnx_runtime),
        "taxonomy": hashlib.sha256(taxonomy_file.read_bytes()).hexdigest() if taxonomy_file.is_file() else "",
    }
    key = _fingerprint({"models": models_key, "reading": reading})

    out = args.out / "families"
    out.mkdir(parents=True, exist_ok=True)
    folds_path = out / "folds.jsonl"
    done: dict[str, dict] = {}
    if folds_path.is_file():
        for line in folds_path.read_text(encoding="utf-8").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by an interrupted run: that fold is trained again
            if rec.get("key") == key:
                done[rec["family"]] = rec
    todo = [fold for fold in folds if not all(f in done for f in fold)]
    print(
        f"leave-families-out: {len(names)} families in {len(folds)} folds "
        f"({'one family a fold' if args.groups == 0 else f'{args.groups} groups of families'}); "
        f"{len(folds) - len(todo)} folds already done ({folds_path}), {len(todo)} to train "
        f"({args.fold_ensemble} head(s) a fold, {args.workers} at a time)",
        flush=True,
    )

    # every text a fold will score, clauses included, is encoded once up front (the cache is then read-only
    # while the folds train side by side in threads)
    cache = EmbeddingCache(targs.encoder, targs.max_length, pool_layers=targs.pool_layers, progress=True)
    all_texts = [t for ex in splits.values() for t in ex.texts]
    cache(all_texts + [c for t in all_texts for c in split_clauses(t) if c != t])

    def subset(split: str, keep) -> Any:
        ex = splits[split]
        return ex.subset([i for i, f in enumerate(fam_of[split]) if keep(f)])

    def fold_dir(fold: list[str]) -> Path:
        return out / "models" / _fingerprint({"models": models_key, "fold": fold})

    def train_fold(fold: list[str]):
        """The fold's model: trained (and saved under ``families/models/``), or loaded when saved already."""
        out_of = set(fold)
        tr, va = subset("train", lambda f: f not in out_of), subset("validation", lambda f: f not in out_of)
        saved = fold_dir(fold)
        if (saved / "stats.json").is_file():
            from nli_taxonomy.model import InstructionClassifier

            stats = json.loads((saved / "stats.json").read_text(encoding="utf-8"))
            return fold, InstructionClassifier.from_pretrained(saved), stats, len(tr)
        t0 = time.perf_counter()
        clf, res = train_classifier(tr, va, tax, targs, embeddings=cache, on_epoch=lambda e: None, progress=False)
        stats = {"train_seconds": round(time.perf_counter() - t0, 1), "epochs": res.epochs_run}
        clf.save_pretrained(saved)
        atomic_write_json(saved / "stats.json", stats)
        return fold, clf, stats, len(tr)

    t_start = time.perf_counter()
    with folds_path.open("a", encoding="utf-8") as fh, ThreadPoolExecutor(max(1, args.workers)) as pool:
        futures = [pool.submit(train_fold, f) for f in todo]
        for k, fut in enumerate(as_completed(futures), 1):
            fold, clf, stats, n_train = fut.result()
            secs = stats["train_seconds"]
            it = Interpreter(_CachedClassifier(clf, cache), tax)
            for family in fold:
                held = [(s, i) for s in splits for i, f in enumerate(fam_of[s]) if f == family]
                texts = [splits[s].texts[i] for s, i in held]
                ins = it.interpret_batch(texts)
                rows = [
                    {
                        "text": t,
                        "label": splits[s].label[i],
                        "split": s,
                        "predicted": x.subtype or "none",
                        "noop": x.is_noop,
                    }
                    for (s, i), t, x in zip(held, texts, ins)
                ]
                rec = {
                    "key": key,
                    "family": family,
                    "fold": fold,
                    "train_seconds": secs,
                    "epochs": stats["epochs"],
                    "n_train": n_train,
                    **_score(rows, tax),
                    "rows": rows,
                }
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                done[family] = rec
            left = (time.perf_counter() - t_start) / k * (len(todo) - k)
            print(
                f"  [{k}/{len(todo)}] held out {', '.join(fold)}: command accuracy "
                + ", ".join(f"{f} {100 * done[f]['command_accuracy']:.1f}%" for f in fold)
                + f" ({secs:.0f} s, {stats['epochs']} epochs; ~{left / 60:.0f} min left)",
                flush=True,
            )

    per = {f: {k: v for k, v in done[f].items() if k not in ("rows", "key")} for f in names}
    all_rows = [r for f in names for r in done[f]["rows"]]
    mean = float(np.mean([per[f]["command_accuracy"] for f in names]))
    worst = min(names, key=lambda f: per[f]["command_accuracy"])
    res = {
        "date": time.strftime("%Y-%m-%d %H:%M"),
        "recipe": dataclasses.asdict(targs),
        "key": key,
        "groups": args.groups,
        "folds": folds,
        "families": len(names),
        "mean_command_accuracy": mean,
        "min_command_accuracy": per[worst]["command_accuracy"],
        "worst_family": worst,
        "pooled": _score(all_rows, tax),
        "per_family": per,
        "confusions": Counter(
            f"{r['label']} -> {r['predicted']}" for r in all_rows if r["predicted"] != r["label"]
        ).most_common(25),
    }
    how = (
        "each family held out in turn"
        if args.groups == 0
        else f"the families dealt into {len(folds)} folds of about equal size, each fold held out in turn"
    )
    overrides = list(getattr(args, "train_arg", []))
    recipe = "default recipe" + (f" with {', '.join(overrides)}" if overrides else "")
    flags = "".join(f" --train-arg '{o}'" for o in overrides)
    lines = [
        "# Leave families out (issue 24)",
        "",
        f"{res['date']}. The phrasing families of `corpus/data/instructions/sources/` ({how}); the model "
        f"({recipe}, {args.fold_ensemble} head(s), seed {args.seed}) trained on the rest, scored on "
        "every item of the held-out families. Command: `python benchmarks/bench_external_text.py --families "
        f"--groups {args.groups} --fold-ensemble {args.fold_ensemble} --seed {args.seed}{flags}`.",
        "",
        f"**Mean command accuracy over {len(names)} families: {100 * mean:.1f}%**; lowest "
        f"{100 * res['min_command_accuracy']:.1f}% (`{worst}`); pooled over all "
        f"{res['pooled']['n']} items {100 * res['pooled']['command_accuracy']:.1f}%; good/great confusions "
        f"{res['pooled']['good_great_confusions']}.",
        "",
        "| family | n | command accuracy | subtype accuracy | good/great confusions | stop/slow as speed-up |",
        "|---|---|---|---|---|---|",
    ]
    for f in sorted(names, key=lambda f: per[f]["command_accuracy"]):
        s = per[f]
        lines.append(
            f"| {f} | {s['n']} | {100 * s['command_accuracy']:.1f}% | {100 * s['subtype_accuracy']:.1f}% | "
            f"{s['good_great_confusions']} | {s['safety_inversions']} |"
        )
    lines += [
        "",
        "Folds: " + "; ".join(", ".join(f) for f in folds) if args.groups else "",
        "",
        "Most frequent confusions (label -> predicted): " + ", ".join(f"{k} ({n})" for k, n in res["confusions"][:15]),
        "",
    ]
    atomic_write_json(out / "families.json", res)
    atomic_write_text(out / "families.md", "\n".join(lines))
    print("\n".join(lines[:8]), flush=True)
    return res
