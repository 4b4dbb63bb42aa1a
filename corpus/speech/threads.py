"""numpy's BLAS on one thread where speech features are made: :func:`nli_taxonomy.threads.one_blas_thread`
(it lives a floor down, where the classifier head uses it too)."""

from nli_taxonomy.threads import one_blas_thread

__all__ = ["one_blas_thread"]
