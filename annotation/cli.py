"""``nli annotate``: label utterances in the browser or the terminal, measure agreement, adjudicate, export.

``nli annotate DATASET`` serves the web app (the same as ``nli annotate serve DATASET``); the other
words are subcommands: ``agreement``, ``adjudicate``, ``export``, ``import``, ``demo``. Heavy
imports (FastAPI, the classifier) happen inside the commands, so ``nli --help`` stays instant.
"""

from __future__ import annotations

import json
import logging
from enum import Enum
from pathlib import Path
from typing import Optional

import typer
from typer.core import TyperGroup

log = logging.getLogger("annotation")


class _ServeByDefault(TyperGroup):
    """A group whose unknown first word is the DATASET of ``serve``: ``nli annotate DATA`` just works."""

    def parse_args(self, ctx, args):
        if args and args[0] not in self.commands and args[0] not in ("--help", "-h"):
            args = ["serve", *args]
        return super().parse_args(ctx, args)


annotate_app = typer.Typer(
    cls=_ServeByDefault,
    name="annotate",
    help="Label utterances with the taxonomy (web app or --tui), then agreement, adjudicate, export, import.\n\n"
    "nli annotate DATASET [OPTIONS] serves the web app (same as: nli annotate serve DATASET).",
    no_args_is_help=True,
    add_completion=False,
)


class OrderChoice(str, Enum):
    dataset = "dataset"
    least_confident = "least-confident"
    random = "random"


class ExportFormat(str, Enum):
    splits = "splits"
    label_studio = "label-studio"
    jsonl = "jsonl"
    csv = "csv"


class ImportFormat(str, Enum):
    auto = "auto"
    label_studio = "label-studio"
    jsonl = "jsonl"
    csv = "csv"


DATASET_HELP = "Utterance dataset folder written by `nli transcribe` (utterances.parquet), or a .jsonl/.csv/.parquet of utterances."
DB_HELP = "Annotation database (SQLite). Default: DATASET/annotations/annotations.sqlite (FILE.annotations.sqlite for a file)."


def _fail(msg: str, code: int = 2) -> typer.Exit:
    typer.secho(f"error: {msg}", err=True, fg=typer.colors.RED)
    return typer.Exit(code)


def _open(dataset: Path, db: Optional[Path], taxonomy: Optional[Path] = None):
    from nli_taxonomy.taxonomy import TaxonomyError, load_taxonomy

    from annotation.dataset import DatasetError, load_utterances
    from annotation.store import AnnotationStore, StoreError

    try:
        tax = load_taxonomy(taxonomy)
        utts = load_utterances(dataset)
        store = AnnotationStore(db or utts.default_db_path(), dataset=str(utts.source))
    except (DatasetError, TaxonomyError, StoreError) as e:
        raise _fail(str(e)) from None
    except Exception as e:  # sqlite3 / IO errors: say which file
        raise _fail(f"{dataset}: {type(e).__name__}: {e}") from None
    return utts, store, tax


def _suggestion_service(store, utts, model: Optional[Path], no_model: bool, transcripts=None):
    from annotation.suggest import InterpreterSuggester, SuggestionService

    transcripts = transcripts if transcripts is not None else store.transcripts()
    items = [(it.item_id, transcripts.get(it.item_id, (it.text, 0))[0]) for it in utts.items]
    if model is not None and not model.exists():
        raise _fail(f"--model {model}: no such folder (a classifier saved with save_pretrained)")
    return SuggestionService(store, items, lambda: InterpreterSuggester(str(model) if model else None), enabled=not no_model)


@annotate_app.command("serve")
def serve(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    host: str = typer.Option("127.0.0.1", help="Address to bind. Non-loopback needs --allow-remote."),
    port: int = typer.Option(8765, min=1, max=65535, help="TCP port."),
    allow_remote: bool = typer.Option(False, "--allow-remote", help="Allow binding to a non-loopback address (no passwords!)."),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
    model: Optional[Path] = typer.Option(None, "--model", help="Classifier folder for suggestions (default: the shipped model)."),
    no_model: bool = typer.Option(False, "--no-model", help="Don't load a classifier; no suggestions."),
    order: OrderChoice = typer.Option(OrderChoice.dataset, help="Default queue order; least-confident = active learning."),
    tui: bool = typer.Option(False, "--tui", help="Label in this terminal (text only) instead of the browser."),
    annotator: Optional[str] = typer.Option(None, help="Your name (--tui; the web app asks for it)."),
    media_root: list[Path] = typer.Option([], "--media-root", help="Extra folder media may be served from (e.g. the session videos)."),
    taxonomy: Optional[Path] = typer.Option(None, help="Taxonomy TOML (default: the shipped one)."),
) -> None:
    """Serve the annotation web app on DATASET (or label in the terminal with --tui)."""
    from annotation.server import RemoteBindError, check_host, serve as run_server
    from annotation.session import AnnotationSession, Order

    if not tui:
        try:
            check_host(host, allow_remote)
        except RemoteBindError as e:
            raise _fail(str(e)) from None
    utts, store, tax = _open(dataset, db, taxonomy)
    if no_model and order is OrderChoice.least_confident:
        typer.secho("note: --order least-confident needs the model's confidences; without --model it is dataset order", fg=typer.colors.YELLOW, err=True)
    sugg = _suggestion_service(store, utts, model, no_model)
    session = AnnotationSession(utts, store, tax, sugg, media_roots=media_root, default_order=Order(order.value))
    if tui:
        from annotation.store import StoreError, check_annotator
        from annotation.tui import run_tui

        name = annotator or typer.prompt("annotator name")
        try:
            name = check_annotator(name)
        except StoreError as e:
            raise _fail(str(e)) from None
        sugg.start(background=False)
        run_tui(session, name, Order(order.value))
        return
    sugg.start(background=True)
    typer.echo(f"annotating {utts.name}: {len(utts)} utterances; open http://{host}:{port}/  (Ctrl+C to stop; every click is saved)")
    typer.echo(f"annotations: {store.path}")
    run_server(session, host, port, allow_remote=allow_remote)


