"""Train the classifier: frozen encoder (the paper's; seconds) or full fine-tuning.

Reads top to bottom: arguments, sentence-vector cache, the training loop with early stopping on the
validation split, then threshold selection for abstention. With a frozen encoder the sentence
vectors of every utterance are computed once and cached, so an epoch is a few matrix products.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from nli_taxonomy.config_base import ConfigBase
from nli_taxonomy.data import LabeledExamples
from nli_taxonomy.encoder import BUNDLED_MINILM, DEFAULT_MAX_LENGTH, encoder_hidden_size, resolve_encoder
from nli_taxonomy.model import ClassifierConfig, InstructionClassifier, build_head, stack_heads
from nli_taxonomy.taxonomy import Taxonomy

log = logging.getLogger("nli_taxonomy")


@dataclass
class TrainingArguments(ConfigBase):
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
    ensemble: int | None = None
    """Independent MLP heads (own init, shuffling, dropout and early stopping) trained side by side
    on the same frozen vectors, one per core; the model averages their probabilities. Default 4
    frozen, 1 finetune. Corpus v2 validation, 7 seeds: one head 90.3% on average, 2 heads 90.8%,
    3 91.2%, 4 91.5%, 5 91.5%; on 2 cores 4 heads train in ~3 min, 5 need a third round (~5 min)."""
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

    def validate(self) -> None:
        if self.mode not in ("frozen", "finetune"):
            raise ValueError(f"mode must be 'frozen' or 'finetune', got {self.mode!r}")
        frozen = self.mode == "frozen"
        self.epochs = self.epochs if self.epochs is not None else (300 if frozen else 4)
        self.lr = self.lr if self.lr is not None else 1e-3
        self.patience = self.patience if self.patience is not None else (30 if frozen else 2)
        self.log_every = self.log_every if self.log_every is not None else (10 if frozen else 1)
        self.ensemble = self.ensemble if self.ensemble is not None else (4 if frozen else 1)
        if self.ensemble < 1:
            raise ValueError(f"ensemble must be >= 1, got {self.ensemble}")
        if not frozen and self.ensemble != 1:
            raise ValueError(
                "an ensemble of heads needs the frozen encoder (mode='frozen'); fine-tuning trains one head"
            )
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
    """One epoch of one head (``member``: its index in the ensemble)."""

    epoch: int
    train_loss: float
    val_loss: float
    val_accuracy: float
    best: bool
    seconds: float
    member: int = 0


@dataclass
class TrainResult:
    best_epoch: int
    """The best epoch of a single head; of an ensemble, the latest of its heads' best epochs."""
    epochs_run: int
    train_seconds: float
    embed_seconds: float
    history: list[EpochLog]
    """Every epoch of every head (see ``EpochLog.member``)."""
    val_accuracy: float
    """Validation accuracy of the saved model (an ensemble: of its averaged probabilities)."""
    member_val_accuracy: list[float] = field(default_factory=list)
    member_best_epochs: list[int] = field(default_factory=list)


