"""`nli train`, `nli evaluate`, `nli predict` end to end on a tiny BERT (the real commands, through Typer)."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
import torch  # noqa: F401  (a core dependency: a broken install fails here, it does not skip)
from typer.testing import CliRunner

from nli_taxonomy import load_taxonomy
from nli_taxonomy.tiny import fixture_examples, make_tiny_bert

TAX = load_taxonomy()
runner = CliRunner()


@pytest.fixture(scope="module")
def env(tmp_path_factory, nli_app):
    root = tmp_path_factory.mktemp("cli")
    mp = pytest.MonkeyPatch()
    mp.setenv("NLI_COACH_CACHE", str(root / "cache"))
    enc = make_tiny_bert(root / "bert")
    data = root / "data"
    data.mkdir()
    ex = fixture_examples(TAX)
    rows = "".join(
        json.dumps({"text": t, "labels": list(l), "label": p}) + "\n" for t, l, p in zip(ex.texts, ex.labels, ex.label)
    )
    for split in ("train", "validation", "test"):
        (data / f"{split}.jsonl").write_text(rows)
    res = runner.invoke(
        nli_app,
        [
            "train",
            "--data",
            str(data),
            "--encoder",
            str(enc),
            "--out",
            str(root / "model"),
            "--epochs",
            "200",
            "--lr",
            "0.01",
            "--patience",
            "200",
            "--batch-size",
            "8",
            "--seed",
            "0",
            "--min-coverage",
            "1.0",
            "--pool-layers",
            "1,2",
        ],
    )
    assert res.exit_code == 0, res.output
    yield {
        "root": root,
        "model": root / "model",
        "data": data,
        "train_output": res.output,
        "train_stderr": res.stderr,
        "train_stdout": res.stdout,
        "app": nli_app,
    }
    mp.undo()


def test_train_writes_model_and_config_with_seed(env):
    cfg = json.loads((env["model"] / "config.json").read_text())
    assert cfg["seed"] == 0 and cfg["training"]["epochs"] == 200 and cfg["label_names"] == TAX.label_names
    assert (env["model"] / "head.safetensors").is_file() and (env["model"] / "history.json").is_file()
    assert "val_acc" in env["train_output"] and "best epoch" in env["train_output"]


def test_train_prints_epoch_loss_accuracy_and_eta_on_stderr(env):
    """Piped (make demo, a log), training still says how far it is: an epoch line with the losses, the
    validation accuracy, the time per epoch and the time left; the model path alone goes to stdout."""
    err = env["train_stderr"]
    for head in range(4):  # the default ensemble: four heads, each saying how far it is, then that it is done
        lines = [x for x in err.splitlines() if x.startswith(f"head {head}  epoch ")]
        assert lines and lines[0].startswith(f"head {head}  epoch   1/200"), err
        assert {"epoch  10/200", "epoch  20/200"} <= {x[8:21] for x in lines}  # every --log-every (10) epochs
        for x in lines:
            assert re.search(r"train_loss \d\.\d{4}  val_loss \d\.\d{4}  val_acc \d\.\d{4}", x), x
            assert re.search(r"\[\d+\.\d\d s/epoch, \S+ elapsed, eta \S+\]$", x), x
        assert re.search(rf"^head {head} of 4 done: best epoch \d+/\d+, val_acc \d\.\d{{4}}, \S+$", err, re.M), err
    assert "epoch" not in env["train_stdout"]  # stdout: the model folder alone


def test_predict_stdin_writes_one_json_object_per_line(env):
    lines = [b"take a left", b"", b"great job", b"stop stop stop", b"\xff\xfe not utf-8"]
    res = runner.invoke(
        env["app"], ["predict", "-", "--model", str(env["model"]), "--threshold", "0"], input=b"\n".join(lines) + b"\n"
    )
    assert res.exit_code == 0, res.output
    out = [json.loads(x) for x in res.stdout.strip().splitlines()]
    assert len(out) == 5
    assert out[4]["subtype"] is None and "binary input" in out[4]["command"]["reason"]
    out = out[:4]
    for d in out:
        assert {"type", "subtype", "confidence", "command", "labels", "text"} <= set(d)
    assert [d["subtype"] for d in out] == ["turn_left", None, "great", "stop"]
    assert (
        out[0]["command"]["kind"] == "action"
        and out[0]["command"]["steer"] == TAX.subtype("turn_left").implementation.steer
    )
    assert out[1]["command"] == {"kind": "noop", "reason": "empty input"}
    assert out[2]["command"] == {"kind": "reward", "reward": TAX.subtype("great").implementation.reward}


def test_predict_pretty_and_json(env):
    res = runner.invoke(env["app"], ["predict", "take a right", "--model", str(env["model"]), "--threshold", "0"])
    assert res.exit_code == 0, res.output
    assert "turn_right" in res.output and "steer = 0.2" in res.output
    res = runner.invoke(env["app"], ["predict", "take a right", "--json", "--scores", "--model", str(env["model"])])
    d = json.loads(res.stdout)
    assert d["subtype"] == "turn_right" and set(d["scores"]) == set(TAX.label_names)
    res = runner.invoke(
        env["app"], ["predict", "take a right", "--json", "--int8", "--model", str(env["model"]), "--threshold", "0"]
    )
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["subtype"] == "turn_right"


def test_evaluate_writes_report(env):
    out = env["root"] / "report"
    res = runner.invoke(
        env["app"],
        [
            "evaluate",
            "--model",
            str(env["model"]),
            "--data",
            str(env["data"]),
            "--out",
            str(out),
            "--folds",
            "2",
            "--n-boot",
            "50",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "accuracy 1.0000" in res.output and "2-fold CV" in res.output
    # what it is doing, on stderr: the stages, then each CV fold as it ends, with the time left
    assert "evaluate: scoring bert_mlp on test" in res.stderr
    assert "cv bert_mlp fold 1/2: training on" in res.stderr
    assert re.search(r"cv bert_mlp fold 1/2: accuracy \d\.\d{4}, \S+; eta \S+", res.stderr), res.stderr
    assert re.search(r"cv tfidf_logreg fold 2/2: accuracy \d\.\d{4}, \S+$", res.stderr, re.M), res.stderr
    md = (out / "REPORT.md").read_text()
    assert "| bert_mlp | 100.0%" in md and (out / "confusion_matrix.png").is_file()
    one_file = runner.invoke(
        env["app"],
        [
            "evaluate",
            "--model",
            str(env["model"]),
            "--data",
            str(env["data"] / "test.jsonl"),
            "--out",
            str(out / "file"),
            "--no-baselines",
            "--n-boot",
            "20",
        ],
    )
    assert one_file.exit_code == 0, one_file.output


def test_errors_exit_nonzero_with_the_file_named(env, tmp_path):
    res = runner.invoke(env["app"], ["predict", "hi", "--model", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "model directory not found" in res.output
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "config.json").write_text("{")
    res = runner.invoke(env["app"], ["predict", "hi", "--model", str(tmp_path / "broken")])
    assert res.exit_code == 2 and "config.json: corrupt JSON" in res.output
    res = runner.invoke(env["app"], ["train", "--data", str(tmp_path / "none.jsonl"), "--out", str(tmp_path / "m")])
    assert res.exit_code == 2 and "no such file" in res.output
    res = runner.invoke(
        env["app"], ["evaluate", "--model", str(env["model"]), "--data", str(env["data"]), "--folds", "1"]
    )
    assert res.exit_code == 2 and "--folds must be" in res.output


def test_classifier_cli_import_stays_light():
    code = "import sys, nli_taxonomy.classifier_cli, nli_taxonomy.interpreter; print(any(m in sys.modules for m in ('torch', 'transformers', 'onnxruntime')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
