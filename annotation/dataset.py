"""Read the utterances to annotate: the pipeline's utterance dataset, or a plain JSONL/CSV file.

The corpus pipeline writes a folder with ``utterances.parquet`` (and an HF ``save_to_disk`` copy);
its columns are :data:`corpus.schema.UTTERANCE_COLUMNS`, and media paths are relative to that folder.
A plain JSONL/CSV file needs only ``text`` (plus ``id``/``utterance_id``; other schema columns are
used when present), so people can label any list of utterances.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from nli_taxonomy.jsonl import iter_jsonl

_ID_KEYS = ("utterance_id", "id")
_MEDIA_SUFFIXES = {
    ".wav",
    ".flac",
    ".mp3",
    ".ogg",
    ".m4a",
    ".png",
    ".jpg",
    ".jpeg",
    ".webp",
    ".gif",
    ".mp4",
    ".webm",
    ".mkv",
    ".mov",
}


class DatasetError(ValueError):
    """The input cannot be read as utterances; the message names the file, the row and the field."""


@dataclass(frozen=True)
class Item:
    """One utterance to label. Media paths are as stored (relative to :attr:`UtteranceSet.root`)."""

    item_id: str
    text: str
    session_id: str = ""
    participant_id: str = ""
    training_level: str = ""
    start_s: float | None = None
    end_s: float | None = None
    reaction_frame: int = -1
    avg_confidence: float | None = None
    audio_path: str = ""
    thumbnail_path: str = ""
    video_path: str = ""
    labels: tuple[str, ...] = ()  # labels already in the dataset (e.g. synthetic gold), shown to no one

    def public(self) -> dict[str, Any]:
        return {
            "item_id": self.item_id,
            "text": self.text,
            "session_id": self.session_id,
            "participant_id": self.participant_id,
            "training_level": self.training_level,
            "start_s": self.start_s,
            "end_s": self.end_s,
            "reaction_frame": self.reaction_frame,
            "avg_confidence": self.avg_confidence,
        }


@dataclass
class UtteranceSet:
    """The items in dataset order, and the folder media paths are relative to."""

    items: list[Item]
    root: Path
    source: Path
    name: str
    _index: dict[str, int] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._index = {}
        for i, it in enumerate(self.items):
            if it.item_id in self._index:
                raise DatasetError(
                    f"{self.source}: duplicate utterance id {it.item_id!r} (rows {self._index[it.item_id]} and {i})"
                )
            self._index[it.item_id] = i

    def __len__(self) -> int:
        return len(self.items)

    def __contains__(self, item_id: object) -> bool:
        return item_id in self._index

    def get(self, item_id: str) -> Item:
        try:
            return self.items[self._index[item_id]]
        except KeyError:
            raise KeyError(f"unknown item {item_id!r} in {self.source}") from None

    def position(self, item_id: str) -> int:
        return self._index[item_id]

    def default_db_path(self) -> Path:
        """Where annotations live unless ``--db`` says otherwise: beside the data, never inside Arrow files."""
        if self.source.is_dir():
            return self.source / "annotations" / "annotations.sqlite"
        return self.source.with_name(self.source.name + ".annotations.sqlite")


def _clean(v: Any) -> Any:
    if v is None:
        return None
    if isinstance(v, float) and math.isnan(v):
        return None
    if hasattr(v, "tolist"):  # numpy arrays / scalars from parquet
        return v.tolist()
    return v


def _as_labels(v: Any, where: str) -> tuple[str, ...]:
    v = _clean(v)
    if v is None or v == "":
        return ()
    if isinstance(v, str):
        s = v.strip()
        if s.startswith("["):
            try:
                v = json.loads(s)
            except json.JSONDecodeError as e:
                raise DatasetError(f"{where}: field 'labels' is not a JSON list: {e}") from None
        else:
            v = [p for p in s.replace(";", ",").replace("|", ",").split(",")]
    if not isinstance(v, (list, tuple)):
        raise DatasetError(f"{where}: field 'labels' must be a list of subtype ids, got {type(v).__name__}")
    return tuple(str(x).strip() for x in v if str(x).strip())


def _num(v: Any, kind: type, where: str, name: str) -> Any:
    v = _clean(v)
    if v is None or v == "":
        return None
    try:
        return kind(v)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: field {name!r} must be a number, got {v!r}") from None


def unroutable_id(item_id: str) -> str | None:
    """Why ``item_id`` cannot be one URL path segment (``None``: it can). Servers decode ``%2F`` before routing
    and browsers drop ``.`` / ``..`` segments, so encoding does not help: such ids are refused at load."""
    if item_id in (".", ".."):
        return "is a relative path segment"
    for ch, name in (("/", "'/'"), ("\\", "'\\'")):
        if ch in item_id:
            return f"contains {name}"
    if any(ord(c) < 32 or ord(c) == 127 for c in item_id):
        return "contains a control character"
    return None


def item_from_row(row: dict[str, Any], where: str, fallback_id: str) -> Item:
    """Build an :class:`Item` from one row (schema columns; ``id`` accepted for ``utterance_id``)."""
    text = _clean(row.get("text"))
    if text is None:
        raise DatasetError(f"{where}: missing required field 'text'")
    item_id = next((str(_clean(row[k])) for k in _ID_KEYS if _clean(row.get(k)) not in (None, "")), fallback_id)
    problem = unroutable_id(item_id)
    if problem:
        raise DatasetError(
            f"{where}: utterance id {item_id!r} {problem}: the annotation app addresses an item by its id "
            "in a URL (/api/items/<id>), where it could not be reached; rename it in the dataset"
        )
    labels = _as_labels(row.get("labels"), where)
    label = _clean(row.get("label"))
    if not labels and isinstance(label, str) and label:
        labels = (label,)
    rf = _num(row.get("reaction_frame"), int, where, "reaction_frame")
    return Item(
        item_id=item_id,
        text=str(text),
        session_id=str(_clean(row.get("session_id")) or ""),
        participant_id=str(_clean(row.get("participant_id")) or ""),
        training_level=str(_clean(row.get("training_level")) or ""),
        start_s=_num(row.get("start_s"), float, where, "start_s"),
        end_s=_num(row.get("end_s"), float, where, "end_s"),
        reaction_frame=-1 if rf is None else rf,
        avg_confidence=_num(row.get("avg_confidence"), float, where, "avg_confidence"),
        audio_path=str(_clean(row.get("audio_path")) or ""),
        thumbnail_path=str(_clean(row.get("thumbnail_path")) or ""),
        video_path=str(_clean(row.get("video_path")) or ""),
        labels=labels,
    )


def _rows_jsonl(path: Path) -> Iterable[tuple[str, dict[str, Any]]]:
    return iter_jsonl(path, DatasetError)


def _rows_csv(path: Path) -> Iterable[tuple[str, dict[str, Any]]]:
    with path.open(encoding="utf-8", newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or "text" not in reader.fieldnames:
            raise DatasetError(f"{path}: CSV needs a header with a 'text' column, got {reader.fieldnames}")
        for n, row in enumerate(reader, 2):
            yield f"{path}:{n}", row


def _rows_parquet(path: Path) -> Iterable[tuple[str, dict[str, Any]]]:
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as e:  # pyarrow raises several types for corrupt files
        raise DatasetError(f"{path}: cannot read parquet: {e}") from None
    for n, row in enumerate(table.to_pylist()):
        yield f"{path} row {n}", row


def _rows_hf(folder: Path) -> Iterable[tuple[str, dict[str, Any]]]:
    import datasets

    ds = datasets.load_from_disk(str(folder))
    if isinstance(ds, datasets.DatasetDict):
        for split, part in ds.items():
            for n, row in enumerate(part):
                yield f"{folder} [{split}] row {n}", row
    else:
        for n, row in enumerate(ds):
            yield f"{folder} row {n}", row


def load_utterances(path: str | Path) -> UtteranceSet:
    """Load the utterances at ``path``: a pipeline dataset folder, a ``.parquet``, ``.jsonl`` or ``.csv``.

    >>> load_utterances("runs/transcribed").name  # doctest: +SKIP
    'transcribed'
    """
    p = Path(path).expanduser()
    if not p.exists():
        raise DatasetError(
            f"{p}: no such file or folder (expected an utterance dataset folder, .parquet, .jsonl or .csv)"
        )
    if p.is_dir():
        root = p
        if (p / "utterances.parquet").is_file():
            rows = _rows_parquet(p / "utterances.parquet")
        elif (p / "dataset_info.json").is_file() or (p / "dataset_dict.json").is_file():
            rows = _rows_hf(p)
        elif (p / "utterances.jsonl").is_file():
            rows = _rows_jsonl(p / "utterances.jsonl")
        else:
            raise DatasetError(f"{p}: folder has no utterances.parquet, utterances.jsonl or saved HF dataset")
    else:
        root = p.parent
        suffix = p.suffix.lower()
        if suffix == ".jsonl":
            rows = _rows_jsonl(p)
        elif suffix == ".csv":
            rows = _rows_csv(p)
        elif suffix == ".parquet":
            rows = _rows_parquet(p)
        else:
            raise DatasetError(f"{p}: unsupported file type {suffix!r}; use .jsonl, .csv, .parquet or a dataset folder")
    items = [item_from_row(row, where, f"u{n:05d}") for n, (where, row) in enumerate(rows)]
    if not items:
        raise DatasetError(f"{p}: contains no utterances")
    return UtteranceSet(items=items, root=root.resolve(), source=p.resolve(), name=p.stem if p.is_file() else p.name)


def resolve_media(roots: list[Path], rel: str) -> Path | None:
    """The file ``rel`` names if it lies inside one of ``roots`` and is a media file, else ``None``.

    This is the one check that keeps the server from handing out anything else: ``..``, absolute
    paths and symlinks leading outside the folders all resolve outside and are refused.
    """
    if not rel or "\x00" in rel:
        return None
    for root in roots:
        root = root.resolve()
        try:
            cand = (root / rel).resolve()
        except (OSError, RuntimeError, ValueError):
            return None
        if cand.is_relative_to(root) and cand.is_file() and cand.suffix.lower() in _MEDIA_SUFFIXES:
            return cand
    return None