class EmbeddingCache:
    """Sentence vectors of a frozen encoder, computed once per distinct text.

    Each text is encoded on its own, with no padding: its vector then depends on the text alone,
    not on which other texts it was batched with (padding shapes move float results by ~1e-6, which
    MLP training amplified into +-1 point of test accuracy between checkouts), and it is exactly the
    vector the plug-in computes when it interprets that one utterance. ONNX Runtime does this at
    ~3 ms a text (PyTorch, the fallback without onnx/onnxruntime, at ~30 ms).

    With ``persist=True`` the vectors are also kept on disk under ``$NLI_COACH_CACHE/embeddings``
    (an ``.npz`` of texts and float32 vectors, keyed by the encoder's weight content, pooling and
    max_length), so ``nli train`` followed by ``nli evaluate --folds`` encodes each utterance once.
    """

    def __init__(
        self,
        encoder: str | Path = BUNDLED_MINILM,
        max_length: int = DEFAULT_MAX_LENGTH,
        pool_layers: Sequence[int] = (-1,),
        persist: bool = True,
        progress: bool = True,
    ):
        self.encoder_dir = resolve_encoder(encoder)
        self.max_length = max_length
        self.pool_layers = tuple(pool_layers)
        self.progress = progress
        self._vectors: dict[str, np.ndarray] = {}
        self._encode_one: Callable[[str], np.ndarray] | None = None
        self.seconds = 0.0
        self.path: Path | None = None
        if persist:
            from nli_taxonomy.onnx_runtime import cache_root, encoder_fingerprint

            key = encoder_fingerprint(self.encoder_dir, self.pool_layers)
            self.path = cache_root() / "embeddings" / f"{key}-len{max_length}-single.npz"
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
        from nli_taxonomy.atomic import atomic_path

        texts = list(self._vectors)
        with atomic_path(self.path) as tmp:
            np.savez(tmp, texts=np.array(texts, dtype=str), vectors=np.stack([self._vectors[t] for t in texts]))

    def _encoder(self) -> Callable[[str], np.ndarray]:
        if self._encode_one is None:
            try:
                from nli_taxonomy.onnx_runtime import OrtSentenceEncoder

                ort = OrtSentenceEncoder(self.encoder_dir, max_length=self.max_length, pool_layers=self.pool_layers)
                self._encode_one = lambda t: ort.embed([t])[0]
            except (ImportError, RuntimeError) as e:
                log.warning("ONNX Runtime unavailable (%s); encoding with PyTorch (slower)", e)
                from nli_taxonomy.encoder import build_sentence_encoder, embed_torch, load_tokenizer

                module = build_sentence_encoder(self.encoder_dir, self.pool_layers)
                tok = load_tokenizer(self.encoder_dir, self.max_length)
                self._encode_one = lambda t: embed_torch(module, tok, [t])[0]
        return self._encode_one

    def __call__(self, texts: Sequence[str]) -> np.ndarray:
        missing = list(dict.fromkeys(t for t in texts if t not in self._vectors))
        if missing:
            from nli_taxonomy.progress import Progress

            t0 = time.perf_counter()
            encode = self._encoder()
            try:
                with Progress("sentence vectors", total=len(missing), unit="utt", enabled=self.progress) as bar:
                    for t in missing:
                        self._vectors[t] = encode(t).astype(np.float32)
                        bar.advance()
            finally:  # an interrupted run keeps what it computed
                self.seconds += time.perf_counter() - t0
                self._save()
        if not texts:
            return np.zeros((0, encoder_hidden_size(self.encoder_dir) * len(self.pool_layers)), np.float32)
        return np.stack([self._vectors[t] for t in texts])


def _print_epoch(e: EpochLog, total: int, members: int = 1, timing: str = "") -> None:
    from tqdm import tqdm

    tqdm.write(
        (f"head {e.member}  " if members > 1 else "")
        + f"epoch {e.epoch:>3}/{total}  train_loss {e.train_loss:.4f}  val_loss {e.val_loss:.4f}  "
        f"val_acc {e.val_accuracy:.4f}{'  *best' if e.best else ''}" + (f"  [{timing}]" if timing else ""),
        file=sys.stderr,
    )


