"""Process settings for facefit's heavy numeric work (the fits, and the writers that render
and measure their results): one BLAS thread, numpy's arrays on small pages."""

from __future__ import annotations

import contextlib
import functools

import numpy as np
from threadpoolctl import threadpool_limits


def _set_huge_pages(enabled: bool) -> bool | None:
    """Ask numpy to hint (or not) transparent huge pages for its large arrays; returns the
    previous setting, ``None`` where this numpy has no such switch."""
    switch = getattr(getattr(np, "_core", None), "multiarray", None)
    switch = getattr(switch, "_set_madvise_hugepage", None)
    return None if switch is None else bool(switch(enabled))


@contextlib.contextmanager
def fitting_runtime():
    """Run a block of fitting work with BLAS on one thread and without numpy's huge-page
    hint; both settings are restored afterwards.

    One BLAS thread: the fitting loops make many mid-sized dense products and
    factorisations between sparse (CHOLMOD) and libigl calls that have thread pools of their
    own. Measured on a 2-core machine, a multi-threaded OpenBLAS spinning against those
    pools made a 426 × 426 Cholesky 50× slower (0.37 s instead of 7 ms); one BLAS thread is
    never far behind.

    Small pages: an outer iteration allocates and frees tens of arrays of 10–100 MB (lifted
    Jacobian rows, Grams' operands, instances), each a fresh mapping that the kernel must
    fill on first touch. With numpy's default ``madvise(MADV_HUGEPAGE)`` on such arrays and
    the usual ``defrag=madvise`` setting, every 2 MB fault may compact memory first:
    personalising four scans spent 5.2–5.8 s of system time in those faults (13.9–16.3 s
    wall); on 4 kB pages 0.6–0.9 s (10.3–12.1 s wall), results bit for bit the same.
    """
    with threadpool_limits(limits=1, user_api="blas"):
        previous = _set_huge_pages(False)
        try:
            yield
        finally:
            if previous is not None:
                _set_huge_pages(previous)


def with_fitting_runtime(func):
    """Decorator form of :func:`fitting_runtime`."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with fitting_runtime():
            return func(*args, **kwargs)

    return wrapper
