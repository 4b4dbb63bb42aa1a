"""``nli train``, ``nli evaluate`` and ``nli predict``: the classifier's command line (Rasa-style).

>>> # nli train --out runs/clf --seed 0
>>> # nli evaluate --model runs/clf --out reports/clf --folds 5
>>> # nli predict "take a left"            |  echo "stop stop" | nli predict -

Heavy libraries (torch, transformers, onnxruntime) load inside the commands, so ``nli --help`` is instant.

This library has no dataset of its own: the app that mounts the commands says what ``--data`` means
when it is not given (:func:`register`'s ``default_data``; ``nli`` passes the shipped instruction corpus).
"""

from __future__ import annotations

import json
import queue
import sys
import threading
from collections.abc import Iterator
from enum import Enum
from pathlib import Path
from typing import List, Optional

import typer

from nli_taxonomy.cli_options import fail, field_option

from nli_taxonomy.atomic import atomic_write_json


class Mode(str, Enum):
    frozen = "frozen"
    finetune = "finetune"


class Backend(str, Enum):
    auto = "auto"
    onnx = "onnx"
    torch = "torch"


TRAIN_ARGS = "nli_taxonomy.training:TrainingArguments"
"""where ``nli train``'s option defaults and help texts come from"""
_DATA_DEFAULT = "(default: the app's dataset; in `nli`, the shipped instruction corpus)"


def train(
    out: Path = typer.Option(
        Path("runs/classifier"), "--out", "-o", help="Model directory to write (config.json + head.safetensors)."
    ),
    data: Optional[str] = typer.Option(
        None, "--data", help=f"Labelled data: corpus folder, .jsonl, .csv or HF dataset folder {_DATA_DEFAULT}."
    ),
    encoder: str = field_option(TRAIN_ARGS, "encoder", "--encoder"),
    mode: Mode = field_option(TRAIN_ARGS, "mode", "--mode", enum=Mode),
    epochs: Optional[int] = field_option(TRAIN_ARGS, "epochs", "--epochs"),
    lr: Optional[float] = field_option(TRAIN_ARGS, "lr", "--lr"),
    encoder_lr: float = field_option(
        TRAIN_ARGS, "encoder_lr", "--encoder-lr", help="Encoder learning rate (finetune)."
    ),
    batch_size: int = field_option(TRAIN_ARGS, "batch_size", "--batch-size", help="Utterances per MLP update."),
    patience: Optional[int] = field_option(TRAIN_ARGS, "patience", "--patience"),
    class_weights: bool = field_option(TRAIN_ARGS, "class_weights", "--class-weights/--no-class-weights"),
    seed: int = field_option(TRAIN_ARGS, "seed", "--seed", help="Seeds initialisation, shuffling and dropout."),
    log_every: Optional[int] = field_option(TRAIN_ARGS, "log_every", "--log-every"),
    min_coverage: float = field_option(TRAIN_ARGS, "min_coverage", "--min-coverage"),
    pool_layers: Optional[str] = field_option(
        TRAIN_ARGS,
        "pool_layers",
        "--pool-layers",
        default=None,
        help="Comma-separated encoder layers whose mean pools are concatenated (default 1,2,3,4,5,6; 0 = embeddings, "
        "-1 = last).",
    ),
    dropout: float = field_option(TRAIN_ARGS, "dropout", "--dropout"),
    ensemble: Optional[int] = field_option(TRAIN_ARGS, "ensemble", "--ensemble"),
) -> None:
    """Train the BERT + MLP instruction classifier (early stopping on the validation split)."""
    from nli_taxonomy.data import DataError, load_labeled_splits
    from nli_taxonomy.encoder import EncoderError
    from nli_taxonomy.taxonomy import load_taxonomy
    from nli_taxonomy.outdir import ForeignOutputError, check_output, claim_output
    from nli_taxonomy.training import TrainingArguments, train_classifier

    try:
        check_output(out, "nli train")  # before the minutes of training, not after
        extra = {}
        if pool_layers is not None:
            try:
                extra["pool_layers"] = [int(x) for x in pool_layers.split(",") if x.strip()]
            except ValueError:
                raise ValueError(f"--pool-layers must be comma-separated integers, got {pool_layers!r}") from None
        args = TrainingArguments(
            encoder=encoder,
            mode=mode.value,
            epochs=epochs,
            lr=lr,
            encoder_lr=encoder_lr,
            batch_size=batch_size,
            patience=patience,
            class_weights=class_weights,
            seed=seed,
            log_every=log_every,
            min_coverage=min_coverage,
            dropout=dropout,
            ensemble=ensemble,
            **extra,
        )
        tax = load_taxonomy()
        splits = load_labeled_splits(data, tax)
    except (ValueError, DataError) as e:  # ForeignOutputError is a ValueError
        raise fail(str(e)) from None
    missing = [s for s in ("train", "validation") if s not in splits]
    if missing:
        raise fail(f"{data}: needs train and validation splits for training, missing {missing} (found {list(splits)})")
    typer.echo(
        f"training {args.mode} classifier on {len(splits['train'])} utterances "
        f"(validation {len(splits['validation'])}), encoder {encoder}, seed {seed}",
        err=True,
    )
    try:
        clf, res = train_classifier(splits["train"], splits["validation"], tax, args)
    except EncoderError as e:
        raise fail(str(e)) from None
    clf.config.metrics["data"] = _portable_path(data)
    try:
        claim_output(out, "nli train")
    except ForeignOutputError as e:
        raise fail(str(e)) from None
    clf.save_pretrained(out)
    atomic_write_json(out / "history.json", [vars(e) for e in res.history], indent=1)
    typer.echo(
        f"best epoch {res.best_epoch}/{res.epochs_run}: val_accuracy {res.val_accuracy:.4f}"
        + (
            f" (heads {', '.join(f'{a:.4f}' for a in res.member_val_accuracy)})"
            if len(res.member_val_accuracy) > 1
            else ""
        )
        + f"; abstain below {clf.config.threshold:.2f} (margin {clf.config.margin:.2f}); "
        f"embed {res.embed_seconds:.1f}s + train {res.train_seconds:.1f}s",
        err=True,
    )
    typer.echo(str(out))


