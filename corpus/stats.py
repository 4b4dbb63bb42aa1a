"""The paper's data analysis of an utterance corpus, as Markdown + PNG plots (``nli corpus stats``).

Section 3 of the paper reports what coaches say: instructions by type and subtype, across the four
training levels of the videos and across participants, and that "most NL instructions are indeed
about actions and rewards". This computes those figures (plus utterance length) for

- the shipped instruction corpus (``shipped``, the default) or any folder of
  ``{train,validation,test}.jsonl`` / a single ``.jsonl`` in that format, read here; or
- an utterance dataset (the folder ``nli transcribe`` writes), read by the ``dataset_rows`` reader the
  caller passes: its gold labels live in the annotation database, a floor above this one, so
  :mod:`annotation.stats` supplies that reader and the ``nli corpus stats`` command.
"""

from __future__ import annotations

import statistics
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from corpus.instructions import DEFAULT_DATA_DIR, load_instruction_records
from corpus.session import TRAINING_LEVELS
from nli_taxonomy.atomic import atomic_path, atomic_write_json, atomic_write_text
from nli_taxonomy.jsonl import iter_jsonl
from nli_taxonomy.taxonomy import Taxonomy, load_taxonomy

UNLABELED = "(unlabeled)"
UNKNOWN = "(unknown)"
_SPLITS = ("train", "validation", "test")


@dataclass(frozen=True)
class CorpusRow:
    id: str
    text: str
    labels: tuple[str, ...]
    split: str = ""
    session_id: str = ""
    participant_id: str = ""
    training_level: str = ""
    source: str = ""
    duration_s: float | None = None

    @property
    def n_words(self) -> int:
        return len(self.text.split())


# --- loading -------------------------------------------------------------------------------------


def _read_jsonl(path: Path, split: str) -> list[CorpusRow]:
    return [_row(r, where, split) for where, r in iter_jsonl(path)]


def _row(r: dict[str, Any], where: str, split: str) -> CorpusRow:
    if not isinstance(r, dict) or "text" not in r:
        raise ValueError(f"{where}: expected an object with a 'text' field")
    labels = r.get("labels")
    if isinstance(labels, str):
        labels = [x for x in labels.replace(",", "|").split("|") if x]
    if not labels and r.get("label"):
        labels = [r["label"]]
    return CorpusRow(
        id=str(r.get("id") or r.get("utterance_id") or where),
        text=str(r["text"]),
        labels=tuple(str(x) for x in (labels or ())),
        split=split or str(r.get("split") or ""),
        session_id=str(r.get("session_id") or ""),
        participant_id=str(r.get("participant_id") or ""),
        training_level=str(r.get("training_level") or ""),
        source=str(r.get("source") or ""),
    )


def _from_instruction_corpus() -> tuple[list[CorpusRow], str]:
    records = load_instruction_records()  # validated records, without loading `datasets`
    rows = [
        CorpusRow(r.id, r.text, r.labels, split=split, source=r.source) for split, rs in records.items() for r in rs
    ]
    return rows, f"shipped instruction corpus ({DEFAULT_DATA_DIR})"


def _from_split_folder(folder: Path) -> list[CorpusRow]:
    files = [folder / f"{s}.jsonl" for s in _SPLITS if (folder / f"{s}.jsonl").is_file()]
    if not files:
        raise ValueError(f"{folder}: no train/validation/test.jsonl found")
    return [r for f in files for r in _read_jsonl(f, f.stem)]


DatasetRows = Callable[[Path], tuple[list[CorpusRow], str]]
"""Reads an utterance dataset as rows plus a description of where their labels came from."""


def load_corpus_rows(
    source: str | Path = "shipped", *, dataset_rows: DatasetRows | None = None
) -> tuple[list[CorpusRow], str]:
    """Rows and a description of where they came from; see the module docstring for ``source``.

    ``dataset_rows`` reads anything that is not an instruction corpus (an utterance dataset); without
    it such a source is an error that says where the reader lives.
    """
    if str(source) in ("shipped", "", "default"):
        return _from_instruction_corpus()
    p = Path(source)
    if not p.exists():
        raise ValueError(
            f"{p}: no such file or folder (an utterance dataset, an instruction-corpus folder, a .jsonl, or 'shipped')"
        )
    if p.is_dir() and any((p / f"{s}.jsonl").is_file() for s in _SPLITS):
        return _from_split_folder(p), f"instruction corpus {p}"
    if p.is_file() and p.suffix.lower() == ".jsonl":
        first = next((obj for _, obj in iter_jsonl(p)), {})
        if "utterance_id" not in first and "audio_path" not in first:
            return _read_jsonl(p, ""), f"instruction file {p}"
    if dataset_rows is None:
        raise ValueError(
            f"{p}: an utterance dataset, not an instruction corpus; its labels are read by "
            "annotation.stats (`nli corpus stats`)"
        )
    return dataset_rows(p)


