"""Energy terms: the detail operator, Charbonnier penalty, exact gradients, IRLS surrogate."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from facefit.fitting.energies import (
    charbonnier,
    charbonnier_weights,
    data_energy,
    detail_operator,
    gaussian_prior_energy,
    regularizer_energy,
    regularizer_gradient,
)


def sphere():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    return np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int64)


def flat_grid(n: int = 7, seed: int = 0):
    """A planar jittered grid (z = 0, mm), Delaunay-triangulated so no weight is clamped."""
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(seed)
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    xy = np.c_[x.ravel(), y.ravel()] * 5.0 + rng.uniform(-0.8, 0.8, size=(n * n, 2))
    tri = Delaunay(xy)
    interior = np.ones(n * n, bool)
    interior[np.unique(tri.convex_hull)] = False
    return np.c_[xy, np.zeros(n * n)], tri.simplices.astype(np.int64), interior


def finite_difference(f, x: np.ndarray, h: float) -> np.ndarray:
    grad = np.zeros_like(x)
    for i in np.ndindex(x.shape):  # a few dozen entries of a small test array
        e = np.zeros_like(x)
        e[i] = h
        grad[i] = (f(x + e) - f(x - e)) / (2 * h)
    return grad


def test_detail_operator_rows_average_neighbours_and_annihilate_constants():
    v, f = sphere()
    op = detail_operator(v, f)
    n = len(v)
    assert op.shape == (n, n)
    np.testing.assert_allclose(op @ np.ones(n), 0.0, atol=1e-12)
    np.testing.assert_allclose(op.diagonal(), 1.0, atol=1e-12)
    off = op - sp.diags(op.diagonal())
    # Off-diagonal entries are minus the neighbour weights of a convex combination...
    assert off.max() <= 1e-15
    np.testing.assert_allclose(off.sum(axis=1).A.ravel(), -1.0, atol=1e-12)
    # ... and sit exactly on the mesh edges.
    edges = trimesh.Trimesh(v, f, process=False).edges_unique
    adjacency = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    adjacency = ((adjacency + adjacency.T) > 0).astype(float)
    pattern = (abs(off) > 0).astype(float)
    assert abs(pattern - pattern.multiply(adjacency)).sum() == 0  # no entry off an edge
    # On a sphere every detail vector points outwards (the neighbourhood average lies inside).
    detail = op @ v
    assert np.all(np.einsum("ij,ij->i", detail, v) > 0)


def test_detail_operator_is_zero_inside_a_flat_mesh_and_unit_free():
    v, f, interior = flat_grid()
    op = detail_operator(v, f)
    # Cotangent weights reproduce linear functions on a planar Delaunay mesh: no detail.
    np.testing.assert_allclose((op @ v)[interior], 0.0, atol=1e-10)
    assert np.abs((op @ v)[~interior]).max() > 0.1  # border rows are not zero: a real check
    # Row normalisation: the same mesh in metres gives the same operator (mm-free weights).
    np.testing.assert_allclose(detail_operator(v / 1000.0, f).toarray(), op.toarray(),
                               atol=1e-12)


def test_detail_operator_gives_zero_row_to_isolated_vertex():
    v, f = sphere()
    v = np.vstack([v, [[500.0, 0.0, 0.0]]])
    op = detail_operator(v, f)
    assert op[len(v) - 1].nnz == 0 or np.all(op[len(v) - 1].toarray() == 0)


def test_charbonnier_value_and_weights():
    r = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [1.0, 2.0, 2.0]])
    eps = 0.5
    expected = np.sqrt(np.array([25.0, 0.0, 9.0]) + eps**2)
    assert charbonnier(r, eps) == pytest.approx(expected.sum(), rel=1e-15)
    np.testing.assert_allclose(charbonnier_weights(r, eps), 1.0 / expected, rtol=1e-15)
    # Quadratic below ε, linear above: Φ(x) ≈ ε + ‖x‖²/2ε and Φ(x) ≈ ‖x‖.
    assert charbonnier(np.array([[1e-4, 0, 0]]), 1.0) == pytest.approx(1.0 + 0.5e-8, rel=1e-12)
    assert charbonnier(np.array([[1e4, 0, 0]]), 1.0) == pytest.approx(1e4, rel=1e-8)


@pytest.mark.parametrize("epsilon", [0.05, 1.0])
def test_regularizer_gradient_matches_central_differences(epsilon):
    rng = np.random.default_rng(3)
    v, f = sphere()
    v, f = v[:42], f[np.all(f < 42, axis=1)]  # a small patch keeps the FD loop short
    op = detail_operator(v, f)
    mean = v
    points = v + rng.normal(scale=0.3, size=v.shape)

    def energy(x):
        return regularizer_energy(x, mean, op, epsilon)

    numeric = finite_difference(energy, points, 1e-6)
    analytic = regularizer_gradient(points, mean, op, epsilon)
    # Central differences are exact to O(h²·Φ''') ≈ 1e-12 plus rounding of E/h ≈ 1e-9.
    np.testing.assert_allclose(analytic, numeric, atol=1e-6 * np.abs(analytic).max())


def test_irls_surrogate_touches_majorises_and_shares_the_gradient():
    rng = np.random.default_rng(4)
    v, f = sphere()
    op = detail_operator(v, f)
    eps = 0.1
    x0 = v + rng.normal(scale=0.5, size=v.shape)
    r0 = op @ (x0 - v)
    w = charbonnier_weights(r0, eps)
    phi0 = np.sqrt(np.einsum("ij,ij->i", r0, r0) + eps**2)
    constant = float(np.sum(phi0 - np.einsum("ij,ij->i", r0, r0) / (2 * phi0)))

    def surrogate(x):
        r = op @ (x - v)
        return 0.5 * float(np.einsum("i,ij,ij->", w, r, r)) + constant

    def energy(x):
        return regularizer_energy(x, v, op, eps)

    assert surrogate(x0) == pytest.approx(energy(x0), rel=1e-12)
    # Same gradient at x0: ∇Q = Lᵀ(ω r), which is what regularizer_gradient computes.
    grad_q = op.T @ (w[:, None] * r0)
    np.testing.assert_allclose(grad_q, regularizer_gradient(x0, v, op, eps), rtol=1e-12)
    # Majorisation: sqrt(a) ≤ sqrt(a0) + (a − a0)/(2 sqrt(a0)) for every a ≥ 0.
    for scale in (0.01, 0.5, 3.0):
        x = x0 + rng.normal(scale=scale, size=v.shape)
        assert surrogate(x) >= energy(x) - 1e-9 * energy(x)
    # And the gap is second order in the step: halving it quarters the gap.
    d = rng.normal(scale=0.05, size=v.shape)
    gaps = [surrogate(x0 + t * d) - energy(x0 + t * d) for t in (1.0, 0.5)]
    assert gaps[1] == pytest.approx(gaps[0] / 4, rel=0.05)


def test_data_energy_and_prior():
    points = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 0.0, 0.0]])
    targets = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 3.0], [5.0, 0.0, 0.0]])
    weights = np.array([2.0, 0.5, 0.0])
    assert data_energy(points, targets, weights) == pytest.approx(2.0 * 1 + 0.5 * 4)
    assert gaussian_prior_energy(np.array([2.0, 3.0, 7.0]), np.array([1.0, 3.0, np.inf])) \
        == pytest.approx(4.0 + 1.0)
