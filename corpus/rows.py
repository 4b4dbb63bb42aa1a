"""One utterance of the utterance dataset, typed: the one definition its every format comes from.

The corpus pipeline (``nli transcribe``) writes one :class:`UtteranceRow` per utterance, and every format
of the dataset is generated from the dataclasses below (their fields, type hints and the ``doc`` of
each field), never written out by hand:

* the JSONL record of ``OUT/sessions/<id>/utterances.jsonl``: :meth:`UtteranceRow.to_dict` /
  :meth:`UtteranceRow.from_dict` (keys in field order, values as the pipeline computed them);
* the Parquet / Arrow schema of ``OUT/utterances.parquet``: :func:`arrow_schema`;
* the Hugging Face ``datasets.Features`` of the ``save_to_disk`` copy: :func:`hf_features`;
* the column list with one line of prose each: :data:`UTTERANCE_COLUMNS` (``corpus.schema`` re-exports it).

Adding a field here adds it to all of them. Labels are plain subtype-id strings (no ``ClassLabel``):
they start empty and ``nli annotate`` fills them. Paths (``audio_path``, ``thumbnail_path``) are
relative to the dataset folder. The word and hypothesis records follow faster-whisper's ``Word`` and
whisperX's ``types.py``: small frozen records, times in seconds.

>>> row = UtteranceRow(utterance_id="s1-0000", text="take a left")
>>> UtteranceRow.from_dict(row.to_dict()) == row
True
"""

from __future__ import annotations

import math
import typing
from dataclasses import MISSING, Field, dataclass, field, fields
from functools import lru_cache
from typing import Any


class RowError(ValueError):
    """A row that is not an utterance row; the message names where it is (``file:line``) and the field."""


def doc(text: str, default: Any = MISSING) -> Any:
    """A dataclass field with its one-line description (``metadata["doc"]``); no ``default``: required."""
    if isinstance(default, tuple | list):
        return field(default=tuple(default), metadata={"doc": text})
    return field(default=default, metadata={"doc": text})


@dataclass(frozen=True, kw_only=True)
class WordRecord:
    """One recognised word of an utterance, on the video clock."""

    word: str = doc("the word as the recogniser wrote it (with its punctuation)")
    start_s: float = doc("word start on the video clock, seconds")
    end_s: float = doc("word end on the video clock, seconds")
    probability: float = doc("the recogniser's confidence in the word, in [0, 1]")


@dataclass(frozen=True, kw_only=True)
class HypothesisRecord:
    """One reading of an utterance by the command front end, with its log-likelihood."""

    text: str = doc("the reading")
    logprob: float = doc("its total log-likelihood under the recogniser (natural log)")


