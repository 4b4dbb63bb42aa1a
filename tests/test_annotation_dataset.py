"""Reading what annotation labels: the pipeline's dataset (parquet / HF) and plain JSONL/CSV, with clear errors."""

from __future__ import annotations

import json

import pytest

from annotation.dataset import DatasetError, load_utterances, resolve_media
from annotation.synthetic import make_fixture_dataset
from corpus.schema import UTTERANCE_COLUMNS


def test_fixture_has_the_pipeline_columns_and_loads(tmp_path):
    import pyarrow.parquet as pq

    ds = make_fixture_dataset(tmp_path / "d", n_sessions=2, per_session=3, save_hf=True)
    assert set(pq.read_schema(ds / "utterances.parquet").names) == set(UTTERANCE_COLUMNS)
    a = load_utterances(ds)
    b = load_utterances(ds / "hf")  # an HF save_to_disk folder without the parquet
    assert [i.item_id for i in a.items] == [i.item_id for i in b.items] and len(a) == 6
    it = a.items[0]
    assert resolve_media([a.root], it.audio_path).suffix == ".wav" and it.training_level
    assert a.default_db_path() == ds / "annotations" / "annotations.sqlite"


def test_plain_jsonl_and_csv(tmp_path):
    j = tmp_path / "u.jsonl"
    j.write_text(
        json.dumps({"id": "a", "text": "take a left"})
        + "\n\n"
        + json.dumps({"text": "stop", "labels": ["stop"]})
        + "\n"
    )
    u = load_utterances(j)
    assert [i.item_id for i in u.items] == ["a", "u00001"] and u.items[1].labels == ("stop",)
    assert u.default_db_path() == tmp_path / "u.jsonl.annotations.sqlite"
    c = tmp_path / "u.csv"
    c.write_text("utterance_id,text,labels\nx,go faster,speed_up|causal\n")
    assert load_utterances(c).items[0].labels == ("speed_up", "causal")


@pytest.mark.parametrize(
    "name,content,msg",
    [
        ("bad.jsonl", '{"text": "ok"}\n{not json\n', r"bad.jsonl:2: not valid JSON"),
        ("nofield.jsonl", '{"id": "a"}\n', r"nofield.jsonl:1: missing required field 'text'"),
        ("dup.jsonl", '{"id": "a", "text": "x"}\n{"id": "a", "text": "y"}\n', "duplicate utterance id 'a'"),
        ("empty.jsonl", "\n", "contains no utterances"),
        ("nocol.csv", "id,words\n1,x\n", "needs a header with a 'text' column"),
        ("num.jsonl", '{"text": "x", "start_s": "soon"}\n', "'start_s' must be a number"),
        ("u.txt", "hello\n", "unsupported file type"),
    ],
)
def test_bad_input_names_the_file_and_problem(tmp_path, name, content, msg):
    f = tmp_path / name
    f.write_text(content)
    with pytest.raises(DatasetError, match=msg):
        load_utterances(f)


def test_missing_path_and_empty_folder(tmp_path):
    with pytest.raises(DatasetError, match="no such file or folder"):
        load_utterances(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no utterances.parquet"):
        load_utterances(tmp_path / "empty")
