"""One evaluation run: the trained model and the baselines on the same split, plus k-fold CV.

Builds the report dict that :mod:`nli_taxonomy.report` renders; ``nli evaluate``, the notebook and
``benchmarks/bench_classifier.py`` all go through :func:`run_evaluation`.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from pathlib import Path
from typing import Any

from nli_taxonomy.baselines import KeywordMatcher, TfidfLogReg
from nli_taxonomy.data import LabeledExamples, load_labeled_splits, pick_split
from nli_taxonomy.evaluation import Predictions, cross_validate, evaluate_predictions
from nli_taxonomy.model import InstructionClassifier
from nli_taxonomy.taxonomy import Taxonomy, load_taxonomy
from nli_taxonomy.training import EmbeddingCache, TrainingArguments, train_classifier

log = logging.getLogger("nli_taxonomy")
MODEL_NAME = "bert_mlp"


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _training_args_of(clf: InstructionClassifier) -> TrainingArguments:
    known = {f.name for f in dataclasses.fields(TrainingArguments)}
    saved = {k: v for k, v in (clf.config.training or {}).items() if k in known}
    saved.setdefault("encoder", clf.config.encoder)
    saved.setdefault("ensemble", clf.config.ensemble_size)  # a model saved before ensembles: one head
    return TrainingArguments(**saved)


def run_evaluation(
    model: str | Path | InstructionClassifier | None,
    data: Any,
    split: str = "test",
    *,
    taxonomy: Taxonomy | None = None,
    folds: int = 0,
    fold_heads: int | None = None,
    baselines: bool = True,
    baseline_train: Any = None,
    n_boot: int = 1000,
    seed: int = 0,
    backend: str = "auto",
    progress: bool = True,
) -> dict[str, Any]:
    """Score ``model`` (a directory, a loaded classifier, or ``None`` for the shipped default).

    Args:
        data: labelled data (see :func:`nli_taxonomy.data.load_labeled_splits`; required: the caller
            names it, e.g. ``corpus.instructions.DEFAULT_DATA_DIR`` for the shipped corpus).
        split: the split to score (a single-file source is scored whole).
        folds: ``K >= 2`` adds K-fold cross-validation on train + validation of ``data``, retraining
            the classifier (with its saved training arguments) and the baselines per fold.
        fold_heads: MLP heads per fold model (default: the model's own ensemble size); fewer make
            CV faster but score a smaller ensemble than the one evaluated on ``split``.
        baselines: also score TF-IDF + logistic regression and the keyword rules.
        baseline_train: where the TF-IDF baseline learns from when ``data`` has no train split (a
            single file); without either it is skipped.
        progress: say on stderr what it is doing (a line per stage; in CV, per fold and every 10 s).
    """
    say = _say if progress else (lambda text: None)
    tax = taxonomy or load_taxonomy()
    clf = (
        model
        if isinstance(model, InstructionClassifier)
        else InstructionClassifier.from_pretrained(model, backend=backend)
    )
    splits = load_labeled_splits(data, tax)
    origin = str(data) if isinstance(data, (str, Path)) else "<in-memory dataset>"
    examples = pick_split(splits, split, origin)
    say(f"evaluate: scoring {MODEL_NAME} on {split} ({len(examples)} utterances, {n_boot} bootstrap resamples)")
    t0 = time.perf_counter()
    scores = clf.predict_scores(examples.texts)
    predict_s = time.perf_counter() - t0
    cfg = clf.config
    results = {
        MODEL_NAME: evaluate_predictions(
            Predictions(MODEL_NAME, scores.probs, scores.multi),
            examples,
            tax,
            threshold=cfg.threshold,
            margin=cfg.margin,
            multilabel_threshold=cfg.multilabel_threshold,
            n_boot=n_boot,
            seed=seed,
        )
    }
    train_split = None
    if baselines or folds:
        if "train" in splits:
            train_split = splits["train"]
        elif baseline_train is not None:
            train_split = load_labeled_splits(baseline_train, tax).get("train")
    if baselines:
        say("evaluate: scoring the baselines (TF-IDF + logistic regression, keyword rules)")
        if train_split is not None:
            tfidf = TfidfLogReg(tax.label_names, seed=seed).fit(train_split, tax)
            results["tfidf_logreg"] = evaluate_predictions(
                Predictions("tfidf_logreg", tfidf.predict_proba(examples.texts)),
                examples,
                tax,
                n_boot=n_boot,
                seed=seed,
            )
        else:
            log.warning("no train split to fit the TF-IDF baseline on; skipped")
        kw = KeywordMatcher.from_file(tax)
        results["keyword_rules"] = evaluate_predictions(
            Predictions("keyword_rules", kw.predict_proba(examples.texts)), examples, tax, n_boot=n_boot, seed=seed
        )
    report: dict[str, Any] = {
        "model": {
            "path": str(getattr(model, "name", None) or model or "default (shipped)"),
            "encoder": cfg.encoder,
            "mode": cfg.mode,
            "ensemble_size": cfg.ensemble_size,
            "taxonomy": f"{cfg.taxonomy_name} {cfg.taxonomy_version}",
            "seed": cfg.seed,
            "threshold": cfg.threshold,
            "margin": cfg.margin,
            "training_metrics": cfg.metrics,
            "backend": f"{clf.backend}{' int8' if clf.backend != 'torch' and clf.quantize else ''}",
            "predict_seconds": round(predict_s, 3),
        },
        "data": {"source": origin, "split": split, "n": len(examples)},
        "types": {s: tax.type_of(s) for s in tax.label_names},
        "results": results,
    }
    if folds:
        if "train" not in splits or "validation" not in splits:
            raise ValueError(f"--folds needs data with train and validation splits; {origin} has {list(splits)}")
        fold_args = _training_args_of(clf)
        if fold_heads is not None:
            fold_args = dataclasses.replace(fold_args, ensemble=fold_heads)
        report["cv"] = run_cross_validation(
            LabeledExamples.concat([splits["train"], splits["validation"]], "train+validation"),
            tax,
            fold_args,
            folds,
            seed=seed,
            baselines=baselines,
            progress=progress,
        )
    return report


def run_cross_validation(
    examples: LabeledExamples,
    taxonomy: Taxonomy,
    args: TrainingArguments,
    k: int,
    *,
    seed: int = 0,
    baselines: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """K-fold CV of the classifier (retrained per fold with ``args``) and of the TF-IDF baseline.

    ``progress``: a line on stderr per fold (its accuracy, time, the time left) and, while a fold
    trains, one at least every 10 s (head, epoch, validation accuracy, time left for the head).
    """
    from nli_taxonomy.progress import fmt_seconds
    from nli_taxonomy.training import EpochPrinter

    say = _say if progress else (lambda text: None)
    if args.mode == "finetune":
        log.warning("k-fold CV of a fine-tuned model retrains the encoder %d times; this takes a while", k)
    cache = (
        EmbeddingCache(args.encoder, args.max_length, pool_layers=args.pool_layers, progress=progress)
        if args.mode == "frozen"
        else None
    )
    quiet = dataclasses.replace(args, seed=seed)
    fold_no = [0]

    def fit_mlp(tr: LabeledExamples, va: LabeledExamples, te: LabeledExamples) -> Predictions:
        fold_no[0] += 1
        say(f"cv {MODEL_NAME} fold {fold_no[0]}/{k}: training on {len(tr)} utterances ({quiet.ensemble} head(s))")
        # an epoch line at a head's first epoch and when 10 s passed since the last one
        printer = EpochPrinter(
            quiet.epochs,
            quiet.patience,
            quiet.epochs + 1,
            quiet.ensemble,
            prefix=f"cv {MODEL_NAME} fold {fold_no[0]}/{k}  ",
            line_on_best=False,
        )
        on_epoch = printer if progress else (lambda e: None)
        clf, _ = train_classifier(tr, va, taxonomy, quiet, embeddings=cache, on_epoch=on_epoch, progress=False)
        s = clf.scores_from_embeddings(cache(te.texts)) if cache is not None else clf.predict_scores(te.texts)
        return Predictions(MODEL_NAME, s.probs, s.multi)

    def fit_tfidf(tr: LabeledExamples, va: LabeledExamples, te: LabeledExamples) -> Predictions:
        return Predictions(
            "tfidf_logreg", TfidfLogReg(taxonomy.label_names, seed=seed).fit(tr, taxonomy).predict_proba(te.texts)
        )

    def on_fold(name: str):
        spent: list[float] = []

        def report(row: dict[str, Any], seconds: float) -> None:
            spent.append(seconds)
            left = (k - len(spent)) * sum(spent) / len(spent)
            say(
                f"cv {name} fold {len(spent)}/{k}: accuracy {row['accuracy']:.4f}, {fmt_seconds(seconds)}"
                + (f"; eta {fmt_seconds(left)}" if len(spent) < k else "")
            )

        return report

    models = {MODEL_NAME: cross_validate(examples, taxonomy, fit_mlp, k, seed, on_fold=on_fold(MODEL_NAME))}
    if baselines:
        models["tfidf_logreg"] = cross_validate(examples, taxonomy, fit_tfidf, k, seed, on_fold=on_fold("tfidf_logreg"))
    return {"k": k, "n": len(examples), "heads": args.ensemble, "models": models}
