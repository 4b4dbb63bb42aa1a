"""Render an evaluation as ``REPORT.md`` + ``report.json`` + PNG plots (matplotlib, Agg backend).

The input is the dict built by ``nli evaluate`` (:func:`nli_taxonomy.classifier_cli.evaluate`):
``{"model": {...}, "data": {...}, "results": {name: evaluate_predictions(...)}, "cv": {...}}``;
the first entry of ``results`` is the model under test, the others are baselines.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from nli_taxonomy.atomic import atomic_path, atomic_write_text


def _save(fig, path: Path) -> None:
    """Lay out, write atomically (a reader never sees half a PNG), and free the figure."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_confusion(res: dict[str, Any], path: Path) -> None:
    import numpy as np

    plt = _plt()
    cm = np.array(res["confusion_matrix"])
    names = res["labels"]
    norm = cm / np.maximum(cm.sum(1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(8.5, 7.5))
    im = ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    for i in range(len(names)):
        for j in range(len(names)):
            if cm[i, j]:
                ax.text(
                    j,
                    i,
                    str(cm[i, j]),
                    ha="center",
                    va="center",
                    fontsize=7,
                    color="white" if norm[i, j] > 0.5 else "black",
                )
    ax.set_xlabel("predicted")
    ax.set_ylabel("gold")
    ax.set_title(f"Confusion matrix ({res['model']}, n={res['n']}; colour = row share)")
    fig.colorbar(im, ax=ax, fraction=0.046)
    _save(fig, path)


def plot_confidence(res: dict[str, Any], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    bins = [i / 20 for i in range(21)]
    ax.hist(
        res["confidence_correct"],
        bins=bins,
        alpha=0.7,
        label=f"right ({len(res['confidence_correct'])})",
        color="tab:green",
    )
    ax.hist(
        res["confidence_wrong"], bins=bins, alpha=0.8, label=f"wrong ({len(res['confidence_wrong'])})", color="tab:red"
    )
    thr = res["abstention"]["threshold"]
    if thr > 0:
        ax.axvline(thr, color="k", ls="--", lw=1, label=f"abstention threshold {thr:.2f}")
    ax.set_xlabel("confidence (top softmax probability)")
    ax.set_ylabel("utterances")
    ax.set_yscale("log")
    ax.set_title("Confidence: right vs wrong")
    ax.legend()
    _save(fig, path)


def plot_reliability(res: dict[str, Any], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5, 5))
    b = [x for x in res["reliability"] if x["count"]]
    ax.plot([0, 1], [0, 1], "k--", lw=1, label="perfect calibration")
    ax.bar([x["confidence"] for x in b], [x["accuracy"] for x in b], width=0.08, alpha=0.7, label="accuracy per bin")
    for x in b:
        ax.text(x["confidence"], min(x["accuracy"] + 0.02, 1.0), str(x["count"]), ha="center", fontsize=7)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("mean confidence in bin")
    ax.set_ylabel("accuracy in bin")
    ax.set_title(f"Reliability (ECE = {res['ece']:.3f})")
    ax.legend(loc="upper left")
    _save(fig, path)


def plot_coverage(results: dict[str, dict[str, Any]], path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for name, res in results.items():
        rows = [r for r in res["coverage_curve"] if r["accuracy"] is not None]
        if len({r["coverage"] for r in rows}) <= 1:  # rule-based: one point, no curve
            continue
        ax.plot([r["coverage"] for r in rows], [r["accuracy"] for r in rows], marker=".", label=name)
    first = next(iter(results.values()))
    ab = first["abstention"]
    if ab["selective_accuracy"] is not None:
        ax.scatter(
            [ab["coverage"]],
            [ab["selective_accuracy"]],
            color="k",
            zorder=5,
            label=f"chosen (t={ab['threshold']:.2f}, m={ab['margin']:.2f})",
        )
    ax.set_xlabel("coverage (share of utterances acted on)")
    ax.set_ylabel("accuracy on covered")
    ax.set_title("Abstention: coverage vs accuracy over confidence thresholds")
    ax.invert_xaxis()
    ax.grid(alpha=0.3)
    ax.legend()
    _save(fig, path)


def plot_per_subtype(results: dict[str, dict[str, Any]], path: Path) -> None:
    import numpy as np

    plt = _plt()
    first = next(iter(results.values()))
    names = first["labels"]
    fig, ax = plt.subplots(figsize=(9, 4))
    w = 0.8 / len(results)
    for k, (name, res) in enumerate(results.items()):
        ax.bar(np.arange(len(names)) + k * w, [res["per_subtype"][n]["f1"] for n in names], width=w, label=name)
    ax.set_xticks(np.arange(len(names)) + 0.4 - w / 2, names, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("F1")
    ax.set_ylim(0, 1.05)
    ax.set_title("Per-subtype F1")
    ax.legend(fontsize=8)
    _save(fig, path)


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def _ci(res: dict[str, Any], key: str) -> str:
    lo, hi = res[f"{key}_ci95"]
    return f"{_pct(res[key])} [{_pct(lo)}, {_pct(hi)}]"


def render_markdown(report: dict[str, Any]) -> str:
    results: dict[str, dict[str, Any]] = report["results"]
    name, main = next(iter(results.items()))
    m, d = report.get("model", {}), report.get("data", {})
    L = [f"# Instruction classifier report: `{name}`", ""]
    L.append(
        f"- model: `{m.get('path', '?')}` (encoder `{m.get('encoder', '?')}`, mode `{m.get('mode', '?')}`, "
        + (f"{m['ensemble_size']} MLP heads averaged, " if m.get("ensemble_size", 1) > 1 else "")
        + f"taxonomy {m.get('taxonomy', '?')}, seed {m.get('seed', '?')})"
    )
    L.append(f"- data: `{d.get('source', '?')}`, split `{d.get('split', '?')}`, {main['n']} utterances")
    if m.get("backend"):
        L.append(f"- inference backend: {m['backend']}")
    if report.get("command"):
        L.append(f"- command: `{report['command']}`")
    L += [
        "",
        "## Summary (95% bootstrap intervals)",
        "",
        "| model | accuracy | macro-F1 | type accuracy | command accuracy | ECE |",
        "|---|---|---|---|---|---|",
    ]
    for n, r in results.items():
        L.append(
            f"| {n} | {_ci(r, 'accuracy')} | {_ci(r, 'macro_f1')} | {_ci(r, 'type_accuracy')} | "
            f"{_ci(r, 'command_accuracy')} | {r['ece']:.3f} |"
        )
    L += [
        "",
        "Command accuracy counts a prediction right when its implementation equals the gold one "
        "(e.g. `mistake` and `terrible` are both r_h = -30; `causal`, `describe` and `none` are all no-op).",
        "",
    ]
    ab = main["abstention"]
    L += [
        "## Abstention",
        "",
        f"Threshold {ab['threshold']:.2f}, margin {ab['margin']:.2f} (chosen on the validation split): the plug-in acts on "
        f"{_pct(ab['coverage'])} of utterances with accuracy {_pct(ab['selective_accuracy'])} "
        f"(command accuracy {_pct(ab['selective_command_accuracy'])}); the rest become no-ops.",
        "",
        "![coverage](coverage_accuracy.png)",
        "",
        "| threshold | coverage | accuracy on covered |",
        "|---|---|---|",
    ]
    for r in [r for r in main["coverage_curve"] if round(r["threshold"] * 100) % 10 == 0 or r["threshold"] > 0.95]:
        L.append(f"| {r['threshold']:.2f} | {_pct(r['coverage'])} | {_pct(r['accuracy'])} |")
    L += [
        "",
        "## Calibration",
        "",
        f"Expected calibration error (10 bins): **{main['ece']:.3f}**.",
        "",
        "![reliability](reliability.png) ![confidence](confidence_hist.png)",
        "",
    ]
    if "multilabel" in main:
        ml = main["multilabel"]
        L += [
            "## Multi-label head (every label, e.g. Stop + Causal)",
            "",
            f"micro-P {_pct(ml['micro_precision'])}, micro-R {_pct(ml['micro_recall'])}, micro-F1 "
            f"{_pct(ml['micro_f1'])}, exact label-set match {_pct(ml['exact_match'])} "
            f"({ml['n_multi_label_gold']} gold utterances carry more than one label; threshold {ml['threshold']}).",
            "",
        ]
    L += [
        "## Per subtype",
        "",
        "![per-subtype F1](per_subtype_f1.png)",
        "",
        "| subtype | type | precision | recall | F1 | support |",
        "|---|---|---|---|---|---|",
    ]
    types = report.get("types", {})
    for s, v in main["per_subtype"].items():
        L.append(
            f"| {s} | {types.get(s, '')} | {v['precision']:.3f} | {v['recall']:.3f} | {v['f1']:.3f} | {v['support']} |"
        )
    L += ["", "## Confusion matrix", "", "![confusion](confusion_matrix.png)", ""]
    cv = report.get("cv")
    if cv:
        heads, own = cv.get("heads", 1), report.get("model", {}).get("ensemble_size", 1)
        L += [
            f"## {cv['k']}-fold cross-validation (train + validation, {cv['n']} utterances; retrained per fold)",
            "",
            f"Each fold model averages {heads} MLP head{'s' if heads != 1 else ''}"
            + (f"; the model scored above has {own}." if own != heads else "."),
            "",
            "| model | accuracy | macro-F1 | command accuracy |",
            "|---|---|---|---|",
        ]
        for n, c in cv["models"].items():
            s = c["summary"]
            L.append(
                f"| {n} | {_pct(s['accuracy']['mean'])} ± {_pct(s['accuracy']['std'])} | "
                f"{_pct(s['macro_f1']['mean'])} ± {_pct(s['macro_f1']['std'])} | "
                f"{_pct(s['command_accuracy']['mean'])} ± {_pct(s['command_accuracy']['std'])} |"
            )
        L.append("")
    errs = main["misclassified"]
    L += [
        f"## Misclassified examples ({len(main['confidence_wrong'])})",
        "",
        "| text | gold | predicted | confidence | same command | abstained |",
        "|---|---|---|---|---|---|",
    ]
    for e in errs[:60]:
        t = e["text"].replace("|", "\\|").replace("\n", " ")
        L.append(
            f"| {t} | {e['gold']} | {e['predicted']} | {e['confidence']:.2f} | {'yes' if e['same_command'] else 'no'} | "
            f"{'yes' if e['abstained'] else 'no'} |"
        )
    if len(errs) > 60:
        L.append(f"| ... {len(errs) - 60} more in report.json | | | | | |")
    L.append("")
    return "\n".join(L)


def write_report(report: dict[str, Any], out_dir: str | Path) -> Path:
    """Write ``REPORT.md``, ``report.json`` and the plots into ``out_dir``; returns the Markdown path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = report["results"]
    main = next(iter(results.values()))
    plot_confusion(main, out / "confusion_matrix.png")
    plot_confidence(main, out / "confidence_hist.png")
    plot_reliability(main, out / "reliability.png")
    plot_coverage(results, out / "coverage_accuracy.png")
    plot_per_subtype(results, out / "per_subtype_f1.png")
    atomic_write_text(out / "report.json", json.dumps(report, indent=1) + "\n")
    md = out / "REPORT.md"
    atomic_write_text(md, render_markdown(report))
    return md
