"""``nli corpus predict``: a transcribed dataset's rows through the interpreter (issue 20).

The CLI path must equal the API path: each row's instruction is what
``Interpreter.interpret_heard`` gives on its scored ``hypotheses`` (what ``nli live`` decides on the
same readings), written as JSONL and as Parquet columns.
"""

from __future__ import annotations

import json

import pyarrow.parquet as pq
from typer.testing import CliRunner

from corpus.predict import heard_of
from nli_coach.cli import app

ROWS = [
    {
        "utterance_id": "s1-0000",
        "text": "Start.",
        "hypotheses": [{"text": "Start.", "logprob": -1.0}, {"text": "Stop.", "logprob": -1.4}],
        "phrases_scored": True,
        "stt_engine": "faster-whisper",
    },
    {"utterance_id": "s1-0001", "text": "take a left at the lights", "hypotheses": [], "phrases_scored": False},
    {
        "utterance_id": "s1-0002",
        "text": "Marvin.",
        "hypotheses": [{"text": "Marvin.", "logprob": -0.3}, {"text": "Stop.", "logprob": -14.0}],
        "phrases_scored": True,
    },
]


def _dataset(root):
    d = root / "sessions" / "s1"
    d.mkdir(parents=True)
    (d / "session.json").write_text("{}")
    (d / "utterances.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ROWS))
    return root


def test_predict_writes_what_interpret_heard_decides(tmp_path, model_dir):
    ds = _dataset(tmp_path / "ds")
    res = CliRunner().invoke(app, ["corpus", "predict", str(ds), "--model", str(model_dir)])
    assert res.exit_code == 0, res.output
    preds = [json.loads(x) for x in (ds / "predictions" / "predictions.jsonl").read_text().splitlines()]
    assert [p["utterance_id"] for p in preds] == [r["utterance_id"] for r in ROWS]
    from nli_taxonomy.interpreter import Interpreter

    api = Interpreter.from_pretrained(model_dir)
    for row, p in zip(ROWS, preds):
        want = api.interpret_heard(heard_of(row, "test"))
        assert (p["subtype"], p["command"]) == (want.subtype, want.to_dict()["command"])
    table = pq.read_table(ds / "predictions" / "predictions.parquet").to_pylist()
    assert [t["instruction_subtype"] for t in table] == [p["subtype"] or "" for p in preds]
    assert table[0]["text"] == "Start." and "instruction_command" in table[0]


def test_predict_refuses_what_is_not_a_dataset_and_a_foreign_out(tmp_path, model_dir):
    res = CliRunner().invoke(
        app, ["corpus", "predict", str(tmp_path), "--model", str(model_dir), "--out", str(tmp_path / "p")]
    )
    assert res.exit_code == 2 and "no sessions/ folder" in res.output
    ds = _dataset(tmp_path / "ds")
    foreign = tmp_path / "theirs"
    foreign.mkdir()
    (foreign / "data-00000.arrow").write_bytes(b"x")
    res = CliRunner().invoke(app, ["corpus", "predict", str(ds), "--out", str(foreign)])
    assert res.exit_code == 2 and (foreign / "data-00000.arrow").read_bytes() == b"x"


def test_a_row_with_bad_hypotheses_is_named(tmp_path, model_dir):
    ds = _dataset(tmp_path / "ds")
    f = ds / "sessions" / "s1" / "utterances.jsonl"
    f.write_text(json.dumps({"utterance_id": "s1-0000", "text": "x", "hypotheses": [{"text": "x"}]}) + "\n")
    res = CliRunner().invoke(app, ["corpus", "predict", str(ds), "--model", str(model_dir)])
    assert res.exit_code == 2 and "s1-0000" in res.output and "logprob" in res.output