# --- analysis ------------------------------------------------------------------------------------


def _length_summary(lengths: list[int]) -> dict[str, Any]:
    if not lengths:
        return {"n": 0, "mean": None, "median": None, "p90": None, "max": None}
    s = sorted(lengths)
    return {
        "n": len(s),
        "mean": round(statistics.fmean(s), 2),
        "median": round(float(statistics.median(s)), 1),
        "p90": s[min(len(s) - 1, int(0.9 * len(s)))],
        "max": s[-1],
    }


def _duration_summary(xs: list[float]) -> dict[str, Any] | None:
    if not xs:
        return None
    s = sorted(xs)
    return {
        "n": len(s),
        "mean": round(statistics.fmean(s), 2),
        "median": round(float(statistics.median(s)), 2),
        "p90": round(s[min(len(s) - 1, int(0.9 * len(s)))], 2),
        "max": round(s[-1], 2),
    }


def corpus_stats(rows: list[CorpusRow], taxonomy: Taxonomy) -> dict[str, Any]:
    """Counts by type/subtype/training level/participant, lengths, and the action+reward share."""
    known = set(taxonomy.label_names)
    unknown_labels = Counter(lab for r in rows for lab in r.labels if lab not in known)

    def primary(r: CorpusRow) -> str | None:
        labs = [x for x in r.labels if x in known]
        return taxonomy.primary_label(labs) if labs else None

    prim = [(r, primary(r)) for r in rows]
    labeled = [(r, p) for r, p in prim if p is not None]
    n_lab = len(labeled)
    type_of = {s: taxonomy.type_of(s) for s in taxonomy.label_names}
    by_type = Counter(type_of[p] for _, p in labeled)
    by_subtype = Counter(p for _, p in labeled)
    occurrences = Counter(x for r in rows for x in set(r.labels) if x in known)
    multi = sum(1 for r, _ in labeled if len({x for x in r.labels if x in known}) > 1)
    action_ids, reward_ids = set(taxonomy.action_ids()), set(taxonomy.reward_ids())

    def cross(key, order: tuple[str, ...] = ()) -> dict[str, dict[str, int]]:
        t: dict[str, Counter] = defaultdict(Counter)
        for r, p in prim:
            t[key(r) or UNKNOWN][type_of[p] if p else UNLABELED] += 1
        rank = {k: i for i, k in enumerate(order)}
        return {k: dict(t[k]) for k in sorted(t, key=lambda k: (rank.get(k, len(rank)), k))}

    lengths_by_type: dict[str, list[int]] = defaultdict(list)
    for r, p in prim:
        lengths_by_type[type_of[p] if p else UNLABELED].append(r.n_words)

    def share(ids: set[str]) -> float | None:
        return round(sum(1 for _, p in labeled if p in ids) / n_lab, 4) if n_lab else None

    return {
        "n_utterances": len(rows),
        "n_labeled": n_lab,
        "n_multi_label": multi,
        "unknown_labels": dict(unknown_labels),
        "by_split": dict(Counter(r.split or UNKNOWN for r in rows)),
        "by_source": dict(Counter(r.source or UNKNOWN for r in rows)),
        "by_type": {t: by_type.get(t, 0) for t in taxonomy.type_names},
        "by_subtype": {s: by_subtype.get(s, 0) for s in taxonomy.label_names},
        "label_occurrences": {s: occurrences.get(s, 0) for s in taxonomy.label_names},
        "by_training_level": cross(lambda r: r.training_level, TRAINING_LEVELS),
        "by_participant": cross(lambda r: r.participant_id),
        "n_sessions": len({r.session_id for r in rows if r.session_id}),
        "length_words": {
            "all": _length_summary([r.n_words for r in rows]),
            **{
                t: _length_summary(lengths_by_type[t])
                for t in taxonomy.type_names + [UNLABELED]
                if lengths_by_type.get(t)
            },
        },
        "duration_s": _duration_summary([r.duration_s for r in rows if r.duration_s is not None]),
        "share_action": share(action_ids),
        "share_reward": share(reward_ids),
        "share_action_or_reward": share(action_ids | reward_ids),
        "share_with_any_action_label": round(sum(1 for r, _ in labeled if set(r.labels) & action_ids) / n_lab, 4)
        if n_lab
        else None,
        "share_with_any_reward_label": round(sum(1 for r, _ in labeled if set(r.labels) & reward_ids) / n_lab, 4)
        if n_lab
        else None,
        "lengths": [r.n_words for r in rows],
        "length_type": [type_of[p] if p else UNLABELED for _, p in prim],
    }


