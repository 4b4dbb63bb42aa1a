"""Fast inference: the sentence encoder (BERT + mean pooling) exported once to ONNX, run by ONNX Runtime.

Why: a PyTorch forward of MiniLM-L6 + MLP takes ~16 ms on two cores; the issue asks for <= 10 ms
per utterance. ONNX Runtime with no padding for a single utterance runs in ~3.5 ms in fp32 (the default) and ~1.5 ms with int8 weights (``quantize=True``,
per-channel dynamic quantisation; it cost about half a point of test accuracy, so it is opt-in). The export is made lazily, the first time a model is used, from the
local encoder folder (never downloaded), and cached under ``$NLI_COACH_CACHE`` (default
``~/.cache/nli-coach``) keyed by the encoder's weights, so every model sharing an encoder shares it.
The small MLP head runs in numpy (:mod:`nli_taxonomy.model`), so retraining a head never re-exports.

Exporting needs the ``onnx`` package (``pip install onnx``); running needs only ``onnxruntime``.
"""

from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from nli_taxonomy.atomic import atomic_path

from nli_taxonomy.encoder import embed_batched, load_tokenizer

log = logging.getLogger("nli_taxonomy")
OPSET = 17
TOKEN_BUDGET = 160  # padded tokens per ONNX call (rows x longest); see OrtSentenceEncoder.embed


def cache_root() -> Path:
    return Path(os.environ.get("NLI_COACH_CACHE", Path.home() / ".cache" / "nli-coach")).expanduser()


_WEIGHT_DIGESTS: dict[tuple[str, int, int], str] = {}


def weights_digest(encoder_dir: Path) -> str:
    """SHA-256 of the encoder's ``model.safetensors`` (memoised per path, size and mtime)."""
    w = (encoder_dir / "model.safetensors").resolve()
    st = w.stat()
    key = (str(w), st.st_size, st.st_mtime_ns)
    if key not in _WEIGHT_DIGESTS:
        h = hashlib.sha256()
        with open(w, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        _WEIGHT_DIGESTS[key] = h.hexdigest()
    return _WEIGHT_DIGESTS[key]


def encoder_fingerprint(encoder_dir: Path, pool_layers: Sequence[int] = (-1,)) -> str:
    """A key that changes when the encoder's weights or pooling change, and only then.

    It hashes the weights' content, not their path: every checkout and virtual environment with the
    same encoder shares one ONNX export and one sentence-vector cache (a path key made each fresh
    clone recompute its vectors, and, before vectors were batch-invariant, train a different model).
    """
    layers = ",".join(str(int(i)) for i in pool_layers)
    return hashlib.sha1(f"{weights_digest(encoder_dir)}|opset{OPSET}|pool{layers}".encode()).hexdigest()[:16]


def onnx_path(encoder_dir: Path, quantize: bool, pool_layers: Sequence[int] = (-1,)) -> Path:
    name = "encoder.int8-per-channel.onnx" if quantize else "encoder.onnx"
    return cache_root() / "onnx" / encoder_fingerprint(encoder_dir, pool_layers) / name  # int8: per-channel


def export_encoder(
    encoder_dir: Path, quantize: bool = False, out: Path | None = None, pool_layers: Sequence[int] = (-1,)
) -> Path:
    """Export ``encoder_dir`` (BERT + mean pooling) to ONNX with dynamic batch and sequence axes.

    Returns the cached file (made only if missing). Writes are atomic (:func:`nli_taxonomy.atomic.atomic_path`).
    """
    target = out or onnx_path(encoder_dir, quantize, pool_layers)
    if target.is_file():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fp32 = target if not quantize else target.with_name("encoder.onnx")
    if not fp32.is_file():
        try:
            import onnx  # noqa: F401  (torch's exporter needs it)
        except ImportError:
            raise RuntimeError("exporting the encoder to ONNX needs the onnx package: pip install onnx") from None
        import torch

        from nli_taxonomy.encoder import build_sentence_encoder

        enc = build_sentence_encoder(encoder_dir, pool_layers)
        ids = torch.ones(2, 8, dtype=torch.long)
        log.info("exporting %s to ONNX (once) -> %s", encoder_dir, fp32)
        import warnings

        with atomic_path(fp32) as tmp, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                enc,
                (ids, torch.ones_like(ids)),
                str(tmp),
                dynamo=False,
                input_names=["input_ids", "attention_mask"],
                output_names=["sentence_embedding"],
                dynamic_axes={
                    "input_ids": {0: "batch", 1: "sequence"},
                    "attention_mask": {0: "batch", 1: "sequence"},
                    "sentence_embedding": {0: "batch"},
                },
                opset_version=OPSET,
            )
    if quantize:
        from onnxruntime.quantization import QuantType, quantize_dynamic

        root = logging.getLogger()
        level = root.level
        root.setLevel(logging.ERROR)  # quantize_dynamic logs a pre-processing hint on the root logger
        try:
            with atomic_path(target) as tmp:
                quantize_dynamic(str(fp32), str(tmp), weight_type=QuantType.QInt8, per_channel=True)
        finally:
            root.setLevel(level)
    return target


class OrtSentenceEncoder:
    """Sentence vectors with ONNX Runtime: ``embed(texts) -> (n, hidden)`` float32.

    Args:
        encoder_dir: the local BERT folder the ONNX file was exported from (for its tokenizer).
        quantize: use the int8 dynamically quantised export (about 2x faster, ~0.5 point less accurate).
        num_threads: ONNX Runtime intra-op threads (0 = one per physical core).
        max_length: truncation length in tokens.
    """

    def __init__(
        self,
        encoder_dir: Path,
        quantize: bool = False,
        num_threads: int = 0,
        max_length: int = 128,
        pool_layers: Sequence[int] = (-1,),
    ) -> None:
        import onnxruntime as ort

        self.encoder_dir = encoder_dir
        self.quantize = quantize
        self.path = export_encoder(encoder_dir, quantize, pool_layers=pool_layers)
        self.tokenizer = load_tokenizer(encoder_dir, max_length)
        so = ort.SessionOptions()
        so.intra_op_num_threads = num_threads
        so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        # No busy-waiting between ops: on a shared 2-core machine spinning threads fight the other
        # processes (measured under load: 10.8 -> 5.0 ms per utterance with 2 threads).
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(self.path), so, providers=["CPUExecutionProvider"])
        except Exception as e:  # a truncated cache file: rebuild it once
            log.warning("%s: unreadable ONNX cache (%s); re-exporting", self.path, e)
            self.path.unlink(missing_ok=True)
            self.path = export_encoder(encoder_dir, quantize, pool_layers=pool_layers)
            self.session = ort.InferenceSession(str(self.path), so, providers=["CPUExecutionProvider"])

    def embed(self, texts: Sequence[str], batch_size: int = 64) -> np.ndarray:
        if len(texts) == 0:
            return np.zeros((0, 0), dtype=np.float32)

        # Tokenise once; calls of <= TOKEN_BUDGET padded tokens in length order (one text: no padding).
        # Measured on the test split in chunks of 64, 2 threads: fixed micro-batches of 16 gave
        # ~450-495 utt/s, a budget of 128-160 tokens ~530-590 (64 tokens: 446, 512: 495, 1024: 392).
        def run(ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
            return self.session.run(None, {"input_ids": ids, "attention_mask": mask})[0]

        return embed_batched(self.tokenizer, texts, run, TOKEN_BUDGET, batch_size)