@annotate_app.command("agreement")
def agreement(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    out: Path = typer.Option(Path("reports/annotation"), "--out", help="Folder for agreement.md / .json / .png."),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
    taxonomy: Optional[Path] = typer.Option(None, help="Taxonomy TOML (default: the shipped one)."),
) -> None:
    """Cohen's kappa per pair, Fleiss' kappa, Krippendorff's alpha, per-subtype agreement, disagreements, model vs people."""
    from annotation.agreement import agreement_report, write_agreement_report

    utts, store, tax = _open(dataset, db, taxonomy)
    rep = agreement_report(store, tax, utts)
    paths = write_agreement_report(rep, out)
    o = rep["overall"]
    typer.echo(
        f"{rep['n_items_labeled']} items labeled by {len(rep['annotators'])} annotator(s); {o['n_items_multi_annotated']} by 2+; "
        f"Fleiss' kappa {o['fleiss_kappa']}, Krippendorff's alpha {o['krippendorff_alpha']}; {rep['n_disagreements']} disagreement(s)"
    )
    for p in rep["pairwise"]:
        typer.echo(f"  Cohen's kappa {p['annotators'][0]} / {p['annotators'][1]}: {p['cohen_kappa']} over {p['n_items']} items")
    typer.echo(f"report: {paths['markdown']}")


@annotate_app.command("adjudicate")
def adjudicate(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    annotator: Optional[str] = typer.Option(None, help="Adjudicator name (recorded with each gold label)."),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
    redo: bool = typer.Option(False, "--redo", help="Also revisit items that already have a gold label."),
    taxonomy: Optional[Path] = typer.Option(None, help="Taxonomy TOML (default: the shipped one)."),
) -> None:
    """Choose the gold label for each disagreement in the terminal (the web app has the same view: Disagreements tab)."""
    from annotation.session import AnnotationSession
    from annotation.shortcuts import label_shortcuts
    from annotation.store import StoreError, check_annotator

    utts, store, tax = _open(dataset, db, taxonomy)
    session = AnnotationSession(utts, store, tax)
    name = annotator or typer.prompt("adjudicator name")
    try:
        name = check_annotator(name)
    except StoreError as e:
        raise _fail(str(e)) from None
    keys = label_shortcuts(tax)
    by_key = {k: lab for lab, k in keys.items()}
    todo = [d for d in session.disagreement_views() if redo or d["gold"] is None]
    typer.echo(f"{len(todo)} disagreement(s) to adjudicate. Answer with label keys or ids ('1 e'), a annotator name to take theirs, Enter to skip, q to quit.")
    typer.echo("  " + "  ".join(f"[{keys[s]}] {s}" for s in tax.label_names))
    done = 0
    for d in todo:
        typer.echo(f"\n{d['item_id']}: \u201c{d['text']}\u201d")
        for a, labs in d["labels"].items():
            typer.echo(f"  {a}: {' + '.join(labs)}")
        while True:
            ans = typer.prompt(">", default="", show_default=False).strip()
            if ans in ("", "q"):
                break
            labels = d["labels"].get(ans) or [by_key.get(x, x) for x in ans.replace(",", " ").split()]
            try:
                session.adjudicate(d["item_id"], name, labels, source="cli")
                done += 1
                break
            except ValueError as e:
                typer.secho(f"  ! {e}", fg=typer.colors.RED)
        if ans == "q":
            break
    typer.echo(f"{done} gold label(s) saved")


