"""`nli predict -`: stdin is classified in batches (one encoder call per batch, not per line), results
stream out line by line in input order, byte-identical to the argument form, and a line typed alone
is answered before the end of input."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time

import pytest
from typer.testing import CliRunner

from nli_taxonomy.classifier_cli import PREDICT_CHUNK, stdin_batches
from nli_taxonomy.interpreter import Interpreter
from nli_taxonomy.model import InstructionClassifier

runner = CliRunner()

LINES = [
    "take a left",
    "",
    "great job",
    "stop stop stop",
    "speed up and then turn right",
    "bad",
    "keep going",
    "slow down a little",
    "   ",
    "why did you do that",
    "nice",
    "brake now",
]


def _lines(n: int) -> list[str]:
    """``n`` utterances: the LINES over and over, some with a number so not all are repeats."""
    return [f"{LINES[i % len(LINES)]}" if i % 7 else f"{LINES[i % len(LINES)]} {i}" for i in range(n)]


@pytest.fixture()
def counted(monkeypatch):
    """Counts Interpreter.interpret_batch calls (their sizes) and encoder calls (predict_scores)."""
    calls = {"batches": [], "encoder": 0}
    batch, scores = Interpreter.interpret_batch, InstructionClassifier.predict_scores

    def interpret_batch(self, texts, *a, **k):
        calls["batches"].append(len(texts))
        return batch(self, texts, *a, **k)

    def predict_scores(self, *a, **k):
        calls["encoder"] += 1
        return scores(self, *a, **k)

    monkeypatch.setattr(Interpreter, "interpret_batch", interpret_batch)
    monkeypatch.setattr(InstructionClassifier, "predict_scores", predict_scores)
    return calls


def test_stdin_is_classified_in_batches_not_line_by_line(nli_app, model_dir, counted):
    lines = _lines(200)
    res = runner.invoke(nli_app, ["predict", "-", "--model", str(model_dir)], input="\n".join(lines) + "\n")
    assert res.exit_code == 0, res.output
    out = [json.loads(x) for x in res.stdout.splitlines()]
    assert [d["text"] for d in out] == lines  # every line, in input order
    assert sum(counted["batches"]) == 200 and max(counted["batches"]) <= PREDICT_CHUNK
    # all 200 lines are there at once: one batch, one encoder call (line by line it was 200 of each)
    assert counted["batches"] == [200], counted["batches"]
    assert counted["encoder"] == 1, counted


def test_stdin_output_is_byte_identical_to_the_argument_form(nli_app, model_dir, monkeypatch):
    import nli_taxonomy.classifier_cli as cc

    monkeypatch.setattr(cc, "PREDICT_CHUNK", 64)  # several chunks: their encoder batches must match too
    lines = _lines(150)
    for extra in ([], ["--scores"], ["--threshold", "0"]):
        piped = runner.invoke(
            nli_app, ["predict", "-", "--model", str(model_dir), *extra], input="\n".join(lines) + "\n"
        )
        args = runner.invoke(nli_app, ["predict", "--json", "--model", str(model_dir), *extra, "--", *lines])
        assert piped.exit_code == 0 and args.exit_code == 0, (piped.output, args.output)
        assert piped.stdout_bytes == args.stdout_bytes, extra


def test_crlf_and_a_last_line_without_newline(nli_app, model_dir):
    res = runner.invoke(nli_app, ["predict", "-", "--model", str(model_dir)], input=b"take a left\r\ngreat job")
    assert res.exit_code == 0, res.output
    assert [json.loads(x)["text"] for x in res.stdout.splitlines()] == ["take a left", "great job"]


def _readline(stream, timeout: float) -> bytes:
    """One line of a child's stdout, or b"" when none comes within ``timeout`` seconds."""
    deadline, buf = time.monotonic() + timeout, b""
    while not buf.endswith(b"\n"):
        left = deadline - time.monotonic()
        if left <= 0 or not select.select([stream], [], [], left)[0]:
            return b""
        chunk = os.read(stream.fileno(), 1)
        if not chunk:
            return buf
        buf += chunk
    return buf


@pytest.mark.skipif(sys.platform == "win32", reason="select() on pipes is POSIX")
def test_a_line_typed_alone_is_answered_before_end_of_input(model_dir):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}
    p = subprocess.Popen(
        [sys.executable, "-m", "nli_coach", "predict", "-", "--model", str(model_dir), "--threshold", "0"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    try:
        answers = []
        for text in ("take a left", "great job"):  # stdin stays open: the answer must not wait for EOF
            p.stdin.write(text.encode() + b"\n")
            p.stdin.flush()
            line = _readline(p.stdout, timeout=120)
            died = p.stderr.read().decode(errors="replace") if p.poll() is not None else ""
            assert line, f"no answer to {text!r} while stdin is open; {died or 'still running'}"
            answers.append(json.loads(line))
        assert [a["text"] for a in answers] == ["take a left", "great job"]
        assert answers[0]["subtype"] == "turn_left"
        p.stdin.close()
        assert p.wait(timeout=60) == 0
        assert p.stdout.read() == b""
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


# --------------------------------------------------------------------------- stdin_batches on its own
def test_stdin_batches_keep_order_and_size_limit():
    import io

    # a byte stream that has everything ready: full chunks, aligned like the argument form's
    data = b"".join(f"l{i}\n".encode() for i in range(300))
    batches = list(stdin_batches(io.BytesIO(data), max_batch=64))
    assert [len(b) for b in batches] == [64, 64, 64, 64, 44]
    assert [x for b in batches for x in b] == [f"l{i}".encode() for i in range(300)]
    assert list(stdin_batches(io.BytesIO(b"a\r\n\n\nb\r"))) == [[b"a", b"", b"", b"b"]]
    assert list(stdin_batches(io.BytesIO(b""))) == []
    # any iterable of lines (a text stream): in order, never more than max_batch at once
    batches = list(stdin_batches(iter([f"l{i}\n" for i in range(300)]), max_batch=64))
    assert [x for b in batches for x in b] == [f"l{i}" for i in range(300)]
    assert all(1 <= len(b) <= 64 for b in batches)


def test_stdin_batches_answer_what_is_there_without_waiting_for_more():
    import threading

    gate = threading.Event()

    def slow():
        yield b"first\n"
        gate.wait(30)  # the next line comes only after the first batch was handed out
        yield b"second\n"

    it = stdin_batches(slow())
    assert next(it) == [b"first"]
    gate.set()
    assert next(it) == [b"second"]
    assert list(it) == []


def test_stdin_batches_raise_a_read_error_after_the_lines_before_it():
    def broken():
        yield b"ok\n"
        raise OSError("read failed")

    it = stdin_batches(broken())
    assert next(it) == [b"ok"]
    with pytest.raises(OSError, match="read failed"):
        next(it)
