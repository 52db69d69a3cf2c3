"""What the Gauss–Newton steps share: the sparse Cholesky solve and the Jacobian products."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

import facefit.fitting.solver as solver
from facefit.fitting.solver import Jacobians, factor_spd


@pytest.fixture(params=["cholespy", "cvxopt"])
def backend(request, monkeypatch):
    """Each sparse Cholesky: cholespy (always installed) and cvxopt (facefit[cholmod])."""
    if request.param == "cvxopt":
        pytest.importorskip("cvxopt", reason="facefit[cholmod] is not installed")
    monkeypatch.setattr(solver, "_has_cvxopt", lambda: request.param == "cvxopt")
    return request.param


def spd_matrix(n: int, seed: int) -> sp.csr_matrix:
    """A sparse SPD matrix ``(n, n)``: ``BᵀB`` of a random sparse ``B`` plus a diagonal."""
    rng = np.random.default_rng(seed)
    b = sp.random(2 * n, n, density=4 / n, random_state=rng, format="csr")
    return (b.T @ b + sp.diags(rng.uniform(0.1, 1.0, n))).tocsr()


def test_factor_spd_solves_to_rounding(backend):
    matrix = spd_matrix(300, 0)
    rhs = np.random.default_rng(1).normal(size=(300, 2))
    x = factor_spd(matrix)(rhs)
    # double-precision Cholesky of a matrix with condition number ~1e3: residual ~1e-15
    assert np.linalg.norm(matrix @ x - rhs) <= 1e-12 * np.linalg.norm(rhs)
    assert factor_spd(matrix)(rhs[:, 0]).shape == (300,)


def test_reused_analysis_keeps_every_solve_its_own_matrix(backend):
    """Two matrices of one pattern share the symbolic analysis; an earlier solve function
    still solves its own matrix after the other was factored."""
    first = spd_matrix(200, 2)
    second = first.copy()
    second.data = second.data * np.random.default_rng(3).uniform(0.5, 2.0, second.nnz)
    second = ((second + second.T) / 2 + sp.identity(200)).tocsr()
    assert np.array_equal(first.indices, second.indices)   # the same pattern
    rhs = np.ones(200)
    solve_first = factor_spd(first)
    solve_second = factor_spd(second)
    for matrix, solve in ((first, solve_first), (second, solve_second), (first, solve_first)):
        assert np.linalg.norm(matrix @ solve(rhs) - rhs) <= 1e-12 * np.linalg.norm(rhs)


def test_factor_spd_refuses_an_indefinite_matrix(backend):
    matrix = sp.diags([1.0, -1.0, 2.0]).tocsr()
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        factor_spd(matrix)


def test_gram_over_the_vertices_a_metric_touches_equals_the_full_product():
    """A metric on a few vertices (landmark pairs) gives the dense product's Gram."""
    rng = np.random.default_rng(4)
    n, n_id, n_ex = 50, 6, 4
    jac = Jacobians(rng.normal(size=(n, 3, n_id)), rng.normal(size=(n, 3, n_ex)))
    weights = np.zeros(n)
    weights[[3, 17, 40]] = [0.5, 2.0, 1.0]
    metric = sp.diags(weights, format="csr")
    full = np.kron(np.diag(weights), np.eye(3))
    a = jac.identity.reshape(3 * n, n_id)
    b = jac.expression.reshape(3 * n, n_ex)
    # float32 products: ~1e-6 relative
    assert np.allclose(jac.gram(metric, 0, 1), a.T @ full @ b, rtol=1e-5, atol=1e-5)
    assert np.allclose(jac.gram(sp.identity(n, format="csr"), 1, 1), b.T @ b, rtol=1e-5,
                       atol=1e-4)
