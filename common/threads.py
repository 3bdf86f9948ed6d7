"""One BLAS thread for work on small matrices.

OpenBLAS splits every matrix product over all cores; on matrices of hundreds x tens its
threads' start-up and hand-over cost more than they save, many times over on a busy machine
(measured on the 2-core machine: the calibration's LM 5x faster on one thread; the FK seed
network's L-BFGS training 86 s of CPU on two threads under load, ~4 s on one). The limit is
threadpoolctl's (the library scikit-learn and numpy's users rely on for this), for the call
only: a caller's own setting is restored afterwards.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

from threadpoolctl import threadpool_limits


def single_threaded_blas(fn: Callable) -> Callable:
    """``fn`` run with one BLAS thread (a decorator)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with threadpool_limits(limits=1, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapper
