"""The process settings of the fitting loops (facefit._runtime)."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from facefit._runtime import _set_huge_pages, fitting_runtime, with_fitting_runtime


def _blas_threads() -> set[int]:
    return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}


@pytest.mark.parametrize("outside", [True, False])
def test_fitting_runtime_sets_and_restores(outside):
    if _set_huge_pages(outside) is None:
        pytest.skip("this numpy has no huge-page switch")
    try:
        with fitting_runtime():
            assert _set_huge_pages(False) is False  # the hint is off inside
            assert _blas_threads() == {1}
        assert _set_huge_pages(outside) is outside  # and back to what it was
    finally:
        _set_huge_pages(True)  # numpy's default


def test_fitting_runtime_restores_after_an_error():
    if _set_huge_pages(True) is None:
        pytest.skip("this numpy has no huge-page switch")
    with pytest.raises(RuntimeError, match="inside"), fitting_runtime():
        raise RuntimeError("inside")
    assert _set_huge_pages(True) is True


def test_decorator_runs_the_function_inside():
    @with_fitting_runtime
    def product(a, b):
        """Doc kept."""
        assert _set_huge_pages(False) is False
        return a @ b

    a = np.arange(6.0).reshape(2, 3)
    np.testing.assert_array_equal(product(a, a.T), a @ a.T)
    assert product.__doc__ == "Doc kept."