class EpochPrinter:
    """The default ``on_epoch``: an epoch line every ``log_every`` epochs, on a better epoch, and at
    least every ``every_s`` seconds (the heads together; ``line_on_best=False``: not on a better epoch), with the time per epoch, the time elapsed
    and the time left for that head: from stopping early (``patience`` epochs without a better one)
    to running every epoch. ``head_done`` says when a head of an ensemble has finished."""

    def __init__(
        self,
        epochs: int,
        patience: int,
        log_every: int,
        members: int = 1,
        every_s: float | None = None,
        prefix: str = "",
        print_line: Callable[[str], None] | None = None,
        line_on_best: bool = True,
    ) -> None:
        from nli_taxonomy.progress import HEARTBEAT_S

        self.epochs, self.patience, self.log_every, self.members = epochs, patience, log_every, members
        self.every_s = HEARTBEAT_S if every_s is None else every_s
        self.prefix, self.print_line, self.line_on_best = prefix, print_line, line_on_best
        self._lock = threading.Lock()
        self._last = -math.inf
        self._spent: dict[int, float] = {}
        self._best: dict[int, int] = {}

    def timing(self, e: EpochLog) -> str:
        from nli_taxonomy.progress import fmt_seconds

        spent = self._spent[e.member]
        per = spent / e.epoch
        most = (self.epochs - e.epoch) * per
        least = min(self.epochs - e.epoch, max(0, self.patience - (e.epoch - self._best.get(e.member, 0)))) * per
        eta = (
            fmt_seconds(most)
            if fmt_seconds(least) == fmt_seconds(most)
            else f"{fmt_seconds(least)}..{fmt_seconds(most)}"
        )
        return f"{per:.2f} s/epoch, {fmt_seconds(spent)} elapsed, eta {eta}"

    def __call__(self, e: EpochLog) -> None:
        now = time.monotonic()
        with self._lock:
            self._spent[e.member] = self._spent.get(e.member, 0.0) + e.seconds
            if e.best:
                self._best[e.member] = e.epoch
            if not (
                (e.best and self.line_on_best)
                or e.epoch % self.log_every == 0
                or e.epoch == 1
                or now - self._last >= self.every_s
            ):
                return
            self._last = now
            timing = self.timing(e)
        if self.print_line is None and not self.prefix:
            _print_epoch(e, self.epochs, self.members, timing)
        else:
            line = (
                self.prefix
                + (f"head {e.member}  " if self.members > 1 else "")
                + (f"epoch {e.epoch}/{self.epochs}  val_acc {e.val_accuracy:.4f}  [{timing}]")
            )
            (self.print_line or (lambda s: print(s, file=sys.stderr, flush=True)))(line)

    def head_done(self, member: int, fit: _HeadFit) -> _HeadFit:
        if self.members > 1:
            from nli_taxonomy.progress import fmt_seconds

            with self._lock:
                spent = self._spent.get(member, 0.0)
            line = (
                f"{self.prefix}head {member} of {self.members} done: best epoch {fit.best_epoch}/{len(fit.history)}, "
                f"val_acc {fit.best_accuracy:.4f}, {fmt_seconds(spent)}"
            )
            (self.print_line or (lambda s: print(s, file=sys.stderr, flush=True)))(line)
        return fit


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
        progress: show tqdm progress bars.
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
        ensemble_size=args.ensemble,
        max_length=args.max_length,
        seed=args.seed,
        training=args.to_dict(),
    )
    n_labels = len(config.label_names)
    y_tr, y_va = train.label_indices(taxonomy), validation.label_indices(taxonomy)
    m_tr, m_va = train.multi_hot(taxonomy), validation.multi_hot(taxonomy)
    weights = torch.from_numpy(class_weight_vector(y_tr, n_labels)) if args.class_weights else None
    log_fn = on_epoch or EpochPrinter(args.epochs, args.patience, args.log_every, args.ensemble)
    head_done = log_fn.head_done if isinstance(log_fn, EpochPrinter) else (lambda i, fit: fit)
    data = _Data(encoder_dir, train, validation, y_tr, y_va, m_tr, m_va)

    t_embed = 0.0
    if args.mode == "frozen":
        cache = (
            embeddings
            if embeddings is not None
            else EmbeddingCache(encoder_dir, args.max_length, pool_layers=args.pool_layers, progress=progress)
        )
        if cache.pool_layers != tuple(args.pool_layers) or cache.max_length != args.max_length:
            raise ValueError(
                f"the embedding cache pools layers {cache.pool_layers} at max_length {cache.max_length}, "
                f"the arguments ask for {tuple(args.pool_layers)} at {args.max_length}"
            )
        t0 = time.perf_counter()
        data.x_tr = torch.from_numpy(cache(train.texts))
        data.x_va = torch.from_numpy(cache(validation.texts))
        t_embed = time.perf_counter() - t0

    # Each head gets its own seed (init, shuffling, dropout) from one SeedSequence, so the ensemble
    # is a function of ``args.seed`` alone, whatever order the threads run in.
    member_seeds = [int(ss.generate_state(1)[0]) for ss in np.random.SeedSequence(args.seed).spawn(args.ensemble)]
    t_start = time.perf_counter()
    # The frozen-mode MLP multiplies small matrices: extra intra-op threads only add synchronisation
    # cost (badly so on a shared 2-core machine), so each head trains on one thread, and the heads
    # train side by side, one per core (torch releases the GIL inside its kernels).
    prev_threads = torch.get_num_threads()
    if args.mode == "frozen":
        torch.set_num_threads(1)
    try:
        if args.mode == "frozen":
            from concurrent.futures import ThreadPoolExecutor

            workers = min(
                args.ensemble,
                max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)),
            )
            with ThreadPoolExecutor(workers, thread_name_prefix="nli-head") as pool:
                fits = list(
                    pool.map(
                        lambda i: head_done(
                            i, _fit_head(i, member_seeds[i], args, config, data, weights, None, log_fn, progress)
                        ),
                        range(args.ensemble),
                    )
                )
        else:
            from nli_taxonomy.encoder import build_sentence_encoder

            encoder_module = build_sentence_encoder(encoder_dir, args.pool_layers)
            fits = [_fit_head(0, member_seeds[0], args, config, data, weights, encoder_module, log_fn, progress)]
    finally:
        torch.set_num_threads(prev_threads)
    train_seconds = time.perf_counter() - t_start

    clf = InstructionClassifier(
        config,
        stack_heads([f.weights for f in fits]),
        encoder_dir,
        backend="torch" if args.mode == "finetune" else "auto",
        encoder_module=fits[0].encoder_module,
    )

    # Abstention thresholds, chosen on validation (issue: "below a confidence threshold, or when the
    # top two are too close, the plug-in returns no-op").
    from nli_taxonomy.evaluation import choose_thresholds

    if args.mode == "frozen":
        val_scores = clf.scores_from_embeddings(data.x_va.numpy())
    else:
        val_scores = clf.predict_scores(validation.texts)
    thr, margin = choose_thresholds(val_scores.probs, y_va, args.min_coverage)
    config.threshold, config.margin = thr, margin
    val_acc = float((val_scores.probs.argmax(1) == y_va).mean())
    history = sorted((e for f in fits for e in f.history), key=lambda e: (e.member, e.epoch))
    result = TrainResult(
        max(f.best_epoch for f in fits),
        max(len(f.history) for f in fits),
        train_seconds,
        t_embed,
        history,
        val_acc,
        [round(f.best_accuracy, 6) for f in fits],
        [f.best_epoch for f in fits],
    )
    config.metrics = {
        "val_accuracy": round(val_acc, 6),
        "best_epoch": result.best_epoch,
        "epochs_run": result.epochs_run,
        "train_seconds": round(train_seconds, 3),
        "embed_seconds": round(t_embed, 3),
        "n_train": len(train),
        "n_validation": len(validation),
    }
    if args.ensemble > 1:
        config.metrics["heads"] = [
            {
                "val_accuracy": round(f.best_accuracy, 6),
                "val_loss": round(f.best_loss, 6),
                "best_epoch": f.best_epoch,
                "epochs_run": len(f.history),
            }
            for f in fits
        ]
    else:
        config.metrics["val_loss"] = round(fits[0].best_loss, 6)
    return clf, result


