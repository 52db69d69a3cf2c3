"""The exact bounded dense solve: against scipy's BVLS, KKT conditions, edge cases."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as la
from scipy.optimize import lsq_linear

from facefit.fitting.bounded_qp import solve_bounded_quadratic


def random_spd(rng, n):
    a = rng.normal(size=(n + 5, n)) @ np.diag(rng.uniform(0.05, 5.0, size=n))
    a[:, n // 2:] += 2.0 * rng.normal(size=(n + 5, 1))  # strongly correlated columns
    return a.T @ a + 1e-4 * np.eye(n)


def bvls(hessian, gradient, lower, upper):
    """The same problem as a bounded least-squares one: ½xᵀHx − gᵀx = ½‖Rx − R⁻ᵀg‖² + c."""
    r = la.cholesky(hessian)
    b = la.solve_triangular(r, gradient, trans="T")
    return lsq_linear(r, b, bounds=(lower, upper), method="bvls", tol=1e-14,
                      lsq_solver="exact").x


def objective(hessian, gradient, x):
    return 0.5 * x @ hessian @ x - gradient @ x


@pytest.mark.parametrize("guess", [False, True], ids=["cold", "random-guess"])
@pytest.mark.parametrize("max_iterations", [50, 1], ids=["pdas", "primal-fallback"])
@pytest.mark.parametrize("seed", range(12))
def test_bounded_quadratic_matches_bvls_and_satisfies_kkt(seed, max_iterations, guess):
    """Against scipy's BVLS; max_iterations=1 stops the primal-dual active-set method at
    once, so its fallback (the primal active-set method) must reach the optimum alone. A
    first guess of the active set (here a random, mostly wrong one) changes nothing."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(4, 60))
    hessian = random_spd(rng, n)
    gradient = rng.normal(scale=20.0, size=n)
    lower = np.where(rng.random(n) < 0.7, rng.uniform(-1.0, 0.0, n), -np.inf)
    upper = np.where(rng.random(n) < 0.7, rng.uniform(0.0, 1.0, n), np.inf)
    active = (rng.random(n) < 0.3, rng.random(n) < 0.3) if guess else None
    x = solve_bounded_quadratic(hessian, gradient, lower, upper, max_iterations=max_iterations,
                                active=active)
    reference = bvls(hessian, gradient, lower, upper)
    f, f_ref = objective(hessian, gradient, x), objective(hessian, gradient, reference)
    assert f <= f_ref + 1e-9 * abs(f_ref)
    assert np.all(x >= lower) and np.all(x <= upper)
    # KKT: zero gradient on free variables, pointing out of the box on active ones.
    grad = hessian @ x - gradient
    tol = 1e-8 * np.abs(gradient).max()
    at_lower, at_upper = x <= lower + 1e-12, x >= upper - 1e-12
    free = ~(at_lower | at_upper)
    assert np.all(np.abs(grad[free]) < tol)
    assert np.all(grad[at_lower] > -tol) and np.all(grad[at_upper] < tol)
    assert (at_lower | at_upper).any()  # the bounds matter in every case drawn


def test_bounded_quadratic_all_free_and_all_clamped():
    rng = np.random.default_rng(7)
    hessian = random_spd(rng, 10)
    gradient = rng.normal(size=10)
    free = solve_bounded_quadratic(hessian, gradient, np.full(10, -np.inf), np.full(10, np.inf))
    np.testing.assert_allclose(free, np.linalg.solve(hessian, gradient), rtol=1e-9)
    lower, upper = np.zeros(10), np.ones(10)
    # KKT of x = 0 needs Hx − g = −g ≥ 0; of x = 1 needs H1 − g ≤ 0.
    np.testing.assert_array_equal(
        solve_bounded_quadratic(hessian, -np.abs(gradient) - 1.0, lower, upper), lower)
    np.testing.assert_array_equal(
        solve_bounded_quadratic(hessian, hessian @ upper + 1.0, lower, upper), upper)
    mixed = np.where(np.arange(10) < 5, -np.abs(gradient) - 1e3, np.abs(gradient) + 1e3)
    np.testing.assert_array_equal(solve_bounded_quadratic(hessian, mixed, lower, upper),
                                  (np.arange(10) >= 5).astype(float))
