"""``nli annotate``: label utterances in the browser or the terminal, measure agreement, adjudicate, export.

``nli annotate DATASET`` serves the web app (the same as ``nli annotate serve DATASET``); the other
words are subcommands: ``agreement``, ``adjudicate``, ``export``, ``import``, ``demo``, and ``users``
(team mode's annotator tokens: ``users add``, ``users list``, ``users remove``). This part also
adds ``nli corpus stats`` to the corpus sub-app: on an utterance dataset it counts the gold labels of the
annotation log, which the corpus part (a floor below) cannot read. Heavy imports (FastAPI, the
classifier) happen inside the commands, so ``nli --help`` stays instant.
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Optional

import typer
from typer.core import TyperGroup

from corpus import cli as corpus_cli
from nli_taxonomy.cli_options import fail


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


def _claim(out: Path, command: str, check_only: bool = False) -> None:
    """Refuse an ``--out`` that nli-coach did not write (exit 2); ``check_only``: before the input is read."""
    from nli_taxonomy.outdir import ForeignOutputError, check_output, claim_output

    try:
        (check_output if check_only else claim_output)(out, command)
    except ForeignOutputError as e:
        typer.secho(f"error: {e}", err=True, fg=typer.colors.RED)
        raise typer.Exit(2) from None


def _open(dataset: Path, db: Optional[Path], taxonomy: Optional[Path] = None):
    from nli_taxonomy.taxonomy import TaxonomyError, load_taxonomy

    from annotation.dataset import DatasetError, load_utterances
    from annotation.store import AnnotationStore, StoreError

    try:
        tax = load_taxonomy(taxonomy)
        utts = load_utterances(dataset)
    except (DatasetError, TaxonomyError) as e:
        raise fail(str(e)) from None
    except Exception as e:  # IO errors: say which file
        raise fail(f"{dataset}: {type(e).__name__}: {e}") from None
    db_path = db or utts.default_db_path()
    try:
        store = AnnotationStore(db_path, dataset=str(utts.source))
    except StoreError as e:  # names the database file and the problem
        raise fail(str(e)) from None
    except Exception as e:
        raise fail(f"annotation database {db_path}: {type(e).__name__}: {e}") from None
    return utts, store, tax


def _db_path(dataset: Path, db: Optional[Path]) -> Path:
    """The annotation database of DATASET (or --db), without opening or creating anything."""
    if db is not None:
        return db
    from annotation.dataset import DatasetError, load_utterances

    try:
        return load_utterances(dataset).default_db_path()
    except DatasetError as e:
        raise fail(str(e)) from None


def _suggestion_service(store, utts, model: Optional[Path], no_model: bool, transcripts=None):
    from annotation.suggest import InterpreterSuggester, SuggestionService

    transcripts = transcripts if transcripts is not None else store.transcripts()
    items = [(it.item_id, transcripts.get(it.item_id, (it.text, 0))[0]) for it in utts.items]
    if model is not None and not model.exists():
        raise fail(f"--model {model}: no such folder (a classifier saved with save_pretrained)")
    return SuggestionService(
        store, items, lambda: InterpreterSuggester(str(model) if model else None), enabled=not no_model
    )


@annotate_app.command("serve")
def serve(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    host: str = typer.Option(
        "127.0.0.1",
        help="Address to bind. A non-loopback address (e.g. 0.0.0.0) serves in team mode: annotator tokens.",
    ),
    port: int = typer.Option(8765, min=1, max=65535, help="TCP port."),
    team: bool = typer.Option(
        False,
        "--team",
        help="Team mode on any address: each annotator logs in with their token "
        "(`nli annotate users add DATASET NAME`) and every label is recorded under the token's name.",
    ),
    allow_remote: bool = typer.Option(
        False, "--allow-remote", help="Same as --team (a non-loopback address is never served without tokens)."
    ),
    allowed_host: list[str] = typer.Option(
        [],
        "--allowed-host",
        help="Team mode: another name the server is reached by "
        "(reverse proxy, DNS name). Any other Host gets 421 (DNS-rebinding protection).",
    ),
    max_body_kb: int = typer.Option(
        1000, "--max-body-kb", min=1, help="Largest request body accepted, in kB (1 kB = 1000 bytes); larger: 413."
    ),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
    model: Optional[Path] = typer.Option(
        None, "--model", help="Classifier folder for suggestions (default: the shipped model)."
    ),
    no_model: bool = typer.Option(False, "--no-model", help="Don't load a classifier; no suggestions."),
    order: OrderChoice = typer.Option(
        OrderChoice.dataset, help="Default queue order; least-confident = active learning."
    ),
    tui: bool = typer.Option(False, "--tui", help="Label in this terminal (text only) instead of the browser."),
    annotator: Optional[str] = typer.Option(None, help="Your name (--tui; the web app asks for it)."),
    media_root: list[Path] = typer.Option(
        [], "--media-root", help="Extra folder media may be served from (e.g. the session videos)."
    ),
    taxonomy: Optional[Path] = typer.Option(None, help="Taxonomy TOML (default: the shipped one)."),
) -> None:
    """Serve the annotation web app on DATASET (or label in the terminal with --tui)."""
    from annotation.server import (
        BindError,
        RemoteBindError,
        ServerSecurity,
        bind_socket,
        check_host,
        display_url,
        is_loopback,
    )
    from annotation.server import serve as run_server
    from annotation.session import AnnotationSession, Order

    team_mode = False
    if not tui:
        try:
            host = check_host(host, allow_remote=True)  # normalised ([::1] -> ::1) or refused as malformed
            team_mode = team or allow_remote or not is_loopback(host)
        except RemoteBindError as e:
            raise fail(str(e)) from None
        if allowed_host and not team_mode:
            raise fail(
                "--allowed-host makes the app reachable under other names: it needs team mode (--team, with annotator "
                "tokens from `nli annotate users add DATASET NAME`)"
            )
        if team_mode:  # refuse before creating anything when nobody could log in
            from annotation.users import UserStore

            db_path = _db_path(dataset, db)
            if UserStore.count_in(db_path) == 0:
                how = f"`nli annotate users add {dataset} NAME`" + (f" --db {db}" if db else "")
                if is_loopback(host):
                    raise fail(
                        f"team mode (--team / --allow-remote) needs annotator tokens and {db_path} has none: create one per "
                        f"annotator with {how} (it prints the token once)"
                    )
                try:
                    check_host(host)
                except RemoteBindError as e:
                    raise fail(str(e).replace("`nli annotate users add DATASET NAME`", how)) from None
    utts, store, tax = _open(dataset, db, taxonomy)
    if no_model and order is OrderChoice.least_confident:
        typer.secho(
            "note: --order least-confident needs the model's confidences; without --model it is dataset order",
            fg=typer.colors.YELLOW,
            err=True,
        )
    if tui:
        sugg = _suggestion_service(store, utts, model, no_model)
        session = AnnotationSession(utts, store, tax, sugg, media_roots=media_root, default_order=Order(order.value))
        from annotation.store import StoreError, check_annotator
        from annotation.tui import run_tui

        name = annotator or typer.prompt("annotator name")
        try:
            name = check_annotator(name)
        except StoreError as e:
            raise fail(str(e)) from None
        sugg.start(background=False)
        run_tui(session, name, Order(order.value))
        return
    from annotation.users import UserError, UserStore

    try:
        users = UserStore(store.path) if team_mode else None
        security = ServerSecurity(
            bind_host=host, port=port, users=users, allowed_hosts=tuple(allowed_host), max_body_bytes=max_body_kb * 1000
        )
    except (UserError, ValueError) as e:
        raise fail(str(e)) from None
    try:
        sock = bind_socket(host, port)  # before anything is printed: a port in use is the only message
    except BindError as e:
        raise fail(e.strerror) from None
    sugg = _suggestion_service(store, utts, model, no_model)
    session = AnnotationSession(utts, store, tax, sugg, media_roots=media_root, default_order=Order(order.value))
    sugg.start(background=True)
    url = display_url(host, port)

    def ready() -> None:
        typer.echo(
            f"annotating {utts.name}: {len(utts)} utterances; open {url}  (Ctrl+C to stop; every click is saved)"
        )
        if users is not None:
            typer.echo(
                f"team mode: {len(users)} annotator token(s); each annotator logs in with their own "
                f"(`nli annotate users add {dataset} NAME` makes one)"
            )
        else:
            n = UserStore.count_in(store.path)
            if n:
                typer.secho(
                    f"note: {n} annotator token(s) exist but this server is single-user (loopback, no login); "
                    "pass --team to require them",
                    fg=typer.colors.YELLOW,
                    err=True,
                )
        typer.echo(f"annotations: {store.path}")

    run_server(session, host, port, security=security, sock=sock, on_ready=ready)


users_app = typer.Typer(
    name="users",
    help="Team mode's annotators: one login token each, stored hashed in the annotation database.\n\n"
    "nli annotate users add DATASET NAME prints NAME's token once; a non-loopback --host (or --team) then requires it.",
    no_args_is_help=True,
    add_completion=False,
)
annotate_app.add_typer(users_app, name="users")


def _users(dataset: Path, db: Optional[Path]):
    from annotation.store import AnnotationStore, StoreError
    from annotation.users import UserError, UserStore

    path = _db_path(dataset, db)
    try:
        AnnotationStore(path).close()  # a garbage --db is named here, not as a users problem
        return UserStore(path)
    except (StoreError, UserError) as e:
        raise fail(str(e)) from None


@users_app.command("add")
def users_add(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    name: str = typer.Argument(..., help="The annotator's name (recorded with each of their labels)."),
    replace: bool = typer.Option(
        False, "--replace", help="NAME already has a token: make a new one (the old one stops working)."
    ),
    role: str = typer.Option(
        "annotator", "--role", help="annotator (labels items) or adjudicator (also decides gold on disagreements)."
    ),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
) -> None:
    """Create an annotator's token and print it once (only a salted hash is stored)."""
    from annotation.users import UserError, check_role

    try:
        check_role(role)  # before the database is touched
    except UserError as e:
        raise fail(f"--role: {e}") from None
    users = _users(dataset, db)
    try:
        token = users.add(name, replace=replace, role=role)
    except UserError as e:
        raise fail(str(e)) from None
    name = name.strip()
    typer.echo(f"{role} {name!r}: token {'replaced' if replace else 'created'} in {users.path}")
    typer.echo(f"token (shown once: give it to {name} privately): {token}")
    typer.echo(
        f"{name} opens the app and pastes it in the login box, or opens http://HOST:PORT/#token=<the token> once; "
        "scripts send the header 'Authorization: Bearer <the token>'."
    )
    typer.echo(
        f"serve in team mode: nli annotate {dataset} --host 0.0.0.0   (or --team on 127.0.0.1 behind a proxy / SSH tunnel)"
    )


