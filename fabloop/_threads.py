"""Pin BLAS/OpenMP thread pools to one thread (set before numpy is imported, enforced after)."""

import os

_VARS = (
    "OPENBLAS_NUM_THREADS",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
)


def pin_threads(n: int = 1) -> None:
    """Limit numeric thread pools to ``n`` threads for this process and its children.

    Environment variables only take effect before the libraries load, so they are set first; if numpy
    was already imported, threadpoolctl caps the live pools as well.
    """
    for var in _VARS:
        os.environ.setdefault(var, str(n))
    import sys

    if "numpy" in sys.modules:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=n)
