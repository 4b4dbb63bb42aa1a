"""nli-coach taxonomy and classifier: turn a coach's utterance into an action override or a reward.

Importing this package is cheap: torch and transformers load only when a model is used.
"""

from nli_taxonomy.instruction import ActionOverride, Command, Instruction, NoOp, VoiceReward, command_for
from nli_taxonomy.taxonomy import Implementation, Subtype, Taxonomy, TaxonomyError, load_taxonomy

__version__ = "0.1.0"

__all__ = [
    "ActionOverride",
    "Command",
    "Implementation",
    "Instruction",
    "Interpreter",
    "NoOp",
    "Subtype",
    "Taxonomy",
    "TaxonomyError",
    "VoiceReward",
    "command_for",
    "load_taxonomy",
]


def __getattr__(name: str):  # lazy: keeps `import nli_taxonomy` free of torch
    if name == "Interpreter":
        from nli_taxonomy.interpreter import Interpreter

        return Interpreter
    raise AttributeError(f"module 'nli_taxonomy' has no attribute {name!r}")
