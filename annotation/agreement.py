"""Inter-annotator agreement: Cohen's kappa per pair, Fleiss' kappa and Krippendorff's alpha overall,
per-subtype agreement, the disagreement list, and model-vs-human agreement from recorded suggestions.

Agreement on the *primary* label (``Taxonomy.primary_label``: what the plug-in acts on) is the
headline, as in single-label annotation studies; per-subtype agreement treats each subtype as a
yes/no decision, which covers the multi-label part (an action plus Causal).
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Hashable, Sequence

from nli_taxonomy.atomic import atomic_path, atomic_write_json, atomic_write_text
from nli_taxonomy.config_base import ConfigBase
from nli_taxonomy.taxonomy import Taxonomy

from annotation.dataset import UtteranceSet
from annotation.gold import disagreements, gold_labels, labeled_only, valid_adjudications
from annotation.store import AnnotationStore

# --- coefficients --------------------------------------------------------------------------------


def cohen_kappa(a: Sequence[Hashable], b: Sequence[Hashable]) -> float | None:
    """Cohen's kappa of two raters over the same items; ``None`` when undefined (chance agreement 1).

    >>> round(cohen_kappa(["x", "x", "y", "y"], ["x", "y", "y", "y"]), 3)
    0.5
    """
    if len(a) != len(b):
        raise ValueError(f"raters must label the same items: {len(a)} vs {len(b)} labels")
    n = len(a)
    if n == 0:
        return None
    po = sum(x == y for x, y in zip(a, b)) / n
    ca, cb = Counter(a), Counter(b)
    pe = sum(ca[k] * cb[k] for k in ca) / (n * n)
    if math.isclose(pe, 1.0):
        return None
    return (po - pe) / (1 - pe)


def fleiss_kappa(counts: Sequence[Sequence[int]]) -> float | None:
    """Fleiss' kappa from an items x categories table of rating counts.

    Items may have different numbers of raters (each needs >= 2): P_i uses the item's own n_i
    (the usual generalisation); with equal n_i this is exactly Fleiss (1971).
    """
    rows = [list(r) for r in counts if sum(r) >= 2]
    if not rows:
        return None
    total = sum(sum(r) for r in rows)
    k = len(rows[0])
    p_j = [sum(r[j] for r in rows) / total for j in range(k)]
    p_i = [(sum(c * c for c in r) - sum(r)) / (sum(r) * (sum(r) - 1)) for r in rows]
    p_bar = sum(p_i) / len(rows)
    pe = sum(p * p for p in p_j)
    if math.isclose(pe, 1.0):
        return None
    return (p_bar - pe) / (1 - pe)


def krippendorff_alpha_nominal(units: Sequence[Sequence[Hashable]]) -> float | None:
    """Krippendorff's alpha (nominal) over units, each the list of values its coders gave.

    Missing ratings are simply absent; units with fewer than two values are not pairable and
    are ignored (Krippendorff 2011, "Computing Krippendorff's Alpha-Reliability").
    """
    pairable = [list(u) for u in units if len(u) >= 2]
    if not pairable:
        return None
    o: Counter = Counter()  # coincidence matrix
    for u in pairable:
        m = len(u)
        for i, j in itertools.permutations(range(m), 2):
            o[(u[i], u[j])] += 1.0 / (m - 1)
    n_c: Counter = Counter()
    for (c, _), v in o.items():
        n_c[c] += v
    n = sum(n_c.values())
    d_o = sum(v for (c, k), v in o.items() if c != k)
    d_e = n * n - sum(v * v for v in n_c.values())  # sum over c != k of n_c * n_k
    if math.isclose(d_e, 0.0):
        return None
    return 1.0 - (n - 1) * d_o / d_e


# --- the report ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class AgreementOptions(ConfigBase):
    """What the agreement report covers."""

    max_disagreements: int = 200
    """How many disagreeing items to list in the Markdown (the JSON always has all)."""


def _round(x: float | None, nd: int = 4) -> float | None:
    return None if x is None else round(x, nd)


def agreement_report(
    store: AnnotationStore,
    taxonomy: Taxonomy,
    utterances: UtteranceSet | None = None,
    options: AgreementOptions | None = None,
) -> dict[str, Any]:
    """Compute every agreement figure from the store's current labels (a JSON-ready dict)."""
    options = options or AgreementOptions()
    current = store.current()
    labeled = {i: labeled_only(per) for i, per in current.items()}
    labeled = {i: per for i, per in labeled.items() if per}
    annotators = sorted({a for per in labeled.values() for a in per})
    primary = {i: {a: taxonomy.primary_label(lab.labels) for a, lab in per.items()} for i, per in labeled.items()}
    multi = [i for i, per in labeled.items() if len(per) >= 2]

    pairs = []
    for a, b in itertools.combinations(annotators, 2):
        common = [i for i in primary if a in primary[i] and b in primary[i]]
        xa = [primary[i][a] for i in common]
        xb = [primary[i][b] for i in common]
        exact = [frozenset(labeled[i][a].labels) == frozenset(labeled[i][b].labels) for i in common]
        pairs.append(
            {
                "annotators": [a, b],
                "n_items": len(common),
                "cohen_kappa": _round(cohen_kappa(xa, xb)),
                "percent_agreement": _round(sum(x == y for x, y in zip(xa, xb)) / len(common)) if common else None,
                "exact_set_agreement": _round(sum(exact) / len(common)) if common else None,
            }
        )

    names = taxonomy.label_names
    counts = [[sum(1 for v in primary[i].values() if v == c) for c in names] for i in multi]
    overall = {
        "n_items_multi_annotated": len(multi),
        "fleiss_kappa": _round(fleiss_kappa(counts)),
        "krippendorff_alpha": _round(krippendorff_alpha_nominal([list(primary[i].values()) for i in multi])),
        "percent_agreement": _round(
            sum(len(set(primary[i].values())) == 1 for i in multi) / len(multi) if multi else None
        ),
    }

    per_subtype = []
    for s in names:
        units = [[s in lab.labels for lab in labeled[i].values()] for i in multi]
        used = [u for u in units if any(u)]
        # positive specific agreement: of the pairs where at least one said "s", how many both did
        both = either = 0
        for u in units:
            for x, y in itertools.combinations(u, 2):
                if x or y:
                    either += 1
                    both += x and y
        per_subtype.append(
            {
                "subtype": s,
                "type": taxonomy.type_of(s),
                "n_items_used": len(used),
                "krippendorff_alpha": _round(krippendorff_alpha_nominal(units)),
                "positive_agreement": _round(both / either) if either else None,
            }
        )

    # model vs people: the suggestion recorded beside each human label (what the annotator saw)
    model_rows = []
    by_annotator: dict[str, tuple[list[str], list[str]]] = {}
    for i, per in labeled.items():
        for a, lab in per.items():
            if lab.suggestion:
                try:
                    sug = taxonomy.primary_label(list(lab.suggestion))
                except (KeyError, ValueError):
                    continue
                h, m = by_annotator.setdefault(a, ([], []))
                h.append(primary[i][a])
                m.append(sug)
    for a, (h, m) in sorted(by_annotator.items()):
        model_rows.append(
            {
                "annotator": a,
                "n_items": len(h),
                "accuracy": _round(sum(x == y for x, y in zip(h, m)) / len(h)),
                "cohen_kappa": _round(cohen_kappa(h, m)),
            }
        )
    gold = gold_labels(store)
    gh, gm = [], []
    for i, g in gold.items():
        sugs = [lab.suggestion for lab in labeled.get(i, {}).values() if lab.suggestion]
        if sugs:
            try:
                gm.append(taxonomy.primary_label(list(sugs[-1])))
            except (KeyError, ValueError):
                continue
            gh.append(taxonomy.primary_label(list(g.labels)))
    model_vs_gold = {
        "n_items": len(gh),
        "accuracy": _round(sum(x == y for x, y in zip(gh, gm)) / len(gh)) if gh else None,
        "cohen_kappa": _round(cohen_kappa(gh, gm)),
    }

    adjudicated = valid_adjudications(store)  # only adjudications that follow the rules count as gold
    dis = []
    for i in disagreements(current):
        text = ""
        if utterances is not None and i in utterances:
            text = utterances.get(i).text
        sugs = [lab.suggestion for lab in labeled[i].values() if lab.suggestion]
        dis.append(
            {
                "item_id": i,
                "text": text,
                "labels": {a: list(lab.labels) for a, lab in sorted(labeled[i].items())},
                "suggestion": list(sugs[-1]) if sugs else None,
                "gold": list(adjudicated[i][0]) if i in adjudicated else None,
            }
        )
    if utterances is not None:
        dis.sort(key=lambda d: utterances.position(d["item_id"]) if d["item_id"] in utterances else 1 << 30)

    per_annotator = Counter(a for per in labeled.values() for a in per)
    return {
        "taxonomy": {"name": taxonomy.name, "version": taxonomy.version},
        "dataset": str(utterances.source) if utterances is not None else None,
        "n_items_total": len(utterances) if utterances is not None else None,
        "n_items_labeled": len(labeled),
        "annotators": [{"annotator": a, "n_labeled": per_annotator[a]} for a in annotators],
        "pairwise": pairs,
        "overall": overall,
        "per_subtype": per_subtype,
        "model_vs_human": model_rows,
        "model_vs_gold": model_vs_gold,
        "n_gold": len(gold),
        "n_disagreements": len(dis),
        "n_disagreements_adjudicated": sum(d["gold"] is not None for d in dis),
        "disagreements": dis,
        "options": {"max_disagreements": options.max_disagreements},
    }


