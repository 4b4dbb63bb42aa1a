"""Metrics of an instruction classifier, the way Rasa's ``rasa test nlu`` reports them, and more.

Accuracy, macro-F1, per-subtype precision / recall / F1 / support, the confusion matrix, accuracy at
the type level and at the command level (is the predicted implementation the gold one? "mistake" and
"terrible" both mean r_h = -30), bootstrap 95% intervals, expected calibration error, the
coverage / accuracy curve of abstention, multi-label scores, and k-fold cross-validation.
Everything returns JSON-ready dicts; :mod:`nli_taxonomy.report` renders them.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np

from nli_taxonomy.data import LabeledExamples
from nli_taxonomy.instruction import ActionOverride, VoiceReward, command_for
from nli_taxonomy.taxonomy import Taxonomy

THRESHOLD_GRID = tuple(round(x, 2) for x in np.arange(0.0, 0.96, 0.05))
MARGIN_GRID = (0.0, 0.05, 0.1, 0.2)


# --- abstention ----------------------------------------------------------------------------------
def top2(probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Top-1 probability and top-1 minus top-2 margin per row."""
    s = np.sort(probs, axis=1)
    return s[:, -1], s[:, -1] - (s[:, -2] if probs.shape[1] > 1 else 0.0)


def acted_mask(probs: np.ndarray, threshold: float, margin: float) -> np.ndarray:
    """True where the plug-in acts (does not abstain)."""
    conf, gap = top2(probs)
    return (conf >= threshold) & (gap >= margin)


def choose_thresholds(probs: np.ndarray, y: np.ndarray, min_coverage: float = 0.95) -> tuple[float, float]:
    """The (threshold, margin) with the best selective accuracy that still covers ``min_coverage``.

    Ties go to the higher coverage, then to the lower threshold (act more when it costs nothing).
    """
    pred = probs.argmax(1)
    best = (-1.0, -1.0, 0.0, 0.0)
    for m in MARGIN_GRID:
        for t in THRESHOLD_GRID:
            act = acted_mask(probs, t, m)
            cov = float(act.mean()) if len(act) else 0.0
            if cov < min_coverage or not act.any():
                continue
            acc = float((pred[act] == y[act]).mean())
            key = (acc, cov, -t, -m)
            if key > (best[0], best[1], -best[2], -best[3]):
                best = (acc, cov, t, m)
    return float(best[2]), float(best[3])


# --- commands and types ----------------------------------------------------------------------------
def command_key(taxonomy: Taxonomy, subtype_id: str) -> tuple:
    """What the agent is told: equal keys mean the same implementation (e.g. mistake == terrible)."""
    c = command_for(taxonomy, subtype_id)
    if isinstance(c, ActionOverride):
        return ("action", c.steer, c.throttle_delta, c.brake, c.duration_s)
    if isinstance(c, VoiceReward):
        return ("reward", c.reward)
    return ("noop",)


