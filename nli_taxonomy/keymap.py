"""The one keymap: which key labels which subtype, in every app, read from the taxonomy file's ``[keys]``.

The annotation app (its buttons and its terminal mode) and ``nli live`` (keyboard instructions) use the
same :class:`Keymap`, so a key means one subtype wherever it is typed, and the apps' own command keys
(skip, undo, help, ...) are never a label's. It lives in floor 0 so that both floors above can read it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

from nli_taxonomy.taxonomy import Taxonomy


@dataclass(frozen=True)
class Keymap:
    """``labels``: ``{subtype id: key}`` in file order; ``commands``: ``{key: action}`` the apps keep."""

    labels: Mapping[str, str]
    commands: Mapping[str, str]

    @classmethod
    def of(cls, taxonomy: Taxonomy) -> "Keymap":
        """Each subtype in file order gets the next key of the file's ``keys.labels`` (checked at load: enough
        keys, none taken twice)."""
        return cls(dict(zip(taxonomy.label_names, taxonomy.keys.labels)), dict(taxonomy.keys.commands))

    def subtype_of(self) -> dict[str, str]:
        """``{key: subtype id}``: what a typed key labels."""
        return {k: sid for sid, k in self.labels.items()}

    def command_key(self, action: str) -> str:
        """The key of one of the apps' own actions (``"skip"`` -> ``"s"``)."""
        for k, a in self.commands.items():
            if a == action:
                return k
        raise KeyError(
            f"no key for {action!r} in the taxonomy's [keys] commands; known: {sorted(self.commands.values())}"
        )
