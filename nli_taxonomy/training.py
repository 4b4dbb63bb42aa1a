"""Train the classifier: frozen encoder (the paper's; seconds) or full fine-tuning.

Reads top to bottom: arguments, sentence-vector cache, the training loop with early stopping on the
validation split, then threshold selection for abstention. With a frozen encoder the sentence
vectors of every utterance are computed once and cached, so an epoch is a few matrix products.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from nli_taxonomy.data import LabeledExamples
from nli_taxonomy.encoder import BUNDLED_MINILM, DEFAULT_MAX_LENGTH, encoder_hidden_size, resolve_encoder
from nli_taxonomy.model import ClassifierConfig, InstructionClassifier, build_head
from nli_taxonomy.taxonomy import Taxonomy

log = logging.getLogger("nli_taxonomy")


@dataclass
class TrainingArguments:
    """Hyperparameters of one training run (written into the model's ``config.json``)."""

    encoder: str = BUNDLED_MINILM
    """Local BERT folder, or ``bundled:all-MiniLM-L6-v2``."""
    mode: str = "frozen"
    """``frozen``: train the MLP on fixed sentence vectors (the paper). ``finetune``: train the encoder too."""
    epochs: int | None = None
    """Maximum epochs (default: 300 frozen, 4 finetune); early stopping usually ends sooner."""
    lr: float | None = None
    """Learning rate of the MLP (default 1e-3); the encoder uses ``encoder_lr`` when fine-tuning."""
    encoder_lr: float = 3e-5
    batch_size: int = 32
    weight_decay: float = 1e-4
    dropout: float = 0.3
    """MLP dropout (0.3: +0.6 points over 0.1 on the 1,404-item validation split of corpus v2)."""
    hidden_sizes: list[int] = field(default_factory=lambda: [256, 128])
    class_weights: bool = True
    """Weight the softmax loss by inverse class frequency (balanced)."""
    multilabel_weight: float = 0.5
    """Weight of the sigmoid (all labels) loss next to the softmax (primary label) loss."""
    patience: int | None = None
    """Stop after this many epochs without a better validation score (default: 30 frozen, 2 finetune)."""
    seed: int = 0
    max_length: int = DEFAULT_MAX_LENGTH
    pool_layers: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5, 6])
    """Encoder layers whose mean pools are concatenated as the sentence vector (0 = embeddings,
    -1 = last). Lower layers keep lexical cues (left/right, faster/slower, not bad / not good) that
    the last layer of a sentence-similarity model blurs. Corpus v1: [4, 6] was the best of [-1],
    [1|2|3|4, 6], [3, 5, 6], [0, 3, 6] (+3 points over [-1]); corpus v2 (validation, 2 seeds, dropout 0.3):
    [4, 6] 88.7%, [2, 4, 6] 89.7%, [1..6] 90.4%, [0..6] 90.1%."""
    min_coverage: float = 0.95
    """Abstention thresholds are the strictest that still act on this share of the validation split."""
    log_every: int | None = None
    """Print the validation line every N epochs (default: 10 frozen, 1 finetune)."""

    def __post_init__(self) -> None:
        if self.mode not in ("frozen", "finetune"):
            raise ValueError(f"mode must be 'frozen' or 'finetune', got {self.mode!r}")
        frozen = self.mode == "frozen"
        self.epochs = self.epochs if self.epochs is not None else (300 if frozen else 4)
        self.lr = self.lr if self.lr is not None else 1e-3
        self.patience = self.patience if self.patience is not None else (30 if frozen else 2)
        self.log_every = self.log_every if self.log_every is not None else (10 if frozen else 1)
        if not self.pool_layers:
            raise ValueError("pool_layers must name at least one encoder layer")
        for name in ("epochs", "batch_size", "patience", "log_every", "max_length"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.lr > 0 or not self.encoder_lr > 0:
            raise ValueError(f"learning rates must be > 0, got lr={self.lr}, encoder_lr={self.encoder_lr}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if not 0.0 < self.min_coverage <= 1.0:
            raise ValueError(f"min_coverage must be in (0, 1], got {self.min_coverage}")


@dataclass
class EpochLog:
    epoch: int
    train_loss: float
    val_loss: float
    val_accuracy: float
    best: bool
    seconds: float


@dataclass
class TrainResult:
    best_epoch: int
    epochs_run: int
    train_seconds: float
    embed_seconds: float
    history: list[EpochLog]
    val_accuracy: float


class EmbeddingCache:
    """Sentence vectors of a frozen encoder, computed once per distinct text (PyTorch, fp32).

    With ``persist=True`` the vectors are also kept on disk under ``$NLI_COACH_CACHE/embeddings``
    (an ``.npz`` of texts and float32 vectors, keyed by the encoder's weights, pooling and
    max_length), so ``nli train`` followed by ``nli evaluate --folds`` encodes each utterance once.
    """

    def __init__(
        self,
        encoder: str | Path = BUNDLED_MINILM,
        max_length: int = DEFAULT_MAX_LENGTH,
        batch_size: int = 64,
        pool_layers: Sequence[int] = (-1,),
        persist: bool = True,
    ):
        self.encoder_dir = resolve_encoder(encoder)
        self.max_length = max_length
        self.pool_layers = tuple(pool_layers)
        self.batch_size = batch_size
        self._vectors: dict[str, np.ndarray] = {}
        self._module = None
        self._tokenizer = None
        self.seconds = 0.0
        self.path: Path | None = None
        if persist:
            from nli_taxonomy.onnx_runtime import cache_root, encoder_fingerprint

            key = encoder_fingerprint(self.encoder_dir, self.pool_layers)
            self.path = cache_root() / "embeddings" / f"{key}-len{max_length}.npz"
            self._load()

    def _load(self) -> None:
        if self.path is None or not self.path.is_file():
            return
        try:
            with np.load(self.path, allow_pickle=False) as z:
                self._vectors = dict(zip(z["texts"].tolist(), z["vectors"].astype(np.float32)))
        except (OSError, ValueError, KeyError) as e:  # a broken cache is rebuilt, never trusted
            log.warning("%s: unreadable embedding cache (%s); recomputing", self.path, e)
            self._vectors = {}

    def _save(self) -> None:
        if self.path is None or not self._vectors:
            return
        import os
        import tempfile

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(suffix=".npz", dir=self.path.parent)
        os.close(fd)
        try:
            texts = list(self._vectors)
            np.savez(tmp, texts=np.array(texts, dtype=str), vectors=np.stack([self._vectors[t] for t in texts]))
            os.chmod(tmp, 0o644)
            os.replace(tmp, self.path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)

    def __call__(self, texts: Sequence[str]) -> np.ndarray:
        missing = list(dict.fromkeys(t for t in texts if t not in self._vectors))
        if missing:
            from nli_taxonomy.encoder import build_sentence_encoder, embed_torch, load_tokenizer

            t0 = time.perf_counter()
            if self._module is None:
                self._module = build_sentence_encoder(self.encoder_dir, self.pool_layers)
                self._tokenizer = load_tokenizer(self.encoder_dir, self.max_length)
            vecs = embed_torch(self._module, self._tokenizer, missing, self.batch_size)
            self._vectors.update(zip(missing, vecs))
            self.seconds += time.perf_counter() - t0
            self._save()
        if not texts:
            return np.zeros((0, encoder_hidden_size(self.encoder_dir) * len(self.pool_layers)), np.float32)
        return np.stack([self._vectors[t] for t in texts])


def _print_epoch(e: EpochLog, total: int) -> None:
    from tqdm import tqdm

    tqdm.write(
        f"epoch {e.epoch:>3}/{total}  train_loss {e.train_loss:.4f}  val_loss {e.val_loss:.4f}  "
        f"val_acc {e.val_accuracy:.4f}{'  *best' if e.best else ''}",
        file=sys.stderr,
    )


def class_weight_vector(y: np.ndarray, n_labels: int) -> np.ndarray:
    """Balanced weights ``n / (k * count)``; a label absent from training gets weight 0."""
    counts = np.bincount(y, minlength=n_labels).astype(np.float64)
    present = counts > 0
    w = np.zeros(n_labels)
    w[present] = counts.sum() / (present.sum() * counts[present])
    return w.astype(np.float32)


def train_classifier(
    train: LabeledExamples,
    validation: LabeledExamples,
    taxonomy: Taxonomy,
    args: TrainingArguments | None = None,
    *,
    embeddings: EmbeddingCache | None = None,
    on_epoch: Callable[[EpochLog], None] | None = None,
    progress: bool = True,
) -> tuple[InstructionClassifier, TrainResult]:
    """Train a classifier on ``train``, early-stopping on ``validation``; pick abstention thresholds.

    Args:
        train / validation: labelled utterances (labels must be taxonomy subtype ids).
        taxonomy: gives the label order of both heads.
        args: hyperparameters (default :class:`TrainingArguments`).
        embeddings: a shared :class:`EmbeddingCache` (frozen mode), so repeated runs encode once.
        on_epoch: called with each :class:`EpochLog` (default: a line every ``args.log_every`` epochs).
        progress: show a tqdm progress bar.
    """
    import torch

    args = args or TrainingArguments()
    if len(train) == 0 or len(validation) == 0:
        raise ValueError(f"need non-empty train and validation splits, got {len(train)} and {len(validation)}")
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    encoder_dir = resolve_encoder(args.encoder)
    config = ClassifierConfig.for_taxonomy(
        taxonomy,
        encoder=args.encoder,
        mode=args.mode,
        embedding_dim=encoder_hidden_size(encoder_dir) * len(args.pool_layers),
        pool_layers=list(args.pool_layers),
        hidden_sizes=list(args.hidden_sizes),
        dropout=args.dropout,
        max_length=args.max_length,
        seed=args.seed,
        training=dataclasses.asdict(args),
    )
    n_labels = len(config.label_names)
    y_tr, y_va = train.label_indices(taxonomy), validation.label_indices(taxonomy)
    m_tr, m_va = train.multi_hot(taxonomy), validation.multi_hot(taxonomy)
    weights = torch.from_numpy(class_weight_vector(y_tr, n_labels)) if args.class_weights else None
    ce = torch.nn.CrossEntropyLoss(weight=weights)
    bce = torch.nn.BCEWithLogitsLoss()
    head = build_head(config)
    gen = torch.Generator().manual_seed(args.seed)
    log_fn = on_epoch or (lambda e: (e.best or e.epoch % args.log_every == 0 or e.epoch == 1) and _print_epoch(e, args.epochs))

    t_embed = 0.0
    if args.mode == "frozen":
        cache = embeddings if embeddings is not None else EmbeddingCache(encoder_dir, args.max_length, pool_layers=args.pool_layers)
        if cache.pool_layers != tuple(args.pool_layers) or cache.max_length != args.max_length:
            raise ValueError(
                f"the embedding cache pools layers {cache.pool_layers} at max_length {cache.max_length}, "
                f"the arguments ask for {tuple(args.pool_layers)} at {args.max_length}"
            )
        t0 = time.perf_counter()
        x_tr = torch.from_numpy(cache(train.texts))
        x_va = torch.from_numpy(cache(validation.texts))
        t_embed = time.perf_counter() - t0
        params = [{"params": head.parameters(), "lr": args.lr}]
        encoder_module = None
    else:
        from nli_taxonomy.encoder import build_sentence_encoder, load_tokenizer, tokenize

        encoder_module = build_sentence_encoder(encoder_dir, args.pool_layers)
        tokenizer = load_tokenizer(encoder_dir, args.max_length)
        params = [
            {"params": head.parameters(), "lr": args.lr},
            {"params": encoder_module.parameters(), "lr": args.encoder_lr},
        ]

        def encode(texts: list[str], grad: bool) -> torch.Tensor:
            ids, mask = tokenize(tokenizer, texts)
            with torch.set_grad_enabled(grad):
                return encoder_module(torch.from_numpy(ids), torch.from_numpy(mask))

    opt = torch.optim.AdamW(params, weight_decay=args.weight_decay)

    def batch_inputs(idx: torch.Tensor, split: str, grad: bool) -> torch.Tensor:
        if args.mode == "frozen":
            return (x_tr if split == "train" else x_va)[idx]
        texts = train.texts if split == "train" else validation.texts
        return encode([texts[int(i)] for i in idx], grad)

    def evaluate() -> tuple[float, float]:
        head.eval()
        if encoder_module is not None:
            encoder_module.eval()
        losses, correct = 0.0, 0
        with torch.no_grad():
            for s in range(0, len(validation), 128):
                idx = torch.arange(s, min(s + 128, len(validation)))
                logits, multi = head(batch_inputs(idx, "validation", False))
                yb, mb = torch.from_numpy(y_va[idx.numpy()]), torch.from_numpy(m_va[idx.numpy()])
                loss = ce(logits, yb) + args.multilabel_weight * bce(multi, mb)
                losses += float(loss) * len(idx)
                correct += int((logits.argmax(1) == yb).sum())
        return losses / len(validation), correct / len(validation)

    # The frozen-mode MLP multiplies small matrices: extra threads only add synchronisation cost
    # (badly so on a shared 2-core machine), so train it on one thread and restore afterwards.
    prev_threads = torch.get_num_threads()
    if args.mode == "frozen":
        torch.set_num_threads(1)
    try:
        history, best, best_state, best_epoch, train_seconds = _fit(
            args, head, encoder_module, opt, ce, bce, gen, train, validation, y_tr, m_tr, batch_inputs, evaluate, log_fn, progress
        )
    finally:
        torch.set_num_threads(prev_threads)
    head.load_state_dict({k: v for k, v in best_state.items() if not k.startswith("encoder.")})
    if encoder_module is not None:
        encoder_module.load_state_dict({k[len("encoder.") :]: v for k, v in best_state.items() if k.startswith("encoder.")})
        encoder_module.eval()
    head.eval()
    weights_np = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in head.state_dict().items()}
    clf = InstructionClassifier(
        config,
        weights_np,
        encoder_dir,
        backend="torch" if args.mode == "finetune" else "auto",
        encoder_module=encoder_module,
    )

    # Abstention thresholds, chosen on validation (issue: "below a confidence threshold, or when the
    # top two are too close, the plug-in returns no-op").
    from nli_taxonomy.evaluation import choose_thresholds

    if args.mode == "frozen":
        val_scores = clf.scores_from_embeddings(x_va.numpy())
    else:
        val_scores = clf.predict_scores(validation.texts)
    thr, margin = choose_thresholds(val_scores.probs, y_va, args.min_coverage)
    config.threshold, config.margin = thr, margin
    result = TrainResult(best_epoch, len(history), train_seconds, t_embed, history, best[0])
    config.metrics = {
        "val_accuracy": round(best[0], 6),
        "val_loss": round(best[1], 6),
        "best_epoch": best_epoch,
        "epochs_run": len(history),
        "train_seconds": round(train_seconds, 3),
        "embed_seconds": round(t_embed, 3),
        "n_train": len(train),
        "n_validation": len(validation),
    }
    return clf, result


def _fit(args, head, encoder_module, opt, ce, bce, gen, train, validation, y_tr, m_tr, batch_inputs, evaluate, log_fn, progress):
    """The epoch loop with early stopping; returns the history and the best state."""
    import torch
    from tqdm import tqdm

    history: list[EpochLog] = []
    best = (-1.0, math.inf)
    best_state: dict[str, Any] | None = None
    best_epoch, bad_epochs = 0, 0
    t_start = time.perf_counter()
    bar = tqdm(range(1, args.epochs + 1), desc=f"train ({args.mode})", unit="epoch", disable=None if progress else True, file=sys.stderr, leave=False)  # None: off when not a TTY
    for epoch in bar:
        t_ep = time.perf_counter()
        head.train()
        if encoder_module is not None:
            encoder_module.train()
        perm = torch.randperm(len(train), generator=gen)
        total = 0.0
        for s in range(0, len(train), args.batch_size):
            idx = perm[s : s + args.batch_size]
            logits, multi = head(batch_inputs(idx, "train", True))
            yb, mb = torch.from_numpy(y_tr[idx.numpy()]), torch.from_numpy(m_tr[idx.numpy()])
            loss = ce(logits, yb) + args.multilabel_weight * bce(multi, mb)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        val_loss, val_acc = evaluate()
        improved = (val_acc, -val_loss) > (best[0], -best[1])
        if improved:
            best = (val_acc, val_loss)
            best_epoch, bad_epochs = epoch, 0
            best_state = {k: v.detach().clone() for k, v in head.state_dict().items()}
            if encoder_module is not None:
                best_state.update({"encoder." + k: v.detach().clone() for k, v in encoder_module.state_dict().items()})
        else:
            bad_epochs += 1
        e = EpochLog(epoch, total / len(train), val_loss, val_acc, improved, time.perf_counter() - t_ep)
        history.append(e)
        bar.set_postfix(val_acc=f"{val_acc:.3f}", best=f"{best[0]:.3f}@{best_epoch}")
        log_fn(e)
        if bad_epochs >= args.patience:
            break
    bar.close()
    train_seconds = time.perf_counter() - t_start
    assert best_state is not None  # at least one epoch ran (epochs >= 1 is validated)
    return history, best, best_state, best_epoch, train_seconds
