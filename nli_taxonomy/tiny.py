"""A tiny random BERT folder and a 20-utterance fixture, built locally, for tests and examples.

Real code paths (tokenizer, BERT, ONNX export, MLP, save/load) run in a second instead of minutes,
and nothing is downloaded: the vocabulary is made from the fixture's own words.
"""

from __future__ import annotations

import re
from pathlib import Path

from nli_taxonomy.data import LabeledExamples

SPECIAL_TOKENS = ("[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]")

FIXTURE: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("take a left", ("turn_left",)),
    ("left left left", ("turn_left",)),
    ("go to the left now", ("turn_left",)),
    ("turn left here", ("turn_left",)),
    ("take a right", ("turn_right",)),
    ("right right", ("turn_right",)),
    ("go to the right now", ("turn_right",)),
    ("turn right here", ("turn_right",)),
    ("stop", ("stop",)),
    ("stop stop stop", ("stop",)),
    ("brake now", ("stop",)),
    ("there is a stop sign so stop", ("stop", "causal")),
    ("great job", ("great",)),
    ("awesome you are doing well", ("great",)),
    ("cool cool", ("great",)),
    ("perfect great", ("great",)),
    ("um okay so", ("none",)),
    ("let me see what it does", ("none",)),
    ("hmm", ("none",)),
    ("uh what time is it", ("none",)),
)


def fixture_examples(taxonomy=None) -> LabeledExamples:
    """The 20 fixture utterances as :class:`LabeledExamples` (primary label = taxonomy's rule)."""
    from nli_taxonomy.taxonomy import load_taxonomy

    tax = taxonomy or load_taxonomy()
    texts = [t for t, _ in FIXTURE]
    labels = [labs for _, labs in FIXTURE]
    return LabeledExamples(texts, labels, [tax.primary_label(list(l)) for l in labels], origin="tiny-fixture")


def make_tiny_bert(directory: str | Path, extra_words: tuple[str, ...] = (), seed: int = 0, hidden: int = 32) -> Path:
    """Write a random 2-layer BERT (hidden 32) + WordPiece tokenizer over the fixture words to ``directory``."""
    import torch
    from tokenizers.implementations import BertWordPieceTokenizer
    from transformers import BertConfig, BertModel

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    words = sorted({w for t, _ in FIXTURE for w in re.findall(r"\w+", t.lower())} | set(extra_words))
    chars = sorted({c for w in words for c in w})
    vocab = list(SPECIAL_TOKENS) + words + chars + [f"##{c}" for c in chars]
    (d / "vocab.txt").write_text("\n".join(vocab) + "\n", encoding="utf-8")
    tok = BertWordPieceTokenizer(str(d / "vocab.txt"), lowercase=True)
    tok.save(str(d / "tokenizer.json"))
    cfg = BertConfig(
        vocab_size=len(vocab),
        hidden_size=hidden,
        num_hidden_layers=2,
        num_attention_heads=2,
        intermediate_size=2 * hidden,
        max_position_embeddings=64,
    )
    torch.manual_seed(seed)
    BertModel(cfg, add_pooling_layer=False).save_pretrained(str(d), safe_serialization=True)
    return d


def tiny_training_args(encoder: str | Path, **overrides):
    """Training arguments that overfit a tiny BERT's classifier to :func:`fixture_examples` in seconds (the tests'
    recipe: 200 epochs, no dropout, no early stop, one pooled layer); ``overrides`` replace any field."""
    from nli_taxonomy.training import TrainingArguments

    base = dict(
        encoder=str(encoder),
        epochs=200,
        lr=1e-2,
        patience=200,
        dropout=0.0,
        batch_size=8,
        hidden_sizes=[64, 32],
        min_coverage=1.0,
        pool_layers=[-1],
        seed=0,
    )
    base.update(overrides)
    return TrainingArguments(**base)
