"""The ``nli`` command line: one Typer app, one sub-app (or a few top-level commands) per part.

Each part owns its commands in its own ``cli.py`` and exposes ``register(app)``; nothing heavy is
imported until a command runs, so ``nli --help`` is instant.
"""

from __future__ import annotations

import importlib
import logging

import typer

app = typer.Typer(
    name="nli",
    help="nli-coach: coach a self-driving RL agent by voice (taxonomy, corpus, annotation, RL harness).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# (module, what it adds). Order = order in `nli --help`.
_PARTS = ("nli_taxonomy.classifier_cli", "corpus.cli", "annotation.cli", "rl_eval.cli", "rl_eval.live.cli")


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages.")) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")


def _register_parts() -> None:
    for mod_name in _PARTS:
        try:
            mod = importlib.import_module(mod_name)
        except ModuleNotFoundError as e:  # a part not written yet must not break the others
            if e.name and (mod_name == e.name or mod_name.startswith(e.name + ".")):
                continue
            raise
        mod.register(app)


_register_parts()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