@dataclass(frozen=True, kw_only=True)
class UtteranceRow:
    """One utterance: where it is in the session, what was heard, and its labels (empty until annotated).

    Fields without a default are required in a record; a record from an older pipeline version that
    lacks a later field (``text_source``, ``hypotheses``, ``phrases_scored``) reads with the default.
    """

    session_id: str = doc("the session the utterance comes from", "")
    utterance_id: str = doc("'<session_id>-<index:04d>', unique in the dataset")
    participant_id: str = doc("anonymous coach id ('' when unknown)", "")
    training_level: str = doc("non_trained | mid_trained | trained | autopilot | '' (unknown)", "")
    start_s: float = doc("utterance start on the video clock, seconds", 0.0)
    end_s: float = doc("utterance end on the video clock, seconds", 0.0)
    start_frame: int = doc("index of the video frame shown at start_s (-1 for audio-only sessions)", -1)
    end_frame: int = doc("index of the video frame shown at end_s (-1 for audio-only)", -1)
    reaction_frame: int = doc("frame the coach was most likely reacting to (start_s - reaction lag; -1 audio-only)", -1)
    text: str = doc("the transcript")
    text_source: str = doc(
        "which reading `text` is: 'timing pass' (the recogniser over the VAD region) or "
        "'front end' (the command front end's best-scored reading)",
        "",
    )
    hypotheses: tuple[HypothesisRecord, ...] = doc(
        "the command front end's readings with their log-likelihoods, best first: its free decoding and the "
        "taxonomy's spoken phrases scored against the audio (utterances up to 4 s; [] otherwise)",
        (),
    )
    phrases_scored: bool = doc(
        "the front end scored the taxonomy's spoken phrases against this utterance "
        "(a phrase absent from hypotheses was pruned as far from the audio)",
        False,
    )
    words: tuple[WordRecord, ...] = doc("the recognised words, in order", ())
    avg_confidence: float = doc("mean word probability", 0.0)
    stt_engine: str = doc("faster-whisper | vosk", "")
    stt_model: str = doc("model name or path", "")
    audio_path: str = doc("16 kHz mono WAV slice of this utterance, relative to the dataset folder", "")
    thumbnail_path: str = doc("JPEG/PNG of the reaction frame, relative to the dataset folder ('' audio-only)", "")
    video_path: str = doc("the session video (absolute or relative to the manifest), '' audio-only", "")
    labels: tuple[str, ...] = doc("taxonomy subtype ids (empty until annotated)", ())
    label: str = doc("primary subtype id ('' until annotated)", "")

    def to_dict(self) -> dict[str, Any]:
        """The JSONL record: every field in order, records as dicts, tuples as lists."""
        return _to_json(self)

    @classmethod
    def from_dict(cls, record: dict[str, Any], where: str = "row", error: type[Exception] = RowError) -> "UtteranceRow":
        """The row a JSONL record holds; ``error`` (naming ``where``, the utterance and the field) if it is malformed.

        Values are kept as they are (an int in a float field stays an int), so
        ``from_dict(d).to_dict() == d`` for every complete record.
        """
        if not isinstance(record, dict):
            raise error(f"{where}: expected a JSON object, got {type(record).__name__}")
        uid = record.get("utterance_id")
        at = f"{where}: utterance {uid}" if isinstance(uid, str) and uid else where
        try:
            return _from_json(cls, record, "")
        except _Bad as e:
            raise error(f"{at}: {e}") from None


# --------------------------------------------------------------------------- generated from the fields
_ARROW = {str: "string", float: "float64", int: "int64", bool: "bool"}


class _Bad(Exception):
    pass


@lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _item_type(tp: Any) -> Any | None:
    """``X`` for ``tuple[X, ...]``, else ``None``."""
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) != 2 or args[1] is not Ellipsis:
            raise TypeError(f"{tp}: a row's sequences are tuple[X, ...]")
        return args[0]
    return None


def _fields(cls: type) -> list[tuple[Field, Any]]:
    hints = _hints(cls)
    return [(f, hints[f.name]) for f in fields(cls)]


def _to_json(obj: Any) -> dict[str, Any]:
    return {f.name: _value_to_json(getattr(obj, f.name)) for f in fields(obj)}


def _value_to_json(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_value_to_json(x) for x in v]
    if hasattr(v, "__dataclass_fields__"):
        return _to_json(v)
    return v


def _describe(v: Any) -> str:
    return "null" if v is None else type(v).__name__


def _check(tp: Any, v: Any, path: str) -> Any:
    item = _item_type(tp)
    if item is not None:
        if not isinstance(v, list | tuple):
            raise _Bad(f"field '{path}' must be a list, got {_describe(v)}")
        return tuple(_check(item, x, f"{path}[{i}]") for i, x in enumerate(v))
    if isinstance(tp, type) and hasattr(tp, "__dataclass_fields__"):
        if not isinstance(v, dict):
            raise _Bad(f"field '{path}' must be an object, got {_describe(v)}")
        return _from_json(tp, v, path)
    if tp is bool:
        ok = isinstance(v, bool)
    elif tp is int:
        ok = isinstance(v, int) and not isinstance(v, bool)
    elif tp is float:
        ok = isinstance(v, int | float) and not isinstance(v, bool)
        if ok and not math.isfinite(v):
            raise _Bad(f"field '{path}' is {v}, not a finite number")
    elif tp is str:
        ok = isinstance(v, str)
    else:
        raise TypeError(f"{path}: no JSON check for {tp}")
    if not ok:
        raise _Bad(f"field '{path}' must be {_ARROW[tp] if tp is not float else 'a number'}, got {_describe(v)}")
    return v


