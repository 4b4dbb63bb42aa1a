"""The paper's classifier: BERT sentence vectors -> a three-layer MLP, saved as safetensors + JSON.

Two outputs share the MLP trunk: a softmax over the taxonomy's subtypes (the primary label, the one
the plug-in acts on) and an independent sigmoid per subtype (every label an utterance carries, e.g.
Stop + Causal). A model directory holds:

* ``config.json`` - encoder reference, label names, taxonomy name + version, abstention thresholds,
  training arguments and metrics, seed (:class:`ClassifierConfig`);
* ``head.safetensors`` - the MLP weights;
* ``encoder/`` - only for a fine-tuned model: its BERT weights (safetensors) and tokenizer files.

Nothing is pickled. Inference runs the encoder and the head with ONNX Runtime (default) or the encoder with
PyTorch and the head in numpy; training (:mod:`nli_taxonomy.training`) uses the PyTorch path.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from nli_taxonomy.threads import one_blas_thread
from nli_taxonomy.encoder import BUNDLED_MINILM, DEFAULT_MAX_LENGTH, EncoderError, resolve_encoder
from nli_taxonomy.taxonomy import Taxonomy
from nli_taxonomy.atomic import atomic_path, atomic_write_json
from nli_taxonomy.config_base import ConfigBase

if TYPE_CHECKING:  # pragma: no cover
    import torch

log = logging.getLogger("nli_taxonomy")

CONFIG_NAME = "config.json"
HEAD_NAME = "head.safetensors"
ENCODER_SUBDIR = "encoder"
FORMAT_VERSION = 1
_TOKENIZER_FILES = ("tokenizer.json", "vocab.txt", "tokenizer_config.json", "special_tokens_map.json")


class ModelLoadError(ValueError):
    """A model directory is missing or corrupt; the message names the file and the problem."""


@dataclass
class ClassifierConfig(ConfigBase):
    """Everything needed to rebuild a classifier, written as ``config.json`` next to its weights."""

    label_names: list[str]
    """Subtype ids in taxonomy order: output ``i`` of both heads is ``label_names[i]``."""
    taxonomy_name: str
    taxonomy_version: str
    encoder: str = BUNDLED_MINILM
    """``bundled:all-MiniLM-L6-v2``, a path to a local BERT folder, or ``encoder`` (saved inside the model)."""
    mode: str = "frozen"
    """``frozen`` (the paper's: only the MLP is trained) or ``finetune`` (the encoder too)."""
    embedding_dim: int = 384
    hidden_sizes: list[int] = field(default_factory=lambda: [256, 128])
    dropout: float = 0.1
    ensemble_size: int = 1
    """Independent MLP heads on the same sentence vectors; their probabilities are averaged."""
    pool_layers: list[int] = field(default_factory=lambda: [-1])
    """Encoder layers whose mean-pooled token vectors are concatenated (-1 = last; 0 = embeddings)."""
    normalize: bool = True
    """L2-normalise each pooled layer vector before the MLP (all-MiniLM-L6-v2 is trained that way)."""
    max_length: int = DEFAULT_MAX_LENGTH
    threshold: float = 0.0
    """Abstain (no-op) when the top softmax probability is below this."""
    margin: float = 0.0
    """Abstain when top-1 minus top-2 probability is below this."""
    multilabel_threshold: float = 0.5
    """A label is listed in ``Instruction.labels`` when its sigmoid score reaches this."""
    seed: int = 0
    training: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION

    def validate(self) -> None:
        self._check_types()
        if self.mode not in ("frozen", "finetune"):
            raise ValueError(f"mode must be 'frozen' or 'finetune', got {self.mode!r}")
        if len(self.hidden_sizes) != 2:
            raise ValueError(
                f"the paper's MLP has three layers (two hidden sizes), got hidden_sizes={self.hidden_sizes}"
            )
        if self.ensemble_size < 1:
            raise ValueError(f"ensemble_size must be >= 1, got {self.ensemble_size}")
        if len(set(self.label_names)) != len(self.label_names) or len(self.label_names) < 2:
            raise ValueError(f"label_names must be >= 2 distinct ids, got {self.label_names}")

    def _check_types(self) -> None:
        """Each field holds what its annotation says, so a hand-edited config.json fails here, named."""

        def number(name: str, lo: float, hi: float, integer: bool = False) -> None:
            v = getattr(self, name)
            ok = isinstance(v, int) if integer else isinstance(v, (int, float))
            if isinstance(v, bool) or not ok or not lo <= v <= hi:
                kind = "an integer" if integer else "a number"
                raise ValueError(f"{name} must be {kind} in [{lo:g}, {hi:g}], got {v!r}")

        def int_list(name: str, lo: int) -> None:
            v = getattr(self, name)
            if (
                not isinstance(v, list)
                or not v
                or any(isinstance(x, bool) or not isinstance(x, int) or x < lo for x in v)
            ):
                raise ValueError(f"{name} must be a non-empty list of integers >= {lo}, got {v!r}")

        for name in ("threshold", "margin", "multilabel_threshold"):
            number(name, 0.0, 1.0)
        number("dropout", 0.0, 0.99)
        number("embedding_dim", 1, 1 << 20, integer=True)
        number("max_length", 1, 1 << 16, integer=True)
        number("ensemble_size", 1, 1024, integer=True)
        number("seed", -(1 << 63), 1 << 63, integer=True)
        int_list("hidden_sizes", 1)
        int_list("pool_layers", -(1 << 10))
        if not isinstance(self.normalize, bool):
            raise ValueError(f"normalize must be true or false, got {self.normalize!r}")
        for name in ("taxonomy_name", "taxonomy_version", "encoder", "mode"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{name} must be a string, got {getattr(self, name)!r}")
        if not isinstance(self.label_names, list) or not all(isinstance(x, str) for x in self.label_names):
            raise ValueError(f"label_names must be a list of subtype ids, got {self.label_names!r}")
        for name in ("training", "metrics"):
            if not isinstance(getattr(self, name), dict):
                raise ValueError(f"{name} must be a JSON object, got {getattr(self, name)!r}")

    @classmethod
    def from_json(cls, d: dict[str, Any], where: str) -> "ClassifierConfig":
        """:meth:`from_dict` for a model folder's ``config.json``: its errors are :class:`ModelLoadError`."""
        if isinstance(d, dict) and isinstance(d.get("format_version"), int) and d["format_version"] > FORMAT_VERSION:
            raise ModelLoadError(f"{where}: format_version {d['format_version']} is newer than this nli-coach reads")
        try:
            return cls.from_dict(d, where=where)
        except (TypeError, ValueError) as e:
            raise ModelLoadError(str(e)) from None

    @classmethod
    def for_taxonomy(cls, taxonomy: Taxonomy, **kw: Any) -> "ClassifierConfig":
        return cls(
            label_names=taxonomy.label_names, taxonomy_name=taxonomy.name, taxonomy_version=taxonomy.version, **kw
        )


def build_head(config: ClassifierConfig, generator: "torch.Generator | None" = None) -> "torch.nn.Module":
    """One three-layer MLP (two hidden layers + output) with a parallel multi-label output layer.

    ``generator`` drives its initialisation and dropout masks (default: torch's global RNG), so
    ensemble members trained side by side in threads stay deterministic. An ensemble is K of these,
    trained independently; their weights are stacked on a leading axis only when saved.
    """
    import math

    import torch
    from torch import nn

    n = len(config.label_names)
    h1, h2 = config.hidden_sizes

    class MLPHead(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.fc1 = nn.Linear(config.embedding_dim, h1)
            self.fc2 = nn.Linear(h1, h2)
            self.out = nn.Linear(h2, n)  # softmax: the primary label
            self.out_multi = nn.Linear(h2, n)  # sigmoid: every label
            self.p = config.dropout
            self.normalize = config.normalize
            self.blocks = len(config.pool_layers)
            with torch.no_grad():  # nn.Linear's default init, drawn from ``generator``
                for layer in (self.fc1, self.fc2, self.out, self.out_multi):
                    bound = 1.0 / math.sqrt(layer.in_features)
                    layer.weight.uniform_(-bound, bound, generator=generator)
                    layer.bias.uniform_(-bound, bound, generator=generator)

        def drop(self, h: torch.Tensor) -> torch.Tensor:
            if not self.training or self.p == 0:
                return h
            keep = torch.empty_like(h).bernoulli_(1.0 - self.p, generator=generator)
            return h * keep / (1.0 - self.p)

        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            if self.normalize:  # per pooled layer
                x = nn.functional.normalize(x.reshape(x.shape[0], self.blocks, -1), dim=-1).reshape(x.shape[0], -1)
            h = self.drop(torch.relu(self.fc1(x)))
            h = self.drop(torch.relu(self.fc2(h)))
            return self.out(h), self.out_multi(h)

    return MLPHead()


def stack_heads(members: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The saved layout of an ensemble: each tensor of the K members stacked on a new axis 0."""
    if len(members) == 1:
        return dict(members[0])
    return {k: np.stack([m[k] for m in members]) for k in members[0]}


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def _one_head(w: dict[str, np.ndarray], x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = np.maximum(x @ w["fc1.weight"].T + w["fc1.bias"], 0.0)
    h = np.maximum(h @ w["fc2.weight"].T + w["fc2.bias"], 0.0)
    logits = h @ w["out.weight"].T + w["out.bias"]
    multi = h @ w["out_multi.weight"].T + w["out_multi.bias"]
    return _softmax(logits), 0.5 * (1.0 + np.tanh(0.5 * multi))  # sigmoid without exp overflow


def head_forward_numpy(
    w: dict[str, np.ndarray], x: np.ndarray, normalize: bool, blocks: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """The head in numpy (eval mode): ``(softmax probabilities, sigmoid probabilities)``.

    Stacked ensemble weights (a leading member axis) give the mean of the members' probabilities.
    Members run one after another as 2-D products: BLAS takes those directly (a batched 3-D
    matmul over transposed views was ~4x slower at batch 1).
    """
    with one_blas_thread():  # small products: one BLAS thread is ~100x faster under load, and thread-count free
        return _head_forward(w, x, normalize, blocks)


def _head_forward(
    w: dict[str, np.ndarray], x: np.ndarray, normalize: bool, blocks: int
) -> tuple[np.ndarray, np.ndarray]:
    x = x.astype(np.float32, copy=False)
    if normalize:
        xb = x.reshape(x.shape[0], blocks, -1)
        x = (xb / np.maximum(np.linalg.norm(xb, axis=-1, keepdims=True), 1e-12)).reshape(x.shape[0], -1)
    if w["fc1.weight"].ndim == 2:
        return _one_head(w, x)
    outs = [_one_head({k: v[i] for k, v in w.items()}, x) for i in range(w["fc1.weight"].shape[0])]
    return np.mean([o[0] for o in outs], axis=0), np.mean([o[1] for o in outs], axis=0)


@dataclass
class Scores:
    """Classifier outputs for a batch: ``probs`` (softmax) and ``multi`` (sigmoid), both ``(n, n_labels)``."""

    probs: np.ndarray
    multi: np.ndarray


class InstructionClassifier:
    """BERT encoder + three-layer MLP. Build with :meth:`from_pretrained` or by training.

    Args:
        config: the :class:`ClassifierConfig`.
        head_weights: MLP weights (``fc1.weight`` ... ``out_multi.bias``) as float32 arrays.
        encoder_dir: local BERT folder (resolved from ``config.encoder``).
        backend: ``onnx`` (fast; the default when onnxruntime is there), ``torch``, or ``auto``.
        quantize: with ONNX, use int8 dynamic quantisation of the encoder's weights (faster, slightly less accurate).
        num_threads: inference threads (0 = library default).

    >>> clf = InstructionClassifier.from_pretrained()          # the shipped default  # doctest: +SKIP
    >>> clf.predict(["take a left"])[0]                         # doctest: +SKIP
    'turn_left'
    """

    def __init__(
        self,
        config: ClassifierConfig,
        head_weights: dict[str, np.ndarray],
        encoder_dir: Path,
        backend: str = "auto",
        quantize: bool = False,
        num_threads: int = 0,
        encoder_module: "torch.nn.Module | None" = None,
    ) -> None:
        if backend not in ("auto", "onnx", "torch"):
            raise ValueError(f"backend must be auto, onnx or torch, got {backend!r}")
        self.config = config
        self.head_weights = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in head_weights.items()}
        self.encoder_dir = encoder_dir
        self.backend = backend
        self.quantize = quantize
        self.num_threads = num_threads
        self._encoder_module = encoder_module
        self._tokenizer = None
        self._ort = None
        self._ort_head = None  # OrtHead, built on first use; False: no onnxruntime (numpy's head)

    # --- inference -------------------------------------------------------------------------
    @property
    def label_names(self) -> list[str]:
        return list(self.config.label_names)

    def _use_onnx(self) -> bool:
        if self.backend == "torch":
            return False
        if self._ort is not None:
            return True
        try:
            from nli_taxonomy.onnx_runtime import OrtSentenceEncoder

            self._ort = OrtSentenceEncoder(
                self.encoder_dir, self.quantize, self.num_threads, self.config.max_length, self.config.pool_layers
            )
            self.backend = "onnx"
            return True
        except (ImportError, RuntimeError) as e:
            if self.backend == "onnx":
                raise
            log.warning("ONNX Runtime path unavailable (%s); using PyTorch (slower)", e)
            self.backend = "torch"
            return False

    def embed(self, texts: Sequence[str], batch_size: int = 64) -> np.ndarray:
        """Sentence vectors ``(n, embedding_dim)`` from the encoder."""
        if self._use_onnx():
            return self._ort.embed(texts, batch_size)
        from nli_taxonomy.encoder import build_sentence_encoder, embed_torch, load_tokenizer

        if self.num_threads:
            import torch

            torch.set_num_threads(self.num_threads)
        if self._encoder_module is None:
            self._encoder_module = build_sentence_encoder(self.encoder_dir, self.config.pool_layers)
        if self._tokenizer is None:
            self._tokenizer = load_tokenizer(self.encoder_dir, self.config.max_length)
        self._encoder_module.eval()
        return embed_torch(self._encoder_module, self._tokenizer, texts, batch_size)

    def scores_from_embeddings(self, emb: np.ndarray) -> Scores:
        """The head on sentence vectors: ONNX Runtime's (:class:`~nli_taxonomy.onnx_runtime.OrtHead`, faster)
        unless the backend is ``torch`` or onnxruntime is missing, then numpy's (:func:`head_forward_numpy`)."""
        blocks = len(self.config.pool_layers)
        use_ort = self.backend != "torch" and len(emb) > 0
        if use_ort and self._ort_head is None:
            try:
                from nli_taxonomy.onnx_runtime import OrtHead

                self._ort_head = OrtHead(self.head_weights, self.config.normalize, blocks, self.num_threads)
            except ImportError:
                self._ort_head = False
        if use_ort and self._ort_head:
            return Scores(*self._ort_head(emb))
        probs, multi = head_forward_numpy(self.head_weights, emb, self.config.normalize, blocks)
        return Scores(probs, multi)

    def predict_scores(self, texts: Sequence[str], batch_size: int = 64) -> Scores:
        """Softmax and sigmoid probabilities for each text."""
        if len(texts) == 0:
            n = len(self.config.label_names)
            return Scores(np.zeros((0, n), np.float32), np.zeros((0, n), np.float32))
        return self.scores_from_embeddings(self.embed(texts, batch_size))

    def predict(self, texts: Sequence[str]) -> list[str]:
        """The primary subtype id of each text (no abstention; see :class:`~nli_taxonomy.interpreter.Interpreter`)."""
        p = self.predict_scores(texts).probs
        return [self.config.label_names[i] for i in p.argmax(axis=1)]

    def fingerprint(self) -> str:
        """A key that changes when what this classifier reads from a text can change: its labels, thresholds,
        head weights, pooling and encoder (its weights and the exported graph's recipe). Results made from
        its readings (an RL run's text or voice coach) are keyed by it, so a retrained model is never taken
        for the one that made them."""
        import hashlib

        from nli_taxonomy.onnx_runtime import encoder_fingerprint

        c = self.config
        h = hashlib.sha256()
        reading = {
            "labels": list(c.label_names),
            "threshold": c.threshold,
            "margin": c.margin,
            "multilabel_threshold": c.multilabel_threshold,
            "normalize": c.normalize,
            "pool_layers": list(c.pool_layers),
            "max_length": c.max_length,
            "encoder": encoder_fingerprint(self.encoder_dir, c.pool_layers),
        }
        h.update(json.dumps(reading, sort_keys=True).encode())
        for k in sorted(self.head_weights):
            h.update(k.encode())
            h.update(np.ascontiguousarray(self.head_weights[k]).tobytes())
        return h.hexdigest()[:16]

    # --- persistence -----------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``config.json`` + ``head.safetensors`` (+ ``encoder/`` when fine-tuned), atomically per file."""
        from safetensors.numpy import save_file

        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        cfg = self.config
        if cfg.mode == "finetune":
            self._save_encoder(d / ENCODER_SUBDIR)
            cfg = dataclasses.replace(cfg, encoder=ENCODER_SUBDIR)
        with atomic_path(d / HEAD_NAME) as tmp:
            save_file(
                self.head_weights, str(tmp), metadata={"format": "nli-coach-mlp-head", "version": str(FORMAT_VERSION)}
            )
        atomic_write_json(d / CONFIG_NAME, cfg.to_dict())
        return d

    def _save_encoder(self, target: Path) -> None:
        if self._encoder_module is None:
            raise RuntimeError("a fine-tuned classifier needs its encoder module to be saved")
        if target.resolve() == self.encoder_dir.resolve():
            return
        target.mkdir(parents=True, exist_ok=True)
        bert = self._encoder_module.bert
        bert.save_pretrained(str(target), safe_serialization=True)
        for name in _TOKENIZER_FILES:
            src = self.encoder_dir / name
            if src.is_file():
                shutil.copyfile(src, target / name)
        for f in target.iterdir():
            f.chmod(0o644)
        self.encoder_dir = target

    @classmethod
    def from_pretrained(
        cls, directory: str | Path | None = None, *, backend: str = "auto", quantize: bool = False, num_threads: int = 0
    ) -> "InstructionClassifier":
        """Load a model directory (default: the one shipped in ``nli_taxonomy/models/default``).

        Raises:
            ModelLoadError: the folder, ``config.json`` or ``head.safetensors`` is missing or corrupt
                (the message names the file), or the encoder it refers to cannot be found.
        """
        d = Path(directory) if directory is not None else default_model_dir()
        if not d.is_dir():
            raise ModelLoadError(f"{d}: model directory not found (train one with `nli train --out {d}`)")
        cfg_path = d / CONFIG_NAME
        if not cfg_path.is_file():
            raise ModelLoadError(f"{cfg_path}: missing; a model directory holds {CONFIG_NAME} and {HEAD_NAME}")
        try:
            raw = json.loads(cfg_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ModelLoadError(f"{cfg_path}: corrupt JSON ({e})") from None
        if not isinstance(raw, dict):
            raise ModelLoadError(f"{cfg_path}: expected a JSON object")
        config = ClassifierConfig.from_json(raw, str(cfg_path))
        head = load_head_weights(d / HEAD_NAME, config)
        enc_ref = config.encoder
        try:
            if enc_ref == ENCODER_SUBDIR or (
                enc_ref != BUNDLED_MINILM and not Path(enc_ref).is_absolute() and (d / enc_ref).is_dir()
            ):
                encoder_dir = resolve_encoder(d / enc_ref)
            else:
                encoder_dir = resolve_encoder(enc_ref)
        except EncoderError as e:
            raise ModelLoadError(f"{cfg_path}: encoder {enc_ref!r}: {e}") from None
        _check_pool_layers(config, encoder_dir, cfg_path)
        return cls(config, head, encoder_dir, backend=backend, quantize=quantize, num_threads=num_threads)


def _check_pool_layers(config: ClassifierConfig, encoder_dir: Path, where: Path) -> None:
    """``pool_layers`` must name layers the encoder has (0 = embeddings, -1 = last)."""
    try:
        depth = int(json.loads((encoder_dir / "config.json").read_text(encoding="utf-8"))["num_hidden_layers"])
    except (OSError, KeyError, ValueError, TypeError):
        return  # the encoder loader reports an unreadable encoder config itself
    bad = [i for i in config.pool_layers if not -(depth + 1) <= i <= depth]
    if bad:
        raise ModelLoadError(
            f"{where}: pool_layers {bad} out of range for the {depth}-layer encoder in {encoder_dir} "
            f"(valid: {-(depth + 1)}..{depth}; 0 = embeddings, -1 = last layer)"
        )


def load_head_weights(path: Path, config: ClassifierConfig) -> dict[str, np.ndarray]:
    """Read and shape-check ``head.safetensors`` against the config."""
    from safetensors import SafetensorError
    from safetensors.numpy import load_file

    if not path.is_file():
        raise ModelLoadError(f"{path}: missing; the MLP head weights live there")
    try:
        w = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise ModelLoadError(f"{path}: corrupt safetensors file ({e})") from None
    n = len(config.label_names)
    h1, h2 = config.hidden_sizes
    want = {
        "fc1.weight": (h1, config.embedding_dim),
        "fc1.bias": (h1,),
        "fc2.weight": (h2, h1),
        "fc2.bias": (h2,),
        "out.weight": (n, h2),
        "out.bias": (n,),
        "out_multi.weight": (n, h2),
        "out_multi.bias": (n,),
    }
    if config.ensemble_size > 1:
        want = {k: (config.ensemble_size, *shape) for k, shape in want.items()}
    for k, shape in want.items():
        if k not in w:
            raise ModelLoadError(f"{path}: tensor {k!r} missing")
        if tuple(w[k].shape) != shape:
            raise ModelLoadError(f"{path}: tensor {k!r} has shape {tuple(w[k].shape)}, config.json implies {shape}")
    return w


def default_model_dir() -> Path:
    return Path(__file__).with_name("models") / "default"
