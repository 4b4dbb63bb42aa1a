"""Keyboard shortcuts for the taxonomy's subtypes: the one keymap of :mod:`nli_taxonomy.keymap`.

The taxonomy file's ``[keys]`` hands them out in file order, so adding a subtype to the TOML gives it
a key in the web app, the terminal mode and ``nli live`` with no code change. The keys the apps use
for their own actions (``[keys] commands``: skip, undo, ...) are never a label's.
"""

from __future__ import annotations

from typing import Any

from nli_taxonomy.keymap import Keymap
from nli_taxonomy.taxonomy import Taxonomy


def label_shortcuts(taxonomy: Taxonomy) -> dict[str, str]:
    """``{subtype_id: key}`` in taxonomy order (``Keymap.of(taxonomy).labels``).

    >>> from nli_taxonomy import load_taxonomy
    >>> keys = label_shortcuts(load_taxonomy())
    >>> keys[load_taxonomy().label_names[0]]
    '1'
    """
    return dict(Keymap.of(taxonomy).labels)


def command_keys(taxonomy: Taxonomy) -> dict[str, str]:
    """``{key: action}`` the apps keep for themselves (the taxonomy's ``[keys] commands``)."""
    return dict(Keymap.of(taxonomy).commands)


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
        "reserved_keys": command_keys(taxonomy),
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
