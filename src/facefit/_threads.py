"""Thread-pool policy for the fitting loops."""

from __future__ import annotations

import functools

from threadpoolctl import threadpool_limits


def single_threaded_blas(func):
    """Run ``func`` with BLAS limited to one thread.

    The fitting loops make many mid-sized dense products and factorisations between sparse
    (CHOLMOD) and libigl calls that have thread pools of their own. Measured on a 2-core
    machine, a multi-threaded OpenBLAS spinning against those pools made a 426 × 426
    Cholesky 50× slower (0.37 s instead of 7 ms); one BLAS thread is never far behind.
    """

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with threadpool_limits(limits=1, user_api="blas"):
            return func(*args, **kwargs)

    return wrapper
