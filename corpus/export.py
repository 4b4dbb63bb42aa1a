"""Writers for the pipeline's outputs: the utterance dataset (Hugging Face ``save_to_disk`` + Parquet)
and SRT / WebVTT subtitles per session.

Layout of a dataset folder ``OUT`` (all paths in rows are relative to ``OUT``)::

    OUT/dataset_info.json, state.json, data-*.arrow   # datasets.load_from_disk(OUT)
    OUT/utterances.parquet                            # the same rows, for pandas/duckdb users
    OUT/sessions/<session_id>/                        # per session: utterances.jsonl, session.json,
                                                      #   audio/*.wav, thumbs/*.jpg, <id>.srt, <id>.vtt
    OUT/transcribe_config.json, OUT/summary.json      # what made the data; the last run (``partial``)
    OUT/failures.json, OUT/.transcribe.lock           # failed sessions; held while a run writes OUT

Every row is a :class:`corpus.rows.UtteranceRow`: the JSONL records, the Parquet schema and the HF ``Features``
are generated from that dataclass, and :func:`read_session_utterances` reads the rows back through it.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Iterable

from corpus.rows import FIELD_NAMES, UtteranceRow, hf_features
from nli_taxonomy.jsonl import iter_jsonl


def _ts(t: float, sep: str) -> str:
    t = max(t, 0.0)
    ms = int(round(t * 1000))
    h, ms = divmod(ms, 3_600_000)
    m, ms = divmod(ms, 60_000)
    s, ms = divmod(ms, 1000)
    return f"{h:02d}:{m:02d}:{s:02d}{sep}{ms:03d}"


def to_srt(rows: Iterable[dict]) -> str:
    """SRT cues on the video clock (``start_s``/``end_s``), one per utterance."""
    out = []
    for i, r in enumerate(rows, 1):
        out.append(f"{i}\n{_ts(r['start_s'], ',')} --> {_ts(r['end_s'], ',')}\n{r['text']}\n")
    return "\n".join(out)


def to_vtt(rows: Iterable[dict]) -> str:
    """WebVTT cues on the video clock, with the utterance id as cue identifier."""
    out = ["WEBVTT", ""]
    for r in rows:
        out.append(f"{r['utterance_id']}\n{_ts(r['start_s'], '.')} --> {_ts(r['end_s'], '.')}\n{r['text']}\n")
    return "\n".join(out)


def utterance_features():
    """``datasets.Features`` of the utterance dataset: :func:`corpus.rows.hf_features` (one place, used by all writers)."""
    return hf_features()


def read_session_utterances(out_dir: str | os.PathLike, error: type[Exception] = ValueError) -> list[UtteranceRow]:
    """All rows of finished sessions under ``OUT/sessions``, ordered by session then utterance.

    Each line goes through :meth:`UtteranceRow.from_dict`: a malformed one raises ``error`` (the calling
    part's own) naming its ``file:line``, the utterance and the field.
    """
    rows: list[UtteranceRow] = []
    sessions = Path(out_dir) / "sessions"
    if not sessions.is_dir():
        return rows
    for d in sorted(p for p in sessions.iterdir() if p.is_dir() and not p.name.startswith(".")):
        f = d / "utterances.jsonl"
        if (d / "session.json").exists() and f.exists():
            rows.extend(UtteranceRow.from_dict(obj, where, error) for where, obj in iter_jsonl(f, error))
    return rows


def read_session_rows(out_dir: str | os.PathLike, error: type[Exception] = ValueError) -> list[dict]:
    """:func:`read_session_utterances` as JSONL records (every field present, older rows with defaults)."""
    return [r.to_dict() for r in read_session_utterances(out_dir, error)]


def write_dataset(out_dir: str | os.PathLike, rows: list[UtteranceRow] | None = None) -> int:
    """(Re)build ``OUT``'s HF dataset and ``utterances.parquet`` from the finished sessions, atomically.

    Returns the number of rows. The Arrow files are written into a temporary folder and moved in
    (``state.json`` last), so a crash leaves the previous dataset loadable.
    """
    import datasets
    from datasets import Dataset

    datasets.disable_progress_bars()  # our own progress bar is the one that matters
    out = Path(out_dir)
    rows = read_session_utterances(out) if rows is None else rows
    feats = hf_features()
    records = [r.to_dict() for r in rows]
    cols = {k: [r[k] for r in records] for k in FIELD_NAMES}
    ds = Dataset.from_dict(cols, features=feats)
    tmp = out / f".hf-{os.getpid()}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    ds.save_to_disk(str(tmp), num_shards=1 if len(ds) < 100_000 else None)  # 1 shard: an empty dataset loads too
    ds.to_parquet(str(tmp / "utterances.parquet"))
    state = json.loads((tmp / "state.json").read_text())
    for old in out.glob("data-*.arrow"):
        if old.name not in {f["filename"] for f in state["_data_files"]}:
            old.unlink()
    for f in sorted(tmp.iterdir(), key=lambda p: p.name == "state.json"):
        os.replace(f, out / f.name)
    tmp.rmdir()
    return len(rows)


def load_utterances(out_dir: str | os.PathLike):
    """The utterance dataset a ``nli transcribe`` run wrote (``datasets.Dataset``)."""
    from datasets import load_from_disk

    return load_from_disk(str(out_dir))
