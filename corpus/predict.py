"""``nli corpus predict``: every utterance of a transcribed dataset through the interpreter (issue 20).

The same decision as the live path: each row's n-best ``hypotheses`` (the command front end's
readings, the taxonomy's phrases among them, with their log-likelihoods) go through
:meth:`nli_taxonomy.interpreter.Interpreter.interpret_heard`, so a clip gives the same instruction
here as in ``nli live``. A row without hypotheses (a long utterance) is interpreted from its
``text``. Output: ``predictions.jsonl`` (one instruction per row) and ``predictions.parquet`` (the
dataset's rows with ``instruction_*`` columns).

>>> rows = predict_dataset("runs/dataset", "runs/dataset/predictions")  # doctest: +SKIP
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

from nli_taxonomy.atomic import atomic_write_bytes, atomic_write_jsonl
from nli_taxonomy.heard import Heard, Hypothesis
from nli_taxonomy.instruction import Instruction


class PredictError(ValueError):
    """The dataset cannot be read; the message names the file and what is wrong."""


def heard_of(row: dict, where: str) -> Heard:
    """A row's readings as the interpreter weighs them (``text`` alone when it has no hypotheses)."""
    hyps = row.get("hypotheses") or []
    if not isinstance(hyps, list):
        raise PredictError(f"{where}: 'hypotheses' must be a list, got {type(hyps).__name__}")
    try:
        parsed = tuple(Hypothesis(str(h["text"]), float(h["logprob"])) for h in hyps)
    except (KeyError, TypeError, ValueError) as e:
        raise PredictError(f"{where}: a hypothesis needs 'text' and a numeric 'logprob' ({e})") from None
    if not parsed:
        return Heard.from_text(str(row.get("text", "")))
    return Heard(parsed, engine=str(row.get("stt_engine", "")), phrases_scored=bool(row.get("phrases_scored", False)))


def instruction_columns(ins: Instruction) -> dict:
    """The instruction as flat columns (Parquet and the annotation app read these)."""
    return {
        "instruction_type": ins.type or "",
        "instruction_subtype": ins.subtype or "",
        "instruction_confidence": float(ins.confidence),
        "instruction_command": getattr(ins.command, "kind", "noop"),
        "instruction_noop_reason": getattr(ins.command, "reason", "") if ins.is_noop else "",
        "instruction_heard": ins.text,
    }


def predict_dataset(dataset: str | os.PathLike, out: str | os.PathLike, interpreter=None) -> list[Instruction]:
    """Interpret every finished row of ``dataset`` (an ``nli transcribe`` folder); write into ``out``."""
    from corpus.export import read_session_rows
    from nli_taxonomy.interpreter import Interpreter

    ds = Path(dataset)
    if not (ds / "sessions").is_dir():
        raise PredictError(f"{ds}: not a dataset written by `nli transcribe` (no sessions/ folder)")
    rows = read_session_rows(ds, PredictError)
    if not rows:
        raise PredictError(f"{ds}: the dataset has no finished utterances")
    interpreter = interpreter or Interpreter.from_pretrained()
    preds, table, instructions = [], [], []
    for row in rows:
        ins = interpreter.interpret_heard(heard_of(row, f"{ds}: utterance {row.get('utterance_id', '?')}"))
        instructions.append(ins)
        preds.append({"utterance_id": row["utterance_id"], "text": row.get("text", ""), **ins.to_dict()})
        table.append({k: v for k, v in row.items()} | instruction_columns(ins))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_jsonl(out / "predictions.jsonl", preds)
    import pyarrow as pa
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(pa.Table.from_pylist([json.loads(json.dumps(r)) for r in table]), buf)
    atomic_write_bytes(out / "predictions.parquet", buf.getvalue())
    return instructions