def _from_json(cls: type, record: dict[str, Any], prefix: str) -> Any:
    known = {f.name for f in fields(cls)}
    unknown = [k for k in record if k not in known]
    if unknown:
        raise _Bad(
            f"unknown field '{prefix + '.' if prefix else ''}{unknown[0]}' (a {cls.__name__} has: "
            f"{', '.join(sorted(known))})"
        )
    values = {}
    for f, tp in _fields(cls):
        path = f"{prefix}.{f.name}" if prefix else f.name
        if f.name not in record:
            if f.default is MISSING:
                where = f" in '{prefix}'" if prefix else ""
                raise _Bad(f"missing required field '{f.name}'{where}")
            continue
        values[f.name] = _check(tp, record[f.name], path)
    return cls(**values)


def _arrow_type(tp: Any):
    import pyarrow as pa

    item = _item_type(tp)
    if item is not None:
        return pa.list_(_arrow_type(item))
    if isinstance(tp, type) and hasattr(tp, "__dataclass_fields__"):
        return pa.struct([pa.field(f.name, _arrow_type(t)) for f, t in _fields(tp)])
    return {str: pa.string(), float: pa.float64(), int: pa.int64(), bool: pa.bool_()}[tp]


def arrow_schema(cls: type = UtteranceRow):
    """The ``pyarrow.Schema`` of ``utterances.parquet`` (and of the HF dataset's Arrow files), from the fields."""
    import pyarrow as pa

    return pa.schema([pa.field(f.name, _arrow_type(t)) for f, t in _fields(cls)])


def _hf_feature(tp: Any):
    from datasets import Sequence, Value

    item = _item_type(tp)
    if item is not None:
        if isinstance(item, type) and hasattr(item, "__dataclass_fields__"):
            return [_hf_feature(item)]  # a list of structs (Sequence of a dict would be a dict of lists)
        return Sequence(_hf_feature(item))
    if isinstance(tp, type) and hasattr(tp, "__dataclass_fields__"):
        return {f.name: _hf_feature(t) for f, t in _fields(tp)}
    return Value(_ARROW[tp])


def hf_features(cls: type = UtteranceRow):
    """The ``datasets.Features`` of the utterance dataset, from the fields."""
    from datasets import Features

    return Features({f.name: _hf_feature(t) for f, t in _fields(cls)})


def _type_name(tp: Any) -> str:
    item = _item_type(tp)
    if item is not None:
        return f"list<{_type_name(item)}>"
    if isinstance(tp, type) and hasattr(tp, "__dataclass_fields__"):
        return "struct<" + ", ".join(f"{f.name}: {_type_name(t)}" for f, t in _fields(tp)) + ">"
    return _ARROW[tp]


def columns(cls: type = UtteranceRow) -> dict[str, str]:
    """``{column: "<type>: <what it means>"}``, in column order (for docs and error messages)."""
    return {f.name: f"{_type_name(t)}: {f.metadata['doc']}" for f, t in _fields(cls)}


FIELD_NAMES: tuple[str, ...] = tuple(f.name for f in fields(UtteranceRow))
"""The dataset's columns, in order (the JSONL keys, the Parquet columns, the Features keys)."""

UTTERANCE_COLUMNS: dict[str, str] = columns()
"""``{column: "<type>: <what it means>"}``, generated from :class:`UtteranceRow`."""
