"""The shipped instruction corpus: coach utterances labelled with the taxonomy (Table 1 + ``none``).

The corpus lives in ``corpus/data/instructions/{train,validation,test}.jsonl``, one JSON object a
line: ``{"id", "text", "labels", "label", "source"}``. ``labels`` holds every subtype id that
applies (e.g. ``["stop", "causal"]`` for "there's a stop sign so we have to stop"); ``label`` is the
primary one, the label the plug-in acts on (:meth:`Taxonomy.primary_label`). The split files are
written by ``python -m corpus.build_instruction_corpus`` from the hand-written sources in
``corpus/data/instructions/sources/``; see ``corpus/DATA_CARD.md``.

The TEST split is held out: the RL coach and the synthetic sessions speak only test utterances.

Importing this module is cheap; ``datasets`` is imported inside :func:`load_instruction_corpus`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from nli_taxonomy.jsonl import iter_jsonl
from nli_taxonomy.taxonomy import Taxonomy, load_taxonomy

if TYPE_CHECKING:  # pragma: no cover
    import datasets

DEFAULT_DATA_DIR = Path(__file__).with_name("data") / "instructions"
SPLITS: tuple[str, ...] = ("train", "validation", "test")
SOURCES: tuple[str, ...] = ("paper", "handwritten", "handwritten-asr", "template")
_KEYS = ("id", "text", "labels", "label", "source")


class CorpusError(ValueError):
    """A corpus file is malformed; the message names the file, the line and the problem."""


@dataclass(frozen=True)
class InstructionRecord:
    """One labelled coach utterance.

    ``labels`` are subtype ids in taxonomy order; ``label`` is the primary (actionable-first) one;
    ``source`` says how the text was made: ``paper`` (Table 1, verbatim), ``handwritten``,
    ``handwritten-asr`` (written in speech-to-text style) or ``template`` (slot filling).
    """

    id: str
    text: str
    labels: tuple[str, ...]
    label: str
    source: str

    def to_json(self) -> dict:
        return {
            "id": self.id,
            "text": self.text,
            "labels": list(self.labels),
            "label": self.label,
            "source": self.source,
        }


def parse_record(obj: object, where: str, taxonomy: Taxonomy) -> InstructionRecord:
    """Validate one decoded JSON object; ``where`` (``file:line``) prefixes every error."""
    if not isinstance(obj, dict):
        raise CorpusError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    missing = [k for k in _KEYS if k not in obj]
    if missing:
        raise CorpusError(f"{where}: missing key(s) {missing}; each line needs {list(_KEYS)}")
    extra = sorted(set(obj) - set(_KEYS))
    if extra:
        raise CorpusError(f"{where}: unknown key(s) {extra}; allowed: {list(_KEYS)}")
    rid, text, labels, label, source = (obj[k] for k in _KEYS)
    if not isinstance(rid, str) or not rid.strip():
        raise CorpusError(f"{where}: 'id' must be a non-empty string, got {rid!r}")
    if not isinstance(text, str) or not text.strip():
        raise CorpusError(f"{where}: empty text (id {rid!r}); every utterance needs words")
    if not isinstance(labels, list) or not labels or not all(isinstance(x, str) for x in labels):
        raise CorpusError(f"{where}: 'labels' must be a non-empty list of subtype ids, got {labels!r}")
    known = taxonomy.label_names
    for lab in [*labels, label]:
        if lab not in known:
            raise CorpusError(f"{where}: unknown label {lab!r} (id {rid!r}); known: {', '.join(known)}")
    if len(set(labels)) != len(labels):
        raise CorpusError(f"{where}: repeated label in {labels!r} (id {rid!r})")
    if "none" in labels and len(labels) > 1:
        raise CorpusError(f"{where}: 'none' cannot be combined with other labels, got {labels!r}")
    primary = taxonomy.primary_label(labels)
    if label != primary:
        raise CorpusError(
            f"{where}: 'label' is {label!r} but the primary label of {labels!r} is {primary!r} (id {rid!r})"
        )
    if source not in SOURCES:
        raise CorpusError(f"{where}: unknown source {source!r}; allowed: {', '.join(SOURCES)}")
    return InstructionRecord(rid, text, tuple(labels), label, source)


def read_split_file(path: str | Path, taxonomy: Taxonomy | None = None) -> list[InstructionRecord]:
    """Read and validate one split JSONL file; errors name the file and the 1-based line."""
    tax = taxonomy or load_taxonomy()
    p = Path(path)
    if not p.is_file():
        raise CorpusError(f"{p}: split file not found (build it with `python -m corpus.build_instruction_corpus`)")
    return [parse_record(obj, where, tax) for where, obj in iter_jsonl(p, CorpusError, bad_json="bad JSON")]


def load_instruction_records(
    data_dir: str | Path | None = None, taxonomy: Taxonomy | None = None
) -> dict[str, list[InstructionRecord]]:
    """The corpus as plain records, ``{"train": [...], "validation": [...], "test": [...]}``.

    Checks that ids are unique across splits.

    >>> recs = load_instruction_records()
    >>> sorted(recs)
    ['test', 'train', 'validation']
    """
    tax = taxonomy or load_taxonomy()
    root = Path(data_dir) if data_dir is not None else DEFAULT_DATA_DIR
    out: dict[str, list[InstructionRecord]] = {}
    seen: dict[str, str] = {}
    for split in SPLITS:
        path = root / f"{split}.jsonl"
        recs = read_split_file(path, tax)
        for r in recs:
            if r.id in seen:
                raise CorpusError(f"{path}: id {r.id!r} already used in {seen[r.id]}")
            seen[r.id] = str(path)
        out[split] = recs
    return out


def instruction_features(taxonomy: Taxonomy | None = None) -> "datasets.Features":
    """The ``datasets.Features`` of the corpus: ``label``/``labels`` are ``ClassLabel`` over label_names."""
    import datasets

    names = (taxonomy or load_taxonomy()).label_names
    return datasets.Features(
        {
            "id": datasets.Value("string"),
            "text": datasets.Value("string"),
            "label": datasets.ClassLabel(names=names),
            "labels": datasets.Sequence(datasets.ClassLabel(names=names)),
            "source": datasets.Value("string"),
        }
    )


def load_instruction_corpus(
    data_dir: str | Path | None = None, taxonomy: Taxonomy | None = None
) -> "datasets.DatasetDict":
    """Load the instruction corpus as a ``datasets.DatasetDict`` (train / validation / test).

    Args:
        data_dir: folder with ``train.jsonl``, ``validation.jsonl``, ``test.jsonl``
            (default: the corpus shipped in ``corpus/data/instructions``).
        taxonomy: label set to validate against (default: :func:`load_taxonomy`).

    Raises:
        CorpusError: a file is missing or a line is bad (bad JSON, empty text, unknown label...);
            the message names the file and the line.

    >>> ds = load_instruction_corpus()
    >>> ds["train"].features["label"].names[:3]
    ['go_straight', 'turn_left', 'turn_right']
    """
    import datasets

    tax = taxonomy or load_taxonomy()
    features = instruction_features(tax)
    records = load_instruction_records(data_dir, tax)
    return datasets.DatasetDict(
        {
            split: datasets.Dataset.from_dict(
                {
                    "id": [r.id for r in recs],
                    "text": [r.text for r in recs],
                    "label": [r.label for r in recs],
                    "labels": [list(r.labels) for r in recs],
                    "source": [r.source for r in recs],
                },
                features=features,
            )
            for split, recs in records.items()
        }
    )
