"""Cotangent and uniform Laplacians, mass matrix, detail vectors."""

from __future__ import annotations

import igl
import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from facefit.errors import InvalidInputError
from facefit.geometry.laplacian import detail, laplacian, mass_matrix, smoothed_vertices


def grid(n: int = 6, spacing: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    v = np.c_[x.ravel() * spacing, y.ravel() * spacing, np.zeros(n * n)]
    ids = np.arange(n * n).reshape(n, n)
    a, b = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel()
    c, d = ids[1:, 1:].ravel(), ids[1:, :-1].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def bumpy_sphere() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.icosphere(subdivisions=2, radius=50.0)
    rng = np.random.default_rng(0)
    return m.vertices * (1 + rng.normal(0, 0.05, (len(m.vertices), 1))), m.faces


@pytest.mark.parametrize("kind", ["cotangent", "uniform"])
@pytest.mark.parametrize("mesh", [grid, bumpy_sphere])
def test_symmetric_psd_rows_sum_to_zero(kind, mesh):
    v, f = mesh()
    lap = laplacian(v, f, kind=kind)
    assert isinstance(lap, sp.csr_matrix) and lap.shape == (len(v), len(v))
    # Exact cancellation up to float64 rounding of O(1) weights.
    np.testing.assert_allclose(lap @ np.ones(len(v)), 0.0, atol=1e-10)
    assert abs(lap - lap.T).max() < 1e-12
    eig = np.linalg.eigvalsh(lap.toarray())
    assert eig.min() > -1e-9 * eig.max()


def test_cotangent_matches_libigl_on_delaunay_mesh():
    v, f = grid()
    lap = laplacian(v, f)
    # A regular grid is Delaunay: nothing is clamped, L = -cotmatrix exactly.
    ref = -igl.cotmatrix(v, f)
    assert abs(lap - ref).max() < 1e-12


def test_flat_grid_interior_detail_is_zero():
    v, f = grid(7)
    v = v + np.array([3.0, -1.0, 5.0])
    d = detail(laplacian(v, f), v)
    interior = (v[:, 0] > 3.0) & (v[:, 0] < 3.0 + 12) & (v[:, 1] > -1.0) & (v[:, 1] < 11.0)
    assert interior.sum() == 25
    np.testing.assert_allclose(d[interior], 0.0, atol=1e-10)
    assert np.abs(d[~interior]).max() > 0.1  # the border is not flat in the 1-ring sense


def test_degenerate_and_obtuse_triangles_give_finite_psd():
    v, f = grid(4)
    v = np.vstack([v, v[5] + [1e-14, 0, 0]])  # a duplicate point -> zero-area triangle
    f = np.vstack([f, [[5, 6, 16]], [[0, 5, 16]]])
    v[10] += [0.9, 0.9, 0]  # squash neighbours into obtuse triangles
    lap = laplacian(v, f)
    assert np.all(np.isfinite(lap.data))
    off = lap - sp.diags(lap.diagonal())
    assert off.max() <= 0  # clamped weights: no positive off-diagonals
    np.testing.assert_allclose(lap @ np.ones(len(v)), 0.0, atol=1e-10)
    assert np.linalg.eigvalsh(lap.toarray()).min() > -1e-9


def test_intrinsic_delaunay_option():
    v, f = bumpy_sphere()
    lap = laplacian(v, f, intrinsic_delaunay=True)
    np.testing.assert_allclose(lap @ np.ones(len(v)), 0.0, atol=1e-9)
    assert (lap - sp.diags(lap.diagonal())).max() <= 1e-12


def test_uniform_weights_are_graph_laplacian():
    v, f = grid(3)
    lap = laplacian(v, f, kind="uniform")
    # Centre vertex of a 3x3 grid with diagonals a-c: degree 6.
    assert lap[4, 4] == 6.0
    assert set(np.unique(lap.data)) <= {-1.0, 2.0, 3.0, 4.0, 6.0}


def test_mass_matrix_sums_to_area():
    v, f = bumpy_sphere()
    area = trimesh.Trimesh(v, f, process=False).area
    for kind in ["voronoi", "barycentric"]:
        m = mass_matrix(v, f, kind=kind)
        assert m.shape == (len(v), len(v)) and m.nnz == len(v)
        assert m.diagonal().sum() == pytest.approx(area, rel=1e-9)
        assert np.all(m.diagonal() > 0)


def test_bad_arguments():
    v, f = grid(3)
    with pytest.raises(InvalidInputError):
        laplacian(v, f, kind="mean")
    with pytest.raises(InvalidInputError):
        laplacian(v, f + 100)
    with pytest.raises(InvalidInputError):
        detail(laplacian(v, f), v[:3])


def test_smoothing_keeps_a_plane_flat_and_lonely_vertices_put():
    x, y = np.meshgrid(np.arange(5.0), np.arange(5.0))
    v = np.c_[x.ravel(), y.ravel(), np.zeros(25)]
    ids = np.arange(25).reshape(5, 5)
    f = np.r_[np.c_[ids[:-1, :-1].ravel(), ids[1:, :-1].ravel(), ids[:-1, 1:].ravel()],
              np.c_[ids[1:, :-1].ravel(), ids[1:, 1:].ravel(), ids[:-1, 1:].ravel()]]
    v = np.r_[v, [[9.0, 9.0, 9.0]]]             # in no triangle
    out = smoothed_vertices(v, f, iterations=3)
    np.testing.assert_array_equal(out[:-1, 2], 0.0)
    np.testing.assert_array_equal(out[-1], [9.0, 9.0, 9.0])
    np.testing.assert_allclose(out[12], v[12])   # the centre of a symmetric grid stays