@users_app.command("list")
def users_list(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
) -> None:
    """The annotators that have a token (the tokens themselves are not stored)."""
    users = _users(dataset, db)
    rows = users.list()
    if not rows:
        typer.echo(f"no annotator tokens in {users.path}; add one with `nli annotate users add {dataset} NAME`")
        return
    typer.echo(f"{len(rows)} annotator(s) in {users.path}:")
    for r in rows:
        typer.echo(f"  {r['name']}  {r['role']}  (key id {r['key_id']}, created {r['created_at']})")


@users_app.command("remove")
def users_remove(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    name: str = typer.Argument(..., help="The annotator whose token stops working (their labels stay)."),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
) -> None:
    """Remove an annotator's token: a running server refuses it from the next request. Their labels stay in the log."""
    users = _users(dataset, db)
    if not users.remove(name):
        raise fail(
            f"no annotator {name.strip()!r} in {users.path}; `nli annotate users list {dataset}` shows who has a token"
        )
    typer.echo(f"removed {name.strip()!r}: their token no longer works (their labels stay in the log)")


@annotate_app.command("agreement")
def agreement(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    out: Path = typer.Option(Path("reports/annotation"), "--out", help="Folder for agreement.md / .json / .png."),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
    taxonomy: Optional[Path] = typer.Option(None, help="Taxonomy TOML (default: the shipped one)."),
) -> None:
    """Cohen's kappa per pair, Fleiss' kappa, Krippendorff's alpha, per-subtype agreement, disagreements, model vs people."""
    from annotation.agreement import agreement_report, write_agreement_report

    _claim(out, "nli annotate agreement", check_only=True)
    utts, store, tax = _open(dataset, db, taxonomy)
    _claim(out, "nli annotate agreement")
    rep = agreement_report(store, tax, utts)
    paths = write_agreement_report(rep, out)
    o = rep["overall"]
    typer.echo(
        f"{rep['n_items_labeled']} items labeled by {len(rep['annotators'])} annotator(s); {o['n_items_multi_annotated']} by 2+; "
        f"Fleiss' kappa {o['fleiss_kappa']}, Krippendorff's alpha {o['krippendorff_alpha']}; {rep['n_disagreements']} disagreement(s)"
    )
    for p in rep["pairwise"]:
        typer.echo(
            f"  Cohen's kappa {p['annotators'][0]} / {p['annotators'][1]}: {p['cohen_kappa']} over {p['n_items']} items"
        )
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
    from annotation.session import AdjudicationError, AnnotationSession
    from annotation.shortcuts import label_shortcuts
    from annotation.store import StoreError, check_annotator

    utts, store, tax = _open(dataset, db, taxonomy)
    session = AnnotationSession(utts, store, tax)
    name = annotator or typer.prompt("adjudicator name")
    try:
        name = check_annotator(name)
        role = session.adjudicator_role(name)  # a team database: only an adjudicator's account
    except (StoreError, AdjudicationError) as e:
        raise fail(str(e)) from None
    keys = label_shortcuts(tax)
    by_key = {k: lab for lab, k in keys.items()}
    todo = [d for d in session.disagreement_views() if redo or d["gold"] is None]
    typer.echo(
        f"{len(todo)} disagreement(s) to adjudicate. Answer with label keys or ids ('1 e'), a annotator name to take theirs, Enter to skip, q to quit."
    )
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
                session.adjudicate(d["item_id"], name, labels, role=role, source="cli")
                pending = session.adjudication_status(d["item_id"], name)["pending"]
                if pending:
                    typer.secho(f"  recorded, not gold yet: {pending}", fg=typer.colors.YELLOW)
                else:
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
    fmt: ExportFormat = typer.Option(
        ExportFormat.splits,
        "--format",
        help="splits: train/validation/test JSONL for `nli train --data`; label-studio: tasks + labeling config; jsonl/csv: every item with its labels.",
    ),
    seed: int = typer.Option(0, help="Split seed."),
    validation_fraction: float = typer.Option(0.1, help="Share of each label in the validation split."),
    test_fraction: float = typer.Option(0.1, help="Share of each label in the test split."),
    min_annotators: int = typer.Option(1, help="Unadjudicated items are gold when at least this many people agree."),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
    model: Optional[Path] = typer.Option(
        None, "--model", help="Classifier for Label Studio predictions (default: the shipped model)."
    ),
    no_model: bool = typer.Option(False, "--no-model", help="Label Studio / plain: no model predictions."),
    media_prefix: str = typer.Option("/data/local-files/?d=", help="Label Studio: prefix of media URLs."),
    taxonomy: Optional[Path] = typer.Option(None, help="Taxonomy TOML (default: the shipped one)."),
) -> None:
    """Export gold labels as training splits, or tasks for Label Studio, or a plain JSONL/CSV."""
    from annotation.export import ExportConfig, export_splits

    _claim(out, "nli annotate export", check_only=True)
    utts, store, tax = _open(dataset, db, taxonomy)
    _claim(out, "nli annotate export")
    if fmt is ExportFormat.splits:
        try:
            summary = export_splits(
                store, utts, tax, out, ExportConfig(seed, validation_fraction, test_fraction, min_annotators)
            )
        except ValueError as e:
            raise fail(str(e), 1) from None
        typer.echo(
            f"{summary['n_gold']} gold utterances -> {out}: "
            + ", ".join(f"{k} {v}" for k, v in summary["splits"].items())
        )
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
        r = export_label_studio(
            store, utts, tax, out / "label_studio_tasks.json", model=model_name, media_prefix=media_prefix
        )
        typer.echo(
            f"{r['n_tasks']} tasks ({r['n_predictions']} with predictions) -> {r['tasks']}; labeling config: {r['label_config']}"
        )
    else:
        r = export_plain(store, utts, out / f"annotations.{fmt.value}", model=model_name)
        typer.echo(f"{r['n_rows']} rows -> {r['path']}")


