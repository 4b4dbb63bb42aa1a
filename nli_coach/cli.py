"""The ``nli`` command line: one Typer app, the composition root of the toolkit.

Each part owns its commands in its own ``cli.py`` and exposes ``register(app)``; this module mounts
every part explicitly, in the order of ``nli --help``, and supplies what one part must not know
about another: the classifier's default dataset is the corpus part's shipped instruction corpus.
Nothing heavy is imported until a command runs, so ``nli --help`` is instant, and lists every command
whichever extras are installed.

Each part but the classifier needs an extra of the distribution (:mod:`nli_taxonomy.extras`); this
module says which command needs which (:data:`COMMAND_EXTRAS`) and checks it when the command runs, so
``nli annotate`` without FastAPI says "nli annotate needs the 'annotate' extra: pip install
'nli-coach[annotate]'" and exits 1, instead of a ``ModuleNotFoundError`` traceback. A module of an
extra missing later in a command (the RL voice channel needs the corpus extra's speech libraries) is
reported the same way.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable

import typer

from annotation import cli as annotation_cli
from corpus import cli as corpus_cli
from corpus.instructions import DEFAULT_DATA_DIR
from nli_taxonomy import classifier_cli
from nli_taxonomy.extras import MissingExtraError, missing_extra_error, require_extra
from rl_eval import cli as rl_cli
from rl_eval.live import cli as live_cli

app = typer.Typer(
    name="nli",
    help="nli-coach: coach a self-driving RL agent by voice (taxonomy, corpus, annotation, RL harness).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")


classifier_cli.register(app, default_data=DEFAULT_DATA_DIR)  # nli train / evaluate / predict
corpus_cli.register(app)  # nli transcribe, nli record, nli corpus ...
annotation_cli.register(app)  # nli annotate ..., and nli corpus stats (gold labels from the annotation log)
rl_cli.register(app)  # nli rl ...
live_cli.register(app)  # nli live

# The extras a command needs beyond the core: a command takes the entry of its longest prefix here
# (none: the core, e.g. nli train/evaluate/predict). pyproject.toml says what each extra installs.
COMMAND_EXTRAS: dict[tuple[str, ...], tuple[str, ...]] = {
    ("transcribe",): ("corpus",),
    ("record",): ("corpus",),
    ("corpus",): ("corpus",),
    ("corpus", "stats"): (),  # reads the instruction corpus / an utterance dataset: the core is enough
    ("annotate",): ("annotate",),
    ("rl",): ("rl",),
    ("live",): ("rl", "corpus"),  # an RL agent, coached through the microphone (VAD, STT)
}


def command_extras(path: tuple[str, ...]) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(extras, prefix)``: what the command ``path`` (``("annotate", "serve")``) needs, and the
    :data:`COMMAND_EXTRAS` entry that says so (``()``: none does, the core is enough)."""
    for n in range(len(path), 0, -1):
        if path[:n] in COMMAND_EXTRAS:
            return COMMAND_EXTRAS[path[:n]], path[:n]
    return (), ()


def _guarded(callback: Callable, path: tuple[str, ...]) -> Callable:
    needs, where = command_extras(path)
    command = " ".join(("nli", *path))

    @functools.wraps(callback)
    def run(*args, **kwargs):
        try:
            if needs:
                require_extra(*needs, what=" ".join(("nli", *where)))
            return callback(*args, **kwargs)
        except ImportError as e:
            if isinstance(e, MissingExtraError):
                err = e if e.what.startswith("nli ") else MissingExtraError(command, e.extras, e.missing)
            else:
                err = missing_extra_error(e, command, prefer=needs)
            if err is None:  # not an extra's module: a broken install or a bug, keep the traceback
                raise
            typer.secho(f"error: {err}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1) from None

    run.__nli_extras__ = needs  # type: ignore[attr-defined]
    return run


def guard_extras(typer_app: typer.Typer, prefix: tuple[str, ...] = ()) -> None:
    """Wrap every command of ``typer_app`` (sub-apps included) in its extras check (idempotent)."""
    from typer.models import DefaultPlaceholder

    for info in typer_app.registered_commands:
        if info.callback is None or hasattr(info.callback, "__nli_extras__"):
            continue
        name = info.name or info.callback.__name__.lower().replace("_", "-")
        info.callback = _guarded(info.callback, (*prefix, name))
    for group in typer_app.registered_groups:
        name = group.name
        if isinstance(name, DefaultPlaceholder) or name is None:
            name = group.typer_instance.info.name
        guard_extras(group.typer_instance, (*prefix, str(name)))


guard_extras(app)


def main() -> None:
    """The ``nli`` console script."""
    app()


if __name__ == "__main__":
    main()