@dataclass
class _Data:
    """The labelled splits as arrays (and, frozen, their sentence vectors), shared by the heads."""

    encoder_dir: Path
    train: LabeledExamples
    validation: LabeledExamples
    y_tr: np.ndarray
    y_va: np.ndarray
    m_tr: np.ndarray
    m_va: np.ndarray
    x_tr: Any = None
    x_va: Any = None


@dataclass
class _HeadFit:
    weights: dict[str, np.ndarray]
    best_accuracy: float
    best_loss: float
    best_epoch: int
    history: list[EpochLog]
    encoder_module: Any = None


def _fit_head(member, seed, args, config, data, class_weights, encoder_module, log_fn, progress) -> _HeadFit:
    """Train one MLP head (and, fine-tuning, the encoder) with early stopping on validation."""
    import torch
    from tqdm import tqdm

    if encoder_module is None:
        torch.set_num_threads(1)  # per thread: a worker thread does not inherit the caller's setting
    gen = torch.Generator().manual_seed(seed)
    head = build_head(config, gen)
    ce = torch.nn.CrossEntropyLoss(weight=class_weights)
    bce = torch.nn.BCEWithLogitsLoss()
    params = [{"params": head.parameters(), "lr": args.lr}]
    if encoder_module is not None:
        from nli_taxonomy.encoder import load_tokenizer, tokenize

        tokenizer = load_tokenizer(data.encoder_dir, args.max_length)
        params.append({"params": encoder_module.parameters(), "lr": args.encoder_lr})
    # fused: AdamW's update in one pass over each tensor (the same algorithm). Measured on one core, a frozen-mode
    # step of batch 32: 4.0 ms with foreach (1.6 ms of it the update), 2.7 ms fused (0.5 ms).
    opt = torch.optim.AdamW(params, weight_decay=args.weight_decay, fused=True)
    train, validation = data.train, data.validation
    y_tr, m_tr = torch.from_numpy(data.y_tr), torch.from_numpy(data.m_tr)
    y_va, m_va = torch.from_numpy(data.y_va), torch.from_numpy(data.m_va)

    def batch_inputs(idx: torch.Tensor, split: str, grad: bool) -> torch.Tensor:
        if encoder_module is None:
            return (data.x_tr if split == "train" else data.x_va)[idx]
        texts = train.texts if split == "train" else validation.texts
        ids, mask = tokenize(tokenizer, [texts[int(i)] for i in idx])
        with torch.set_grad_enabled(grad):
            return encoder_module(torch.from_numpy(ids), torch.from_numpy(mask))

    def evaluate() -> tuple[float, float]:
        head.eval()
        if encoder_module is not None:
            encoder_module.eval()
        losses, correct = 0.0, 0
        with torch.no_grad():
            for s in range(0, len(validation), 128):
                idx = torch.arange(s, min(s + 128, len(validation)))
                logits, multi = head(batch_inputs(idx, "validation", False))
                yb, mb = y_va[idx], m_va[idx]
                loss = ce(logits, yb) + args.multilabel_weight * bce(multi, mb)
                losses += float(loss) * len(idx)
                correct += int((logits.argmax(1) == yb).sum())
        return losses / len(validation), correct / len(validation)

    def snapshot() -> dict[str, torch.Tensor]:
        state = {k: v.detach().clone() for k, v in head.state_dict().items()}
        if encoder_module is not None:
            state.update({"encoder." + k: v.detach().clone() for k, v in encoder_module.state_dict().items()})
        return state

    history: list[EpochLog] = []
    best = (-1.0, math.inf)
    best_state: dict[str, torch.Tensor] = {}
    best_epoch, bad_epochs = 0, 0
    desc = f"train ({args.mode})" + (f" head {member}" if args.ensemble > 1 else "")
    bar = tqdm(
        range(1, args.epochs + 1),
        desc=desc,
        unit="epoch",
        position=member if args.ensemble > 1 else None,
        disable=None if progress else True,
        file=sys.stderr,
        leave=False,
    )  # None: off when not a TTY
    for epoch in bar:
        t_ep = time.perf_counter()
        head.train()
        if encoder_module is not None:
            encoder_module.train()
        perm = torch.randperm(len(train), generator=gen)
        total = torch.zeros((), dtype=torch.float64)
        for s in range(0, len(train), args.batch_size):
            idx = perm[s : s + args.batch_size]
            logits, multi = head(batch_inputs(idx, "train", True))
            yb, mb = y_tr[idx], m_tr[idx]
            loss = ce(logits, yb) + args.multilabel_weight * bce(multi, mb)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.detach() * len(idx)
        total = float(total)
        val_loss, val_acc = evaluate()
        improved = (val_acc, -val_loss) > (best[0], -best[1])
        if improved:
            best, best_epoch, bad_epochs = (val_acc, val_loss), epoch, 0
            best_state = snapshot()
        else:
            bad_epochs += 1
        e = EpochLog(epoch, total / len(train), val_loss, val_acc, improved, time.perf_counter() - t_ep, member)
        history.append(e)
        bar.set_postfix(val_acc=f"{val_acc:.3f}", best=f"{best[0]:.3f}@{best_epoch}")
        log_fn(e)
        if bad_epochs >= args.patience:
            break
    bar.close()
    head.load_state_dict({k: v for k, v in best_state.items() if not k.startswith("encoder.")})
    if encoder_module is not None:
        encoder_module.load_state_dict(
            {k[len("encoder.") :]: v for k, v in best_state.items() if k.startswith("encoder.")}
        )
        encoder_module.eval()
    head.eval()
    weights = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in head.state_dict().items()}
    return _HeadFit(weights, best[0], best[1], best_epoch, history, encoder_module)
