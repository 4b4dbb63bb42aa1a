"""Keyboard shortcuts for the taxonomy's subtypes, generated from the taxonomy file.

Keys are handed out in taxonomy order (digits first, then letters), so adding a subtype to the
TOML gives it a key in the web app and the terminal mode with no code change. Letters the apps
use for their own actions are never handed out.
"""

from __future__ import annotations

from typing import Any

from nli_taxonomy.taxonomy import Taxonomy

# Keys the apps keep for themselves: skip, undo, note, transcript, accept suggestion, quit/help (TUI).
RESERVED_KEYS = {"s": "skip", "z": "undo", "n": "note", "t": "edit transcript", "a": "accept model suggestion", "?": "help"}
_POOL = "1234567890qwertyuiopdfghjklxcvbm"


def label_shortcuts(taxonomy: Taxonomy) -> dict[str, str]:
    """``{subtype_id: key}`` in taxonomy order.

    >>> from nli_taxonomy import load_taxonomy
    >>> keys = label_shortcuts(load_taxonomy())
    >>> keys[load_taxonomy().label_names[0]]
    '1'
    """
    pool = [k for k in _POOL if k not in RESERVED_KEYS]
    names = taxonomy.label_names
    if len(names) > len(pool):
        raise ValueError(f"{taxonomy.source}: {len(names)} subtypes but only {len(pool)} shortcut keys; shorten the taxonomy")
    return dict(zip(names, pool))


def taxonomy_config(taxonomy: Taxonomy) -> dict[str, Any]:
    """What the UIs need to draw the buttons: types in order, each with its subtypes and keys."""
    keys = label_shortcuts(taxonomy)
    return {
        "name": taxonomy.name,
        "version": taxonomy.version,
        "label_names": taxonomy.label_names,
        "types": [
            {
                "id": t.id,
                "name": t.name,
                "description": t.description,
                "subtypes": [
                    {
                        "id": s.id,
                        "name": s.name,
                        "description": s.description,
                        "examples": list(s.examples),
                        "key": keys[s.id],
                        "actionable": s.actionable,
                        "implementation": s.implementation.describe() if s.actionable else "",
                    }
                    for s in t.subtypes
                ],
            }
            for t in taxonomy.types
        ],
        "reserved_keys": RESERVED_KEYS,
    }


def validate_labels(taxonomy: Taxonomy, labels: list[str] | tuple[str, ...], where: str = "labels") -> tuple[str, ...]:
    """Check that every label is a taxonomy subtype id (display names accepted) and drop duplicates."""
    by_name = {s.name.lower(): s.id for s in taxonomy.subtypes}
    known = set(taxonomy.label_names)
    out: list[str] = []
    for lab in labels:
        if not isinstance(lab, str):
            raise ValueError(f"{where}: label {lab!r} is not a string")
        lid = lab if lab in known else by_name.get(lab.strip().lower())
        if lid is None:
            raise ValueError(f"{where}: unknown label {lab!r}; known subtypes: {', '.join(taxonomy.label_names)}")
        if lid not in out:
            out.append(lid)
    return tuple(out)