def evaluate(
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Model directory (default: the shipped model)."),
    data: Optional[str] = typer.Option(None, "--data", help=f"Labelled data {_DATA_DEFAULT}."),
    baseline_train: Optional[str] = typer.Option(
        None,
        "--baseline-train",
        help=f"Where the TF-IDF baseline learns when --data has no train split {_DATA_DEFAULT}.",
    ),
    split: str = typer.Option("test", "--split", help="Split to score (a single file is scored whole)."),
    folds: int = typer.Option(
        0, "--folds", help="K >= 2: add K-fold cross-validation on train+validation (retrains per fold)."
    ),
    fold_heads: Optional[int] = typer.Option(
        None, "--fold-heads", help="MLP heads per CV fold model (default: as many as the model has; fewer = faster CV)."
    ),
    out: Path = typer.Option(
        Path("reports/classifier"), "--out", "-o", help="Report folder (REPORT.md, report.json, PNGs)."
    ),
    baselines: bool = typer.Option(True, "--baselines/--no-baselines", help="Also score TF-IDF+LR and keyword rules."),
    n_boot: int = typer.Option(1000, "--n-boot", help="Bootstrap resamples for the 95% intervals."),
    seed: int = typer.Option(0, "--seed"),
    backend: Backend = typer.Option(Backend.auto, "--backend", help="Encoder runtime for the model."),
) -> None:
    """Evaluate a classifier (and baselines) on a labelled split; write a Markdown/JSON/PNG report."""
    from nli_taxonomy.data import DataError
    from nli_taxonomy.harness import run_evaluation
    from nli_taxonomy.model import ModelLoadError
    from nli_taxonomy.outdir import ForeignOutputError, check_output, claim_output
    from nli_taxonomy.report import write_report

    if folds == 1 or folds < 0:
        raise fail(f"--folds must be 0 (off) or >= 2, got {folds}")
    if fold_heads is not None and fold_heads < 1:
        raise fail(f"--fold-heads must be >= 1, got {fold_heads}")
    try:
        check_output(out, "nli evaluate")
        report = run_evaluation(
            model,
            data,
            split,
            folds=folds,
            fold_heads=fold_heads,
            baselines=baselines,
            baseline_train=baseline_train,
            n_boot=n_boot,
            seed=seed,
            backend=backend.value,
        )
    except (ModelLoadError, DataError, ValueError) as e:
        raise fail(str(e)) from None
    invoked_as_cli = bool(sys.argv) and Path(sys.argv[0]).name in ("nli", "cli.py", "__main__.py")
    report["command"] = " ".join(["nli", *sys.argv[1:]]) if invoked_as_cli else None
    report["config"] = {
        "model": str(model) if model else None,
        "data": data,
        "baseline_train": baseline_train,
        "split": split,
        "folds": folds,
        "fold_heads": fold_heads,
        "baselines": baselines,
        "n_boot": n_boot,
        "seed": seed,
        "backend": backend.value,
    }
    try:
        claim_output(out, "nli evaluate")
    except ForeignOutputError as e:
        raise fail(str(e)) from None
    md = write_report(report, out)
    for name, r in report["results"].items():
        typer.echo(
            f"{name:>14}: accuracy {r['accuracy']:.4f} [{r['accuracy_ci95'][0]:.3f}, {r['accuracy_ci95'][1]:.3f}]  "
            f"macro-F1 {r['macro_f1']:.4f}  command {r['command_accuracy']:.4f}",
            err=True,
        )
    if "cv" in report:
        for name, c in report["cv"]["models"].items():
            s = c["summary"]["accuracy"]
            typer.echo(f"{name:>14}: {folds}-fold CV accuracy {s['mean']:.4f} ± {s['std']:.4f}", err=True)
    typer.echo(str(md))