@annotate_app.command("import")
def import_(
    dataset: Path = typer.Argument(..., help=DATASET_HELP),
    file: Path = typer.Argument(..., help="Label Studio JSON export, or a JSONL/CSV of labels."),
    fmt: ImportFormat = typer.Option(
        ImportFormat.auto, "--format", help="auto: .json = Label Studio, .jsonl / .csv = plain."
    ),
    annotator: Optional[str] = typer.Option(
        None, help="Name for labels that carry no annotator (default: Label Studio user)."
    ),
    db: Optional[Path] = typer.Option(None, help=DB_HELP),
    taxonomy: Optional[Path] = typer.Option(None, help="Taxonomy TOML (default: the shipped one)."),
) -> None:
    """Import annotations (Label Studio JSON, or plain JSONL/CSV) into the annotation log; re-importing is a no-op."""
    from annotation.interop import import_label_studio, import_plain

    if not file.is_file():
        raise fail(f"{file}: no such file")
    utts, store, tax = _open(dataset, db, taxonomy)
    kind = fmt.value
    if kind == "auto":
        kind = {".json": "label-studio", ".jsonl": "jsonl", ".csv": "csv"}.get(file.suffix.lower(), "")
        if not kind:
            raise fail(f"{file}: cannot tell the format from the extension; pass --format")
    try:
        res = (import_label_studio if kind == "label-studio" else import_plain)(
            file, store, utts, tax, annotator=annotator
        )
    except ValueError as e:
        raise fail(str(e)) from None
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
    model: Optional[Path] = typer.Option(
        None, "--model", help="Classifier folder for suggestions (default: the shipped model)."
    ),
) -> None:
    """End to end on embedded data: fixture dataset, three simulated annotators, agreement, gold export, corpus stats."""
    from annotation.demo import run_demo

    _claim(out, "nli annotate demo")
    summary = run_demo(out, seed=seed, use_model=not no_model, model_dir=model)
    typer.echo(json.dumps(summary, indent=2))
    typer.echo(f"report: {out / 'README.md'}")


def corpus_stats(
    source: str = typer.Argument(
        "shipped", help="An utterance dataset folder, an instruction-corpus folder or .jsonl, or 'shipped'."
    ),
    out: Path = typer.Option(
        Path("reports/corpus-stats"), "--out", help="Report folder (stats.md, stats.json, PNG plots)."
    ),
    db: Optional[Path] = typer.Option(None, help="Annotation database with gold labels (default: the dataset's own)."),
) -> None:
    """The paper's data analysis: utterances by type, subtype, training level, participant; length; action/reward share."""
    from annotation.stats import write_stats_report
    from corpus.stats import summary_line

    _claim(out, "nli corpus stats")
    try:
        st = write_stats_report(source, out, db=db)
    except ValueError as e:
        raise fail(str(e)) from None
    typer.echo(summary_line(st))
    typer.echo(f"report: {st['report']}")


def register(app: typer.Typer) -> None:
    """Add ``nli annotate ...``, and ``nli corpus stats`` to the corpus sub-app: on an utterance dataset it
    reads gold labels from the annotation log, which the corpus part cannot import."""
    app.add_typer(annotate_app, name="annotate")
    corpus_cli.app.command("stats")(corpus_stats)
