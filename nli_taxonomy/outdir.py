"""Output folders: a command writes only into a folder that is empty, new, or one nli-coach wrote.

Every command that takes ``-o/--out`` calls :func:`claim_output` before it writes anything. Writers
replace files by name (``data-*.arrow``, ``config.json``, ``REPORT.md``...), so pointing ``--out`` at
someone else's folder -- a Hugging Face dataset, a model, a home directory -- would delete or replace
their files. A folder is ours when it holds :data:`MARKER` (written when a command claims an empty
or new folder) or, for folders written before the marker existed, one of :data:`LEGACY_SIGNATURES`.
Anything else that is not empty is refused with :class:`ForeignOutputError` and nothing is touched.

:func:`folder_lock` keeps a second process out of a folder one is writing (``nli transcribe``, ``nli rl compare``).
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from nli_taxonomy.atomic import atomic_write_text

MARKER = ".nli-coach-output.json"
"""The file that says "nli-coach wrote this folder" (``{"tool": "nli-coach", "command": ...}``)."""

LEGACY_SIGNATURES: tuple[frozenset[str], ...] = tuple(
    frozenset(s)
    for s in (
        {".transcribe.lock"},
        {"transcribe_config.json"},  # nli transcribe
        {"synth_config.json"},  # nli corpus synth
        {"report.md", "metrics.json"},  # nli corpus report
        {"stats.md", "stats.json"},  # nli corpus stats
        {"experiment.json"},
        {"ablation.json"},
        {"robustness.json"},  # nli rl compare / robustness
        {"pooled_from.json"},
        {"config.json", "curve.json"},  # nli rl report --pool / nli rl train
        {"config.json", "head.safetensors"},  # nli train
        {"REPORT.md", "report.json"},  # nli evaluate
        {"export_config.json"},
        {"label_studio_tasks.json"},  # nli annotate export
        {"annotations.csv"},
        {"annotations.jsonl"},
        {"agreement.json"},
        {"demo_config.json"},  # nli annotate agreement / demo
        {"demo_summary.json"},
        {"demo.log"},  # make demo: its root and its step folders
        {"live_log.jsonl"},  # nli live
    )
)
"""Files that only nli-coach writes, each set found together: a folder from before :data:`MARKER` existed."""


class ForeignOutputError(ValueError):
    """``--out`` is a file, or a non-empty folder that nli-coach did not write; nothing was changed."""


def is_nli_output(folder: Path) -> bool:
    """True when ``folder`` holds :data:`MARKER` or the files of an older nli-coach output."""
    if (folder / MARKER).is_file():
        return True
    entries = list(folder.iterdir())
    names = {p.name for p in entries}
    if any(sig <= names for sig in LEGACY_SIGNATURES):
        return True
    # nli record's folder from before the marker: one session folder per recording, each with its session.json
    return bool(entries) and all(p.is_dir() and (p / "session.json").is_file() for p in entries)


def check_output(out: str | os.PathLike, command: str, option: str = "--out") -> Path:
    """Raise :class:`ForeignOutputError` unless ``out`` is absent, empty or written by nli-coach; writes nothing
    (a command checks before it reads its input, and claims once that input is good)."""
    p = Path(out).expanduser()
    if p.exists() and not p.is_dir():
        raise ForeignOutputError(f"{option} {p}: is a file, not a folder")
    if p.is_dir():
        try:
            entries = sorted(x.name for x in p.iterdir())
        except OSError as e:
            raise ForeignOutputError(f"{option} {p}: cannot read the folder: {e.strerror or e}") from None
        if entries and not is_nli_output(p):
            shown = ", ".join(entries[:4]) + (f" and {len(entries) - 4} more" if len(entries) > 4 else "")
            raise ForeignOutputError(
                f"{option} {p}: the folder is not empty and was not written by nli-coach (it holds {shown}); "
                f"nothing was changed. {command} would replace files in it: give an empty or new folder"
            )
    return p


def claim_output(out: str | os.PathLike, command: str, option: str = "--out") -> Path:
    """:func:`check_output`, then create ``out`` and mark it as nli-coach's (:data:`MARKER`).

    An absent or empty folder is created and marked; a folder nli-coach wrote is kept (and marked, when it
    predates the marker); any other non-empty folder, or a file, is refused naming what it holds.
    """
    p = check_output(out, command, option)
    if (p / MARKER).is_file():
        return p
    try:
        p.mkdir(parents=True, exist_ok=True)
        atomic_write_text(p / MARKER, json.dumps({"tool": "nli-coach", "command": command}) + "\n")
    except OSError as e:
        raise ForeignOutputError(f"{option} {p}: cannot create or write the folder: {e.strerror or e}") from None
    return p


class FolderBusyError(ValueError):
    """Another nli-coach process is writing the folder (it holds the folder's lock); nothing was changed."""


@contextmanager
def folder_lock(folder: str | os.PathLike, lock_name: str, command: str) -> Iterator[None]:
    """One writer per output folder at a time: ``FOLDER/lock_name``, locked with ``flock`` (the OS releases
    it even on kill -9, so a crashed run never blocks the next) and holding the writer's pid for the message.
    Raises :class:`FolderBusyError` at once when another process holds it. Not POSIX: no lock."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        yield
        return
    f = open(Path(folder) / lock_name, "a+", encoding="utf-8")
    try:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            pid = f.read().strip()
            raise FolderBusyError(
                f"{folder}: another {command}{f' (pid {pid})' if pid else ''} is writing this "
                "folder; wait for it to end, or use another output folder"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        yield
    finally:
        f.close()
