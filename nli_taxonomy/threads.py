"""The same float bits on every machine, and no thread fights: numpy's BLAS pinned to one thread where the
classifier head runs and where speech features are made.

The classifier's MLP head is a few small matrix products (one utterance: 1 x 2304 by 2304 x 256). On more
than one BLAS thread they cost more to hand out than to compute, and OpenBLAS's threads spin: on the shared
2-core machine under load the head of one utterance took 92 ms on the default threads and 0.5 ms on one
(issue 24; ``benchmarks/bench_classifier.py``), and ``interpret`` was losing its lead over bare PyTorch.

Whisper's log-mel features multiply by the mel filterbank through numpy's BLAS (OpenBLAS here), and a
BLAS matrix product sums in another order on 2 threads than on 1: the features differ in the last bit
(6e-8), and a beam decision or a score's third decimal can follow (issue 21: ``nli transcribe --ray``
gave other rows than a local run, because Ray workers run with ``OMP_NUM_THREADS=1``). CTranslate2
and ONNX Runtime are given their threads explicitly and give the same bits at 1 and 2 (measured), so
pinning BLAS inside the code makes the rows independent of every thread variable, on every path.

>>> with one_blas_thread():       # doctest: +SKIP
...     feats = extractor(audio)
"""

from __future__ import annotations

import threading
from contextlib import contextmanager
from typing import Iterator

_LOCK = threading.Lock()
_CONTROLLER = None


def _controller():
    global _CONTROLLER
    with _LOCK:
        if _CONTROLLER is None:
            from threadpoolctl import ThreadpoolController

            _CONTROLLER = ThreadpoolController()
        return _CONTROLLER


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """numpy's BLAS on one thread inside the block (about 10 us to enter, once the libraries are known)."""
    with _controller().limit(limits=1, user_api="blas"):
        yield