def predict(
    texts: List[str] = typer.Argument(..., help="Utterances, or '-' to read one per line from stdin (JSON lines out)."),
    model: Optional[Path] = typer.Option(None, "--model", "-m", help="Model directory (default: the shipped model)."),
    as_json: bool = typer.Option(False, "--json", help="One JSON object per utterance (always on with '-')."),
    scores: bool = typer.Option(False, "--scores", help="Include every subtype's probability."),
    profile: Optional[str] = typer.Option(None, "--profile", help="Taxonomy environment profile, e.g. racetrack."),
    threshold: Optional[float] = typer.Option(None, "--threshold", help="Abstention threshold (default: the model's)."),
    margin: Optional[float] = typer.Option(None, "--margin", help="Abstention margin (default: the model's)."),
    backend: Backend = typer.Option(Backend.auto, "--backend"),
    int8: bool = typer.Option(
        False, "--int8", help="ONNX encoder with int8 weights: ~2x faster, ~0.5 point less accurate."
    ),
) -> None:
    """Interpret utterances: type, subtype, confidence and the command for the agent."""
    from nli_taxonomy.interpreter import Interpreter
    from nli_taxonomy.model import ModelLoadError
    from nli_taxonomy.taxonomy import TaxonomyError

    try:
        it = Interpreter.from_pretrained(
            model, profile=profile, threshold=threshold, margin=margin, backend=backend.value, quantize=int8
        )
    except (ModelLoadError, TaxonomyError, ValueError) as e:
        raise fail(str(e)) from None
    stream = texts == ["-"]
    if stream:
        # Stream: one line in, one JSON object out, in input order, so a live pipe gets answers as it
        # speaks. Lines are classified in batches of what has arrived (stdin_batches: one interpret_batch
        # call per batch, not per line, so a file piped in runs as fast as the same lines given as
        # arguments), and each batch is written and flushed as soon as it is done: a person typing one
        # line gets its answer at once. Bytes, not text: a line that is not UTF-8 becomes a
        # "binary input" no-op, not a crash.
        stdin = getattr(sys.stdin, "buffer", None)
        for batch in stdin_batches(stdin if stdin is not None else sys.stdin, PREDICT_CHUNK):
            out = []
            for ins in it.interpret_batch(batch):
                d = ins.to_dict()
                if not scores:
                    d.pop("scores", None)
                out.append(json.dumps(d) + "\n")
            sys.stdout.write("".join(out))
            sys.stdout.flush()
        return
    if as_json:
        for chunk in chunks(
            texts, PREDICT_CHUNK
        ):  # the chunks stdin uses: the same encoder batches, the same bytes out
            out = []
            for ins in it.interpret_batch(chunk):
                d = ins.to_dict()
                if not scores:
                    d.pop("scores", None)
                out.append(json.dumps(d) + "\n")
            typer.echo("".join(out), nl=False)
        return
    results = [ins for chunk in chunks(texts, PREDICT_CHUNK) for ins in it.interpret_batch(chunk)]
    from rich.console import Console
    from rich.table import Table

    table = Table(show_header=True, header_style="bold")
    for col in ("utterance", "type", "subtype", "confidence", "labels", "command"):
        table.add_column(col)
    for ins in results:
        table.add_row(
            ins.text if len(ins.text) < 80 else ins.text[:77] + "...",
            ins.type or "-",
            ins.subtype or "-",
            f"{ins.confidence:.2f}",
            ", ".join(ins.labels) or "-",
            _describe(it, ins),
        )
    Console().print(table)


