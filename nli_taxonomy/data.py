"""Labelled utterances for training and evaluation, from any of the formats a user has at hand.

Accepted sources (``load_labeled_splits``):

* a folder holding ``train.jsonl`` / ``validation.jsonl`` / ``test.jsonl`` (the corpus layout);
* a ``.jsonl`` file, one ``{"text": ..., "label": ..., "labels": [...]}`` object a line;
* a ``.csv`` file with a ``text`` column and a ``label`` column (``labels`` optional, ``;``-separated);
* a Hugging Face dataset folder (``save_to_disk``), a ``Dataset`` or a ``DatasetDict``, whose
  ``label``/``labels`` are ``ClassLabel`` ints or subtype-id strings.

A single file is one split, named after its stem (``test.jsonl`` -> ``test``) unless the caller
asks for a split name. Every label is checked against the taxonomy; errors name the file, the row
and the problem.

There is no default dataset here: the shipped instruction corpus belongs to ``corpus`` (a floor
above this library), so the application passes it in (``nli`` gives ``--data`` the corpus folder,
``corpus.instructions.DEFAULT_DATA_DIR``, as its default).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from nli_taxonomy.jsonl import iter_jsonl
from nli_taxonomy.taxonomy import Taxonomy, load_taxonomy

SPLITS = ("train", "validation", "test")


class DataError(ValueError):
    """Labelled data could not be read; the message names the file, the row and the problem."""


@dataclass
class LabeledExamples:
    """Parallel lists of utterances and their labels (subtype ids), plus where they came from."""

    texts: list[str]
    labels: list[tuple[str, ...]]
    label: list[str]
    ids: list[str] = field(default_factory=list)
    sources: list[str] = field(default_factory=list)
    origin: str = ""

    def __post_init__(self) -> None:
        n = len(self.texts)
        if not self.ids:
            self.ids = [f"{i:05d}" for i in range(n)]
        if not self.sources:
            self.sources = [""] * n
        lens = {len(self.labels), len(self.label), len(self.ids), len(self.sources)}
        if lens != {n}:
            raise DataError(f"{self.origin or '<examples>'}: columns have different lengths")

    def __len__(self) -> int:
        return len(self.texts)

    def subset(self, idx: Sequence[int] | np.ndarray) -> "LabeledExamples":
        idx = [int(i) for i in idx]
        return LabeledExamples(
            [self.texts[i] for i in idx],
            [self.labels[i] for i in idx],
            [self.label[i] for i in idx],
            [self.ids[i] for i in idx],
            [self.sources[i] for i in idx],
            self.origin,
        )

    @staticmethod
    def concat(parts: Iterable["LabeledExamples"], origin: str = "") -> "LabeledExamples":
        parts = list(parts)
        return LabeledExamples(
            [t for p in parts for t in p.texts],
            [t for p in parts for t in p.labels],
            [t for p in parts for t in p.label],
            [t for p in parts for t in p.ids],
            [t for p in parts for t in p.sources],
            origin or "+".join(p.origin for p in parts),
        )

    def label_indices(self, taxonomy: Taxonomy) -> np.ndarray:
        """Primary labels as indices into ``taxonomy.label_names``."""
        pos = {n: i for i, n in enumerate(taxonomy.label_names)}
        return np.array([pos[x] for x in self.label], dtype=np.int64)

    def multi_hot(self, taxonomy: Taxonomy) -> np.ndarray:
        """All labels as a ``(n, n_labels)`` 0/1 float32 matrix (the multi-label head's target)."""
        pos = {n: i for i, n in enumerate(taxonomy.label_names)}
        y = np.zeros((len(self), len(pos)), dtype=np.float32)
        for r, labs in enumerate(self.labels):
            for lab in labs:
                y[r, pos[lab]] = 1.0
        return y


def _check_labels(labels: Sequence[str], label: str | None, where: str, tax: Taxonomy) -> tuple[tuple[str, ...], str]:
    known = set(tax.label_names)
    labels = [str(x).strip() for x in labels if str(x).strip()]
    if label is not None and str(label).strip() and str(label).strip() not in labels:
        labels = [str(label).strip(), *labels]
    if not labels:
        raise DataError(f"{where}: no label; give 'label' (a subtype id) and/or 'labels' (a list)")
    for lab in labels:
        if lab not in known:
            raise DataError(f"{where}: unknown label {lab!r}; known: {', '.join(tax.label_names)}")
    primary = str(label).strip() if label is not None and str(label).strip() else tax.primary_label(labels)
    order = {n: i for i, n in enumerate(tax.label_names)}
    ordered = tuple(sorted(dict.fromkeys(labels), key=order.__getitem__))
    return ordered, primary


def _from_rows(rows: Iterable[tuple[str, dict[str, Any]]], origin: str, tax: Taxonomy) -> LabeledExamples:
    texts, labels, label, ids, sources = [], [], [], [], []
    for where, row in rows:
        text = row.get("text")
        if not isinstance(text, str) or not text.strip():
            raise DataError(f"{where}: missing or empty 'text'")
        raw = row.get("labels")
        if raw is None or raw == "":
            raw_list: list[str] = []
        elif isinstance(raw, str):
            raw = raw.strip()
            raw_list = json.loads(raw) if raw.startswith("[") else [x for x in raw.replace("|", ";").split(";")]
        elif isinstance(raw, (list, tuple)):
            raw_list = list(raw)
        else:
            raise DataError(f"{where}: 'labels' must be a list or a ';'-separated string, got {type(raw).__name__}")
        labs, prim = _check_labels(raw_list, row.get("label"), where, tax)
        texts.append(text)
        labels.append(labs)
        label.append(prim)
        ids.append(str(row.get("id", len(ids))))
        sources.append(str(row.get("source", "")))
    if not texts:
        raise DataError(f"{origin}: no labelled rows")
    return LabeledExamples(texts, labels, label, ids, sources, origin)


def read_jsonl(path: str | Path, taxonomy: Taxonomy | None = None) -> LabeledExamples:
    tax = taxonomy or load_taxonomy()
    p = Path(path)

    return _from_rows(iter_jsonl(p, DataError), str(p), tax)


def read_csv(path: str | Path, taxonomy: Taxonomy | None = None) -> LabeledExamples:
    tax = taxonomy or load_taxonomy()
    p = Path(path)
    with p.open(encoding="utf-8", newline="") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        if "text" not in cols or not ({"label", "labels"} & set(cols)):
            raise DataError(f"{p}: a CSV needs a 'text' column and a 'label' (or 'labels') column; found {cols}")
        rows = [(f"{p}:{n}", row) for n, row in enumerate(reader, start=2)]
    return _from_rows(rows, str(p), tax)


def from_hf_dataset(ds: Any, taxonomy: Taxonomy | None = None, origin: str = "<dataset>") -> LabeledExamples:
    """A ``datasets.Dataset`` with ``text`` and ``label``/``labels`` (ClassLabel ints or strings)."""
    tax = taxonomy or load_taxonomy()
    cols = ds.column_names
    if "text" not in cols or not ({"label", "labels"} & set(cols)):
        raise DataError(f"{origin}: a dataset needs a 'text' column and 'label'/'labels'; found {cols}")

    def names_of(col: str):
        feat = ds.features[col]
        inner = getattr(feat, "feature", None)
        if hasattr(feat, "names"):
            return feat.names
        if inner is not None and hasattr(inner, "names"):
            return inner.names
        if isinstance(feat, list) and feat and hasattr(feat[0], "names"):
            return feat[0].names
        return None

    lab_names = names_of("label") if "label" in cols else None
    labs_names = names_of("labels") if "labels" in cols else None

    def rows():
        for i, row in enumerate(ds):
            r = dict(row)
            if "label" in r and lab_names is not None and isinstance(r["label"], int):
                r["label"] = lab_names[r["label"]]
            if "labels" in r and labs_names is not None and r["labels"] is not None:
                r["labels"] = [labs_names[x] if isinstance(x, int) else x for x in r["labels"]]
            yield f"{origin}[{i}]", r

    return _from_rows(rows(), origin, tax)


NO_DATA = (
    "no labelled data given: pass a corpus folder, a .jsonl/.csv file or a Hugging Face dataset "
    "(the shipped instruction corpus is the folder corpus.instructions.DEFAULT_DATA_DIR)"
)


def load_labeled_splits(data: str | Path | Any, taxonomy: Taxonomy | None = None) -> dict[str, LabeledExamples]:
    """Load labelled data as ``{split_name: LabeledExamples}`` (see the module docstring).

    ``data`` is required: ``None`` raises :class:`DataError` saying what to pass.
    """
    tax = taxonomy or load_taxonomy()
    if data is None:
        raise DataError(NO_DATA)
    if not isinstance(data, (str, Path)):  # an in-memory Dataset / DatasetDict
        if hasattr(data, "keys") and hasattr(data, "values"):
            return {k: from_hf_dataset(v, tax, f"<dataset>[{k}]") for k, v in data.items()}
        return {"data": from_hf_dataset(data, tax)}
    p = Path(data)
    if not p.exists():
        raise DataError(f"{p}: no such file or folder (expected JSONL, CSV, a corpus folder or a HF dataset folder)")
    if p.is_file():
        suffix = p.suffix.lower()
        if suffix in (".jsonl", ".json"):
            return {p.stem: read_jsonl(p, tax)}
        if suffix == ".csv":
            return {p.stem: read_csv(p, tax)}
        raise DataError(f"{p}: unsupported file type {suffix!r}; use .jsonl, .csv or a dataset folder")
    split_files = {s: p / f"{s}.jsonl" for s in SPLITS if (p / f"{s}.jsonl").is_file()}
    if split_files:
        return {s: read_jsonl(f, tax) for s, f in split_files.items()}
    if (p / "dataset_dict.json").is_file() or (p / "dataset_info.json").is_file() or (p / "state.json").is_file():
        import datasets

        try:
            ds = datasets.load_from_disk(str(p))
        except Exception as e:  # datasets raises several types for a broken folder
            raise DataError(f"{p}: not a readable Hugging Face dataset folder: {e}") from None
        if isinstance(ds, datasets.DatasetDict):
            return {k: from_hf_dataset(v, tax, f"{p}[{k}]") for k, v in ds.items()}
        return {"data": from_hf_dataset(ds, tax, str(p))}
    raise DataError(f"{p}: folder has neither {{train,validation,test}}.jsonl nor a saved Hugging Face dataset")


def pick_split(splits: dict[str, LabeledExamples], split: str | None, origin: str = "data") -> LabeledExamples:
    """One split by name; a single-split source is returned whatever ``split`` says."""
    if len(splits) == 1 and (split is None or split not in splits):
        return next(iter(splits.values()))
    if split is None:
        split = "test"
    if split not in splits:
        raise DataError(f"{origin}: no split {split!r}; available: {', '.join(splits)}")
    return splits[split]