# --- report --------------------------------------------------------------------------------------


def _pct(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def summary_line(st: dict[str, Any]) -> str:
    """One line for a terminal: how many utterances, and the action / reward shares."""
    return (
        f"{st['n_utterances']} utterances ({st['n_labeled']} labeled): action {_pct(st['share_action'])}, "
        f"reward {_pct(st['share_reward'])}, action or reward {_pct(st['share_action_or_reward'])}"
    )


def _table(cross: dict[str, dict[str, int]], cols: list[str]) -> list[str]:
    cols = [c for c in cols if any(c in v for v in cross.values())]
    lines = ["| | " + " | ".join(cols) + " | total |", "|---|" + "---:|" * (len(cols) + 1)]
    for k, v in cross.items():
        lines.append(f"| {k} | " + " | ".join(str(v.get(c, 0)) for c in cols) + f" | {sum(v.values())} |")
    return lines


def report_markdown(st: dict[str, Any], taxonomy: Taxonomy, described: str, plots: dict[str, str]) -> str:
    n = st["n_labeled"]
    names = {s.id: s.name for s in taxonomy.subtypes}
    tnames = {t.id: t.name for t in taxonomy.types}
    L = ["# Corpus statistics", "", f"Source: {described}", ""]
    L.append(
        f"{st['n_utterances']} utterances, {n} labeled ({st['n_multi_label']} with several labels)"
        + (f", {st['n_sessions']} sessions" if st["n_sessions"] else "")
        + "."
    )
    if st["unknown_labels"]:
        L.append(f"\n**Labels not in the taxonomy (ignored):** {st['unknown_labels']}")
    L += [
        "",
        "## Share of action and reward instructions",
        "",
        f"- action (primary label): {_pct(st['share_action'])}",
        f"- reward (primary label): {_pct(st['share_reward'])}",
        f"- **action or reward: {_pct(st['share_action_or_reward'])}** (the paper: most instructions are about actions and rewards)",
        f"- with any action label: {_pct(st['share_with_any_action_label'])}; with any reward label: {_pct(st['share_with_any_reward_label'])}",
        "",
        "## By type",
        "",
        "| type | utterances | share |",
        "|---|---:|---:|",
    ]
    L += [f"| {tnames[t]} | {c} | {_pct(c / n if n else None)} |" for t, c in st["by_type"].items()]
    if "by_type" in plots:
        L += ["", f"![by type]({plots['by_type']})"]
    L += ["", "## By subtype", "", "| type | subtype | primary label | any label |", "|---|---|---:|---:|"]
    L += [
        f"| {tnames[taxonomy.type_of(s)]} | {names[s]} | {c} | {st['label_occurrences'][s]} |"
        for s, c in st["by_subtype"].items()
    ]
    if "by_subtype" in plots:
        L += ["", f"![by subtype]({plots['by_subtype']})"]
    types = taxonomy.type_names + [UNLABELED]
    if any(k != UNKNOWN for k in st["by_training_level"]):
        L += ["", "## By training level of the video", ""] + _table(st["by_training_level"], types)
        if "by_training_level" in plots:
            L += ["", f"![by training level]({plots['by_training_level']})"]
    if any(k != UNKNOWN for k in st["by_participant"]):
        L += ["", "## By participant", ""] + _table(st["by_participant"], types)
        if "by_participant" in plots:
            L += ["", f"![by participant]({plots['by_participant']})"]
    L += [
        "",
        "## Utterance length (words)",
        "",
        "| | n | mean | median | p90 | max |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for k, v in st["length_words"].items():
        L.append(f"| {tnames.get(k, k)} | {v['n']} | {v['mean']} | {v['median']} | {v['p90']} | {v['max']} |")
    d = st.get("duration_s")
    if d:
        L += [
            "",
            f"Duration (seconds, from the audio alignment): mean {d['mean']}, median {d['median']}, p90 {d['p90']}, max {d['max']} over {d['n']} utterances.",
        ]
    if "length" in plots:
        L += ["", f"![utterance length]({plots['length']})"]
    if len(st["by_split"]) > 1 or UNKNOWN not in st["by_split"]:
        L += ["", "## Splits", "", "| split | utterances |", "|---|---:|"] + [
            f"| {k} | {v} |" for k, v in st["by_split"].items()
        ]
    if len(st["by_source"]) > 1 or UNKNOWN not in st["by_source"]:
        L += ["", "## Sources", "", "| source | utterances |", "|---|---:|"] + [
            f"| {k} | {v} |" for k, v in sorted(st["by_source"].items())
        ]
    return "\n".join(L) + "\n"


def _save(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def write_plots(st: dict[str, Any], taxonomy: Taxonomy, out: Path) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = plt.get_cmap("tab10")
    tcolor = {t: colors(i) for i, t in enumerate(taxonomy.type_names)}
    tcolor[UNLABELED] = (0.75, 0.75, 0.75, 1.0)
    tnames = {t.id: t.name for t in taxonomy.types}
    plots: dict[str, str] = {}

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ts = list(st["by_type"])
    ax.bar([tnames[t] for t in ts], [st["by_type"][t] for t in ts], color=[tcolor[t] for t in ts])
    ax.set_ylabel("utterances")
    ax.set_title("Utterances by instruction type (primary label)")
    _save(fig, out / "by_type.png")
    plots["by_type"] = "by_type.png"

    fig, ax = plt.subplots(figsize=(9, 3.6))
    ss = list(st["by_subtype"])
    ax.bar(
        [taxonomy.subtype(s).name for s in ss],
        [st["by_subtype"][s] for s in ss],
        color=[tcolor[taxonomy.type_of(s)] for s in ss],
    )
    ax.set_ylabel("utterances")
    ax.set_title("Utterances by subtype (primary label), coloured by type")
    plt.setp(ax.get_xticklabels(), rotation=45, ha="right", rotation_mode="anchor")
    _save(fig, out / "by_subtype.png")
    plots["by_subtype"] = "by_subtype.png"

    for key, title in (("by_training_level", "training level of the video"), ("by_participant", "participant")):
        cross = st[key]
        if not any(k != UNKNOWN for k in cross):
            continue
        fig, ax = plt.subplots(figsize=(max(6, 0.7 * len(cross) + 4), 3.4))
        rows = list(cross)
        bottom = [0] * len(rows)
        for t in taxonomy.type_names + [UNLABELED]:
            vals = [cross[r].get(t, 0) for r in rows]
            if any(vals):
                ax.bar(rows, vals, bottom=bottom, color=tcolor[t], label=tnames.get(t, t))
                bottom = [b + v for b, v in zip(bottom, vals)]
        ax.set_ylabel("utterances")
        ax.set_title(f"Instruction types by {title}")
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
        ax.tick_params(axis="x", rotation=30)
        _save(fig, out / f"{key}.png")
        plots[key] = f"{key}.png"

    if st["lengths"]:
        fig, ax = plt.subplots(figsize=(6, 3.2))
        groups = defaultdict(list)
        for n, t in zip(st["lengths"], st["length_type"]):
            groups[t].append(n)
        bins = range(0, max(st["lengths"]) + 2)
        keys = [t for t in taxonomy.type_names + [UNLABELED] if groups.get(t)]
        ax.hist(
            [groups[t] for t in keys],
            bins=bins,
            stacked=True,
            color=[tcolor[t] for t in keys],
            label=[tnames.get(t, t) for t in keys],
        )
        ax.set_xlabel("words per utterance")
        ax.set_ylabel("utterances")
        ax.set_title("Utterance length")
        ax.legend(fontsize=8)
        _save(fig, out / "length.png")
        plots["length"] = "length.png"
    return plots


def write_stats_report(
    source: str | Path,
    out_dir: str | Path,
    *,
    taxonomy: Taxonomy | None = None,
    dataset_rows: DatasetRows | None = None,
) -> dict[str, Any]:
    """Compute the statistics of ``source`` and write ``stats.md``, ``stats.json`` and the plots into ``out_dir``.

    ``dataset_rows`` reads an utterance dataset (see :func:`load_corpus_rows`).
    """
    tax = taxonomy or load_taxonomy()
    rows, described = load_corpus_rows(source, dataset_rows=dataset_rows)
    if not rows:
        raise ValueError(f"{source}: no utterances")
    st = corpus_stats(rows, tax)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plots = write_plots(st, tax, out)
    atomic_write_text(out / "stats.md", report_markdown(st, tax, described, plots))
    atomic_write_json(
        out / "stats.json", {k: v for k, v in st.items() if k not in ("lengths", "length_type")} | {"source": described}
    )
    return st | {"source": described, "report": str(out / "stats.md")}