PREDICT_CHUNK = 512  # utterances per Interpreter.interpret_batch call, from stdin and from arguments alike
_EOF = object()


def stdin_batches(f, max_batch: int = PREDICT_CHUNK, poll_s: float = 0.001) -> Iterator[list]:
    """The lines of ``f`` (end of line stripped), in order, in batches of what has arrived.

    A reader thread reads ``f`` as data comes (``read1``: whatever the pipe holds) and queues its lines.
    A batch takes the queued lines up to the next multiple of ``max_batch`` lines, and ends early
    only when the reader is waiting for more input: a line typed alone is a batch of one, answered at
    once (not at EOF), while a file or a fast pipe gives the same full, aligned chunks as the argument
    form (:func:`chunks`), hence the same encoder batches and byte-identical output.
    """
    q: queue.Queue = queue.Queue(maxsize=max(2 * max_batch, 1))  # bounded: an endless pipe is read as it is used
    idle = threading.Event()  # the reader is blocked waiting for input: nothing more is ready

    def read() -> None:
        try:
            read1 = getattr(f, "read1", None)
            if read1 is None:  # a text stream (or any iterable of lines)
                it = iter(f)
                while True:
                    idle.set()
                    line = next(it, None)
                    idle.clear()
                    if line is None:
                        break
                    q.put(line.rstrip(b"\r\n") if isinstance(line, bytes) else line.rstrip("\r\n"))
            else:
                rest = b""
                while True:
                    idle.set()
                    data = read1(1 << 16)
                    idle.clear()
                    if not data:
                        break
                    *lines, rest = (rest + data).split(b"\n")
                    for line in lines:
                        q.put(line.rstrip(b"\r\n"))
                if rest:  # the last line, without a newline
                    q.put(rest.rstrip(b"\r\n"))
        except BaseException as e:  # noqa: BLE001  (handed to the consumer, which re-raises it)
            q.put(_ReadError(e))
        q.put(_EOF)

    threading.Thread(target=read, name="nli-predict-stdin", daemon=True).start()
    done = 0
    while True:
        item = q.get()  # the first line of a batch: wait for it as long as it takes
        batch: list = []
        limit = max_batch - done % max_batch
        while item is not _EOF and not isinstance(item, _ReadError):
            batch.append(item)
            if len(batch) >= limit:
                break
            item = None
            while item is None:
                try:
                    item = q.get(timeout=poll_s)
                except queue.Empty:
                    if idle.is_set() and q.empty():  # no more input ready: answer what there is
                        break
            if item is None:
                break
        else:  # end of input (or a read error, raised once the lines before it are answered)
            if batch:
                yield batch
            if isinstance(item, _ReadError):
                raise item.error
            return
        done += len(batch)
        yield batch


def chunks(items: list, size: int = PREDICT_CHUNK) -> Iterator[list]:
    """``items`` in consecutive chunks of ``size`` (the last one shorter)."""
    for i in range(0, len(items), size):
        yield items[i : i + size]


class _ReadError:
    def __init__(self, error: BaseException) -> None:
        self.error = error


def _describe(it, ins) -> str:
    c = ins.command
    if c.kind == "noop":
        return f"no-op: {c.reason}"
    first = it.taxonomy.subtype(ins.subtype).implementation.describe()
    later = [_describe_override(c) for c in ins.then]
    return " ; then ".join([first, *later])


def _describe_override(c) -> str:
    from nli_taxonomy.taxonomy import Implementation

    return Implementation(
        steer=c.steer, throttle_delta=c.throttle_delta, brake=c.brake, duration_s=c.duration_s
    ).describe()


def _portable_path(path: str | Path) -> str:
    """``path`` relative to the working directory when it lies inside it (a model's config then names
    no machine's folders), else absolute."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def register(app: typer.Typer, *, default_data: str | Path | None = None) -> None:
    """Add ``train``, ``evaluate`` and ``predict`` to ``app``.

    ``default_data`` is the dataset ``--data`` (and ``--baseline-train``) mean when not given, supplied
    by the application (``nli``: the shipped instruction corpus); without it ``--data`` is required.
    """
    data_defaults = (
        {}
        if default_data is None
        else {"context_settings": {"default_map": {"data": str(default_data), "baseline_train": str(default_data)}}}
    )
    app.command("train", **data_defaults)(train)
    app.command("evaluate", **data_defaults)(evaluate)
    app.command("predict")(predict)
