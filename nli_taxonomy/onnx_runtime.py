"""Fast inference: the sentence encoder (BERT + mean pooling) exported once to ONNX, and the MLP head, run by ONNX Runtime.

Why: a PyTorch forward of MiniLM-L6 + MLP takes ~10 ms on two cores. The export uses eager attention and ONNX
Runtime's BERT fusions (one ``Attention`` op a layer; :func:`_fuse_bert`): one utterance of the test split runs in
~2.9 ms fp32 (the default) and ~1.7 ms with int8 weights (``quantize=True``, per-channel dynamic quantisation;
opt-in, because the heads are trained on fp32 vectors). The export is made lazily, the first time a model is
used, from the local encoder folder (never downloaded), and cached under ``$NLI_COACH_CACHE`` (default
``~/.cache/nli-coach``) keyed by the encoder's weights and the graph recipe (:data:`GRAPH`), so every model
sharing an encoder shares it. The head (:class:`OrtHead`) is built in memory from its weights when a model
loads, so retraining a head never re-exports.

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
GRAPH = "bert-fused-1"  # the exported graph's recipe (export + fusion); part of every cache key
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
    key = f"{weights_digest(encoder_dir)}|opset{OPSET}|{GRAPH}|pool{layers}"
    return hashlib.sha1(key.encode()).hexdigest()[:16]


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
        # Eager attention exports the attention as plain MatMul/Softmax, the pattern ONNX Runtime's BERT
        # fusion recognises (PyTorch's SDPA export is not fused); see _fuse_bert.
        enc.bert.set_attn_implementation("eager")
        ids = torch.ones(2, 8, dtype=torch.long)
        log.info("exporting %s to ONNX (once) -> %s", encoder_dir, fp32)
        import warnings

        with atomic_path(fp32) as tmp, warnings.catch_warnings():
            warnings.simplefilter("ignore")
            raw = tmp.with_name(tmp.name + ".raw")
            try:
                torch.onnx.export(
                    enc,
                    (ids, torch.ones_like(ids)),
                    str(raw),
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
                _fuse_bert(raw, tmp, enc.bert.config)
            finally:
                raw.unlink(missing_ok=True)
    if quantize:
        from onnxruntime.quantization import QuantType, quantize_dynamic

        root = logging.getLogger()
        level = root.level
        root.setLevel(logging.ERROR)  # quantize_dynamic logs a pre-processing hint on the root logger
        try:
            with atomic_path(target) as tmp:
                quantize_dynamic(
                    str(fp32),
                    str(tmp),
                    weight_type=QuantType.QInt8,
                    per_channel=True,
                    # the fused ops (com.microsoft domain) carry no type information for the quantiser
                    extra_options={"DefaultTensorType": 1},  # onnx.TensorProto.FLOAT
                )
        finally:
            root.setLevel(level)
    return target


def _fuse_bert(raw: Path, out: Path, config) -> None:
    """Fuse ``raw``'s BERT layers (attention, embedding + LayerNorm, bias + GELU, residual + LayerNorm)
    with ONNX Runtime's transformer optimiser and write the result to ``out``.

    Why: one fused ``Attention`` op per layer instead of ~15 small ones. Measured on 2 cores, one
    9-token utterance: 2.92 -> 2.58 ms fp32, 1.79 -> 1.50 ms int8; the sentence vectors move by at
    most 3e-6 (ONNX Runtime's own graph optimisations are still applied at load time).
    """
    from onnxruntime.transformers.optimizer import optimize_model

    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # the optimiser logs each fusion on the root logger
    try:
        model = optimize_model(
            str(raw),
            model_type="bert",
            num_heads=config.num_attention_heads,
            hidden_size=config.hidden_size,
            opt_level=0,  # fusions only: ONNX Runtime optimises the rest when the session loads
        )
    finally:
        root.setLevel(level)
    fused = model.get_fused_operator_statistics().get("Attention", 0)
    if fused != config.num_hidden_layers:
        log.warning("%s: %d of %d attention layers fused", raw, fused, config.num_hidden_layers)
    model.save_model_to_file(str(out))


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
        so = _session_options(num_threads)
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


def _session_options(num_threads: int):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = num_threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    # No busy-waiting between ops: on a shared 2-core machine spinning threads fight the other
    # processes (measured under load: 10.8 -> 5.0 ms per utterance with 2 threads).
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return so


def head_graph(head_weights: dict[str, np.ndarray], normalize: bool, blocks: int = 1) -> bytes:
    """The MLP head (eval mode) as a serialised ONNX model: ``x (n, dim) -> probs, multi (n, labels)``.

    The same function as :func:`nli_taxonomy.model.head_forward_numpy`: each pooled block L2-normalised
    (``normalize``), then per member fc1 -> ReLU -> fc2 -> ReLU -> softmax(out) and sigmoid(out_multi), the
    members' probabilities averaged. Built in memory from the weights when a model loads (~25 ms), so a
    retrained head never needs an export step.
    """
    from onnx import TensorProto, helper, numpy_helper

    stacked = head_weights["fc1.weight"].ndim == 3
    members = head_weights["fc1.weight"].shape[0] if stacked else 1
    dim = head_weights["fc1.weight"].shape[-1]
    inits, nodes = [], []

    def const(name: str, value: np.ndarray) -> str:
        inits.append(numpy_helper.from_array(np.ascontiguousarray(value), name))
        return name

    x = "x"
    if normalize:
        const("blocks_shape", np.array([0, blocks, -1], dtype=np.int64))
        const("flat_shape", np.array([0, -1], dtype=np.int64))
        const("eps", np.array(1e-12, dtype=np.float32))
        nodes += [
            helper.make_node("Reshape", ["x", "blocks_shape"], ["xb"]),
            helper.make_node("ReduceL2", ["xb"], ["norm"], axes=[-1], keepdims=1),
            helper.make_node("Max", ["norm", "eps"], ["norm_eps"]),
            helper.make_node("Div", ["xb", "norm_eps"], ["xb_unit"]),
            helper.make_node("Reshape", ["xb_unit", "flat_shape"], ["x_unit"]),
        ]
        x = "x_unit"

    def linear(inp: str, member: int, layer: str, act: str | None) -> str:
        w, b = head_weights[f"{layer}.weight"], head_weights[f"{layer}.bias"]
        w, b = (w[member], b[member]) if stacked else (w, b)
        name = f"m{member}.{layer}"
        nodes.append(helper.make_node("MatMul", [inp, const(name + ".wT", w.T.astype(np.float32))], [name + ".mm"]))
        nodes.append(helper.make_node("Add", [name + ".mm", const(name + ".b", b.astype(np.float32))], [name]))
        if act is None:
            return name
        nodes.append(helper.make_node(act, [name], [f"{name}.{act.lower()}"]))
        return f"{name}.{act.lower()}"

    probs, multis = [], []
    for i in range(members):
        h = linear(linear(x, i, "fc1", "Relu"), i, "fc2", "Relu")
        nodes.append(helper.make_node("Softmax", [linear(h, i, "out", None)], [f"m{i}.probs"], axis=-1))
        probs.append(f"m{i}.probs")
        multis.append(linear(h, i, "out_multi", "Sigmoid"))
    nodes.append(helper.make_node("Mean", probs, ["probs"]))
    nodes.append(helper.make_node("Mean", multis, ["multi"]))
    n_labels = head_weights["out.bias"].shape[-1]
    graph = helper.make_graph(
        nodes,
        "nli_coach_mlp_head",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", dim])],
        [
            helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["n", n_labels]),
            helper.make_tensor_value_info("multi", TensorProto.FLOAT, ["n", n_labels]),
        ],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    model.ir_version = 8  # readable by every onnxruntime this project supports
    return model.SerializeToString()


class OrtHead:
    """The MLP head run by ONNX Runtime: ``head(x) -> (probs, multi)``, each ``(n, labels)`` float32.

    Why: ONNX Runtime's matrix-vector kernel reads the 2304 x 256 first layers faster than numpy's BLAS,
    and its threads do not spin (the reason numpy's BLAS is pinned to one thread for the head). Measured
    on 2 cores with the shipped 4-member head: one vector 0.40 -> 0.22 ms, 64 vectors 4.8 -> 2.3 ms;
    probabilities within 6e-7 of the numpy head.
    """

    def __init__(
        self, head_weights: dict[str, np.ndarray], normalize: bool, blocks: int = 1, num_threads: int = 0
    ) -> None:
        import onnxruntime as ort

        self.session = ort.InferenceSession(
            head_graph(head_weights, normalize, blocks),
            _session_options(num_threads),
            providers=["CPUExecutionProvider"],
        )

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        probs, multi = self.session.run(None, {"x": np.ascontiguousarray(x, dtype=np.float32)})
        return probs, multi