# --- core metrics ---------------------------------------------------------------------------------
def per_class_prf(y: np.ndarray, pred: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    cm = confusion(y, pred, n)
    tp = np.diag(cm).astype(float)
    support = cm.sum(1).astype(float)
    predicted = cm.sum(0).astype(float)
    p = np.divide(tp, predicted, out=np.zeros(n), where=predicted > 0)
    r = np.divide(tp, support, out=np.zeros(n), where=support > 0)
    f = np.divide(2 * p * r, p + r, out=np.zeros(n), where=(p + r) > 0)
    return p, r, f, support


def confusion(y: np.ndarray, pred: np.ndarray, n: int) -> np.ndarray:
    cm = np.zeros((n, n), dtype=np.int64)
    np.add.at(cm, (y, pred), 1)
    return cm


def macro_f1(y: np.ndarray, pred: np.ndarray, n: int) -> float:
    """Macro-F1 over the labels present in the gold data (absent labels would count as 0)."""
    _, _, f, support = per_class_prf(y, pred, n)
    present = support > 0
    return float(f[present].mean()) if present.any() else 0.0


def expected_calibration_error(conf: np.ndarray, correct: np.ndarray, n_bins: int = 10) -> tuple[float, list[dict]]:
    """ECE with equal-width confidence bins, and the per-bin table for the reliability plot."""
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    ece, bins = 0.0, []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inb = (conf > lo) & (conf <= hi) if lo > 0 else (conf >= lo) & (conf <= hi)
        if inb.any():
            acc, c = float(correct[inb].mean()), float(conf[inb].mean())
            ece += inb.mean() * abs(acc - c)
            bins.append({"lo": float(lo), "hi": float(hi), "count": int(inb.sum()), "accuracy": acc, "confidence": c})
        else:
            bins.append({"lo": float(lo), "hi": float(hi), "count": 0, "accuracy": None, "confidence": None})
    return float(ece), bins


def coverage_curve(probs: np.ndarray, y: np.ndarray, thresholds: Sequence[float] | None = None) -> list[dict]:
    """Coverage and accuracy-on-covered as the confidence threshold rises (margin 0)."""
    if thresholds is None:  # an MLP is often very confident: resolve the top end too
        thresholds = [round(x, 2) for x in np.arange(0.0, 1.0, 0.05)] + [0.97, 0.99, 0.999]
    conf = probs.max(1)
    pred = probs.argmax(1)
    rows = []
    for t in thresholds:
        act = conf >= t
        rows.append(
            {
                "threshold": float(t),
                "coverage": float(act.mean()),
                "accuracy": float((pred[act] == y[act]).mean()) if act.any() else None,
            }
        )
    return rows


def bootstrap_ci(
    stat: Callable[[np.ndarray], float], n: int, n_boot: int = 1000, seed: int = 0, alpha: float = 0.05
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``stat(indices)`` over ``n`` items."""
    rng = np.random.default_rng(seed)
    vals = np.array([stat(rng.integers(0, n, n)) for _ in range(n_boot)])
    return float(np.quantile(vals, alpha / 2)), float(np.quantile(vals, 1 - alpha / 2))


# --- one evaluation --------------------------------------------------------------------------------
@dataclass
class Predictions:
    """A model's outputs on labelled examples. ``multi`` is ``None`` for single-label baselines."""

    name: str
    probs: np.ndarray
    multi: np.ndarray | None = None


def evaluate_predictions(
    pred: Predictions,
    examples: LabeledExamples,
    taxonomy: Taxonomy,
    *,
    threshold: float = 0.0,
    margin: float = 0.0,
    multilabel_threshold: float = 0.5,
    n_boot: int = 1000,
    seed: int = 0,
    max_errors: int = 200,
) -> dict[str, Any]:
    """All metrics of one model on one split, as a JSON-ready dict."""
    names = taxonomy.label_names
    n = len(names)
    y = examples.label_indices(taxonomy)
    probs = pred.probs
    yhat = probs.argmax(1)
    conf, gap = top2(probs)
    correct = yhat == y
    p, r, f, support = per_class_prf(y, yhat, n)
    types = np.array([taxonomy.type_of(s) for s in names])
    keys = [command_key(taxonomy, s) for s in names]
    key_id = {k: i for i, k in enumerate(dict.fromkeys(keys))}
    cmd = np.array([key_id[k] for k in keys])
    type_ok = types[y] == types[yhat]
    cmd_ok = cmd[y] == cmd[yhat]

    def ci(fn: Callable[[np.ndarray], float]) -> list[float]:
        return list(bootstrap_ci(fn, len(y), n_boot, seed)) if len(y) else [0.0, 0.0]

    ece, bins = expected_calibration_error(conf, correct)
    act = acted_mask(probs, threshold, margin)
    out: dict[str, Any] = {
        "model": pred.name,
        "n": int(len(y)),
        "accuracy": float(correct.mean()),
        "accuracy_ci95": ci(lambda i: float(correct[i].mean())),
        "macro_f1": macro_f1(y, yhat, n),
        "macro_f1_ci95": ci(lambda i: macro_f1(y[i], yhat[i], n)),
        "type_accuracy": float(type_ok.mean()),
        "type_accuracy_ci95": ci(lambda i: float(type_ok[i].mean())),
        "command_accuracy": float(cmd_ok.mean()),
        "command_accuracy_ci95": ci(lambda i: float(cmd_ok[i].mean())),
        "per_subtype": {
            names[i]: {"precision": float(p[i]), "recall": float(r[i]), "f1": float(f[i]), "support": int(support[i])}
            for i in range(n)
        },
        "confusion_matrix": confusion(y, yhat, n).tolist(),
        "labels": names,
        "ece": ece,
        "reliability": bins,
        "coverage_curve": coverage_curve(probs, y),
        "abstention": {
            "threshold": float(threshold),
            "margin": float(margin),
            "coverage": float(act.mean()) if len(act) else 0.0,
            "selective_accuracy": float(correct[act].mean()) if act.any() else None,
            "selective_command_accuracy": float(cmd_ok[act].mean()) if act.any() else None,
        },
        "confidence_correct": conf[correct].round(4).tolist(),
        "confidence_wrong": conf[~correct].round(4).tolist(),
    }
    errors = []
    for i in np.where(~correct)[0][:max_errors]:
        errors.append(
            {
                "id": examples.ids[i],
                "text": examples.texts[i],
                "gold": names[y[i]],
                "predicted": names[yhat[i]],
                "confidence": round(float(conf[i]), 4),
                "same_command": bool(cmd_ok[i]),
                "abstained": bool(not act[i]),
            }
        )
    out["misclassified"] = errors
    if pred.multi is not None:
        gold_m = examples.multi_hot(taxonomy) > 0.5
        pm = pred.multi >= multilabel_threshold
        tp = float((gold_m & pm).sum())
        prec = tp / max(pm.sum(), 1)
        rec = tp / max(gold_m.sum(), 1)
        out["multilabel"] = {
            "threshold": multilabel_threshold,
            "micro_precision": prec,
            "micro_recall": rec,
            "micro_f1": 2 * prec * rec / (prec + rec) if prec + rec else 0.0,
            "exact_match": float((gold_m == pm).all(1).mean()),
            "n_multi_label_gold": int((gold_m.sum(1) > 1).sum()),
        }
    return out


# --- k-fold cross-validation ---------------------------------------------------------------------
def stratified_folds(y: np.ndarray, k: int, seed: int) -> list[np.ndarray]:
    """Test-index arrays of ``k`` folds, stratified by label (round-robin within each shuffled label)."""
    if k < 2:
        raise ValueError(f"--folds must be >= 2, got {k}")
    if k > len(y):
        raise ValueError(f"--folds {k} is more than the {len(y)} examples")
    rng = np.random.default_rng(seed)
    folds: list[list[int]] = [[] for _ in range(k)]
    offset = 0
    for lab in np.unique(y):
        idx = rng.permutation(np.where(y == lab)[0])
        for j, i in enumerate(idx):
            folds[(j + offset) % k].append(int(i))
        offset += len(idx)
    return [np.array(sorted(f)) for f in folds]


def cross_validate(
    examples: LabeledExamples,
    taxonomy: Taxonomy,
    fit_predict: Callable[[LabeledExamples, LabeledExamples, LabeledExamples], Predictions],
    k: int = 5,
    seed: int = 0,
    val_share: float = 0.1,
    on_fold: Callable[[dict[str, Any], float], None] | None = None,
) -> dict[str, Any]:
    """K-fold CV: each fold is scored by a model fit on the other folds (``fit_predict(train, val, test)``).

    A stratified ``val_share`` of the training folds is held out for early stopping. ``on_fold`` is
    called with each fold's row and the seconds it took, as it finishes.
    """
    y = examples.label_indices(taxonomy)
    folds = stratified_folds(y, k, seed)
    rows = []
    for f, test_idx in enumerate(folds):
        rest = np.setdiff1d(np.arange(len(y)), test_idx)
        n_val_folds = max(2, round(1 / val_share))
        inner = stratified_folds(y[rest], min(n_val_folds, len(rest)), seed + f + 1)
        val_idx = rest[inner[0]]
        tr_idx = np.setdiff1d(rest, val_idx)
        test = examples.subset(test_idx)
        t_fold = time.perf_counter()
        pred = fit_predict(examples.subset(tr_idx), examples.subset(val_idx), test)
        yt = test.label_indices(taxonomy)
        yhat = pred.probs.argmax(1)
        n = len(taxonomy.label_names)
        keys = [command_key(taxonomy, s) for s in taxonomy.label_names]
        rows.append(
            {
                "fold": f,
                "n_test": int(len(test_idx)),
                "accuracy": float((yhat == yt).mean()),
                "macro_f1": macro_f1(yt, yhat, n),
                "command_accuracy": float(np.mean([keys[a] == keys[b] for a, b in zip(yt, yhat)])),
            }
        )
        if on_fold is not None:
            on_fold(rows[-1], time.perf_counter() - t_fold)
    summary = {
        m: {"mean": float(np.mean([r[m] for r in rows])), "std": float(np.std([r[m] for r in rows]))}
        for m in ("accuracy", "macro_f1", "command_accuracy")
    }
    return {"k": k, "folds": rows, "summary": summary, "n": int(len(y))}


def as_dict(obj: Any) -> Any:
    return dataclasses.asdict(obj) if dataclasses.is_dataclass(obj) else obj