def _fmt(x: Any) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        return f"{x:.3f}"
    return str(x)


def report_markdown(rep: dict[str, Any]) -> str:
    lines = ["# Annotation agreement", ""]
    if rep["dataset"]:
        lines.append(
            f"Dataset: `{rep['dataset']}` ({rep['n_items_total']} utterances, {rep['n_items_labeled']} labeled by someone)."
        )
    lines.append(f"Taxonomy: {rep['taxonomy']['name']} {rep['taxonomy']['version']}. Gold labels: {rep['n_gold']}.")
    lines += ["", "## Annotators", "", "| annotator | items labeled |", "|---|---:|"]
    lines += [f"| {a['annotator']} | {a['n_labeled']} |" for a in rep["annotators"]]
    o = rep["overall"]
    lines += [
        "",
        "## Overall (primary label)",
        "",
        f"- items labeled by 2+ annotators: {o['n_items_multi_annotated']}",
        f"- Fleiss' kappa: {_fmt(o['fleiss_kappa'])}",
        f"- Krippendorff's alpha (nominal): {_fmt(o['krippendorff_alpha'])}",
        f"- all annotators agree: {_fmt(o['percent_agreement'])}",
        "",
        "## Cohen's kappa per pair",
        "",
        "| annotators | items | kappa | agreement | same label set |",
        "|---|---:|---:|---:|---:|",
    ]
    lines += [
        f"| {p['annotators'][0]} / {p['annotators'][1]} | {p['n_items']} | {_fmt(p['cohen_kappa'])} | {_fmt(p['percent_agreement'])} | {_fmt(p['exact_set_agreement'])} |"
        for p in rep["pairwise"]
    ]
    lines += [
        "",
        "## Per subtype (yes/no per item)",
        "",
        "| type | subtype | items used | alpha | positive agreement |",
        "|---|---|---:|---:|---:|",
    ]
    lines += [
        f"| {s['type']} | {s['subtype']} | {s['n_items_used']} | {_fmt(s['krippendorff_alpha'])} | {_fmt(s['positive_agreement'])} |"
        for s in rep["per_subtype"]
    ]
    lines += [
        "",
        "## Model vs people (suggestion shown at labeling time)",
        "",
        "| annotator | items | accuracy | kappa |",
        "|---|---:|---:|---:|",
    ]
    lines += [
        f"| {m['annotator']} | {m['n_items']} | {_fmt(m['accuracy'])} | {_fmt(m['cohen_kappa'])} |"
        for m in rep["model_vs_human"]
    ]
    g = rep["model_vs_gold"]
    lines.append(f"| **gold** | {g['n_items']} | {_fmt(g['accuracy'])} | {_fmt(g['cohen_kappa'])} |")
    lines += [
        "",
        f"## Disagreements ({rep['n_disagreements']}, {rep['n_disagreements_adjudicated']} adjudicated)",
        "",
        "| item | text | labels | model | gold |",
        "|---|---|---|---|---|",
    ]
    for d in rep["disagreements"][: rep["options"]["max_disagreements"]]:
        labs = "; ".join(f"{a}: {'+'.join(v)}" for a, v in d["labels"].items())
        text = d["text"].replace("|", "\\|").replace("\n", " ")
        lines.append(
            f"| {d['item_id']} | {text} | {labs} | {'+'.join(d['suggestion'] or []) or '-'} | {'+'.join(d['gold'] or []) or '-'} |"
        )
    if rep["n_disagreements"] > rep["options"]["max_disagreements"]:
        lines.append(f"\n({rep['n_disagreements'] - rep['options']['max_disagreements']} more in agreement.json)")
    return "\n".join(lines) + "\n"


def write_agreement_report(rep: dict[str, Any], out_dir: str | Path) -> dict[str, Path]:
    """Write ``agreement.md``, ``agreement.json`` and ``agreement_per_subtype.png`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "markdown": out / "agreement.md",
        "json": out / "agreement.json",
        "plot": out / "agreement_per_subtype.png",
    }
    atomic_write_json(paths["json"], rep)
    md = report_markdown(rep)
    try:
        _plot_per_subtype(rep, paths["plot"])
        md += "\n![per-subtype agreement](agreement_per_subtype.png)\n"
    except ImportError:  # matplotlib is a dependency, but a report must not die over a plot
        paths.pop("plot")
    atomic_write_text(paths["markdown"], md)
    return paths


def _plot_per_subtype(rep: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = rep["per_subtype"]
    names = [r["subtype"] for r in rows]
    pa = [r["positive_agreement"] if r["positive_agreement"] is not None else 0.0 for r in rows]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.bar(names, pa, color="#4c72b0")
    ax.set_ylim(0, 1)
    ax.set_ylabel("positive agreement")
    ax.set_title("Per-subtype agreement between annotators")
    plt.setp(ax.get_xticklabels(), rotation=45, ha="right", rotation_mode="anchor")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