@annotate_app.command("export")
def export(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    fmt: ExportFormat = typer.Option(ExportFormat.splits, "--format", help="splits: train/validation/test JSONL for `nli train --data`; label-studio: tasks + labeling config; jsonl/csv: every item with its labels."),
    seed: int = typer.Option(0, help="Split seed."),
    validation_fraction: float = typer.Option(0.1, help="Share of each label in the validation split."),
    test_fraction: float = typer.Option(0.1, help="Share of each label in the test split."),
    min_annotators: int = typer.Option(1, help="Unadjudicated items are gold when at least this many people agree."),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
    model: Optional[Path] = typer.Option(None, "--model", help="Classifier for Label Studio predictions (default: the shipped model)."),
    no_model: bool = typer.Option(False, "--no-model", help="Label Studio / plain: no model predictions."),
    media_prefix: str = typer.Option("/data/local-files/?d=", help="Label Studio: prefix of media URLs."),
    taxonomy: Optional[Path] = typer.Option(None, help="Taxonomy TOML (default: the shipped one)."),
) -> None:
    """Export gold labels as training splits, or tasks for Label Studio, or a plain JSONL/CSV."""
    from annotation.export import ExportConfig, export_splits

    utts, store, tax = _open(dataset, db, taxonomy)
    if fmt is ExportFormat.splits:
        try:
            summary = export_splits(store, utts, tax, out, ExportConfig(seed, validation_fraction, test_fraction, min_annotators))
        except ValueError as e:
            raise _fail(str(e), 1) from None
        typer.echo(f"{summary['n_gold']} gold utterances -> {out}: " + ", ".join(f"{k} {v}" for k, v in summary["splits"].items()))
        typer.echo(f"train on them: nli train --data {out}")
        return
    sugg = _suggestion_service(store, utts, model, no_model)
    sugg.start(background=False)
    if not no_model and sugg.status != "ready":
        typer.secho(f"note: no model predictions ({sugg.status})", fg=typer.colors.YELLOW, err=True)
    model_name = getattr(sugg.model, "name", None)
    from annotation.interop import export_label_studio, export_plain

    out.mkdir(parents=True, exist_ok=True)
    if fmt is ExportFormat.label_studio:
        r = export_label_studio(store, utts, tax, out / "label_studio_tasks.json", model=model_name, media_prefix=media_prefix)
        typer.echo(f"{r['n_tasks']} tasks ({r['n_predictions']} with predictions) -> {r['tasks']}; labeling config: {r['label_config']}")
    else:
        r = export_plain(store, utts, out / f"annotations.{fmt.value}", model=model_name)
        typer.echo(f"{r['n_rows']} rows -> {r['path']}")


@annotate_app.command("import")
def import_(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    file: Path = typer.Argument(..., help="Label Studio JSON export, or a JSONL/CSV of labels."),
    fmt: ImportFormat = typer.Option(ImportFormat.auto, "--format", help="auto: .json = Label Studio, .jsonl / .csv = plain."),
    annotator: Optional[str] = typer.Option(None, help="Name for labels that carry no annotator (default: Label Studio user)."),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
    taxonomy: Optional[Path] = typer.Option(None, help="Taxonomy TOML (default: the shipped one)."),
) -> None:
    """Import annotations (Label Studio JSON, or plain JSONL/CSV) into the annotation log; re-importing is a no-op."""
    from annotation.interop import import_label_studio, import_plain

    if not file.is_file():
        raise _fail(f"{file}: no such file")
    utts, store, tax = _open(dataset, db, taxonomy)
    kind = fmt.value
    if kind == "auto":
        kind = {".json": "label-studio", ".jsonl": "jsonl", ".csv": "csv"}.get(file.suffix.lower(), "")
        if not kind:
            raise _fail(f"{file}: cannot tell the format from the extension; pass --format")
    try:
        res = (import_label_studio if kind == "label-studio" else import_plain)(file, store, utts, tax, annotator=annotator)
    except ValueError as e:
        raise _fail(str(e)) from None
    for err in res.errors[:20]:
        typer.secho(f"  ! {err}", fg=typer.colors.RED, err=True)
    if len(res.errors) > 20:
        typer.secho(f"  ! ... {len(res.errors) - 20} more", fg=typer.colors.RED, err=True)
    typer.echo(res.summary())
    if res.errors:
        raise typer.Exit(1)


@annotate_app.command("demo")
def demo(
    out: Path = typer.Option(Path("reports/annotation-demo"), "--out", help="Report folder."),
    seed: int = typer.Option(0, help="Seed for the fixture and the simulated annotators."),
    no_model: bool = typer.Option(False, "--no-model", help="Skip the classifier's suggestions."),
    model: Optional[Path] = typer.Option(None, "--model", help="Classifier folder for suggestions (default: the shipped model)."),
) -> None:
    """End to end on embedded data: fixture dataset, three simulated annotators, agreement, gold export, corpus stats."""
    from annotation.demo import run_demo

    summary = run_demo(out, seed=seed, use_model=not no_model, model_dir=model)
    typer.echo(json.dumps(summary, indent=2))
    typer.echo(f"report: {out / 'README.md'}")


def register(app: typer.Typer) -> None:
    """Add ``nli annotate ...`` and ``nli corpus stats`` to the ``nli`` app."""
    app.add_typer(annotate_app, name="annotate")
    try:
        from corpus import cli as corpus_cli
        from corpus.stats import stats_command

        corpus_cli.app.command("stats")(stats_command)
    except (ImportError, AttributeError) as e:  # corpus.cli not written yet: `nli annotate` still works
        log.debug("nli corpus stats not registered: %s", e)
