"""Mesh Laplacians (cotangent and uniform), mass matrices and detail vectors.

Sign convention: ``L`` is positive semi-definite (``L = −cotmatrix`` of libigl), so the
Laplacian energy is ``xᵀ L x ≥ 0`` and ``L @ V`` points from a vertex's neighbourhood
average towards the vertex (outwards on convex parts).

Robustness of the cotangent weights: each interior edge gets ``w_ij = ½(cot α + cot β)``.
Triangles with (near) zero area have unbounded cotangents; their contribution is set to 0
(they carry no area, so no energy). Edges whose summed weight is negative (both opposite
angles obtuse — the mesh is not Delaunay there) are clamped to 0. With non-negative weights
``L`` is a weighted graph Laplacian: symmetric, PSD and ``L·1 = 0`` exactly. On a Delaunay mesh
(e.g. a regular grid) nothing is clamped and ``L`` is the exact cotangent Laplacian, so flat
regions have zero detail. ``intrinsic_delaunay=True`` instead uses libigl's intrinsic Delaunay
cotangent Laplacian (all weights ≥ 0 by construction, for edge-manifold meshes).
"""

from __future__ import annotations

import logging

import igl
import numpy as np
import scipy.sparse as sp

from facefit.errors import InvalidInputError
from facefit.geometry._arrays import as_faces, as_points
from facefit.geometry.mesh import triangle_areas

__all__ = ["detail", "laplacian", "mass_matrix"]

log = logging.getLogger(__name__)


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = as_points(vertices, "vertices", finite=True, contiguous=True)
    return v, as_faces(faces, len(v))


def _cotangents(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(F, 3) cotangent of the angle at each corner; 0 for degenerate triangles."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    # Corner k's angle is between the two edges leaving it.
    e_out = np.stack([b - a, c - b, a - c], axis=1)  # edge k -> k+1
    e_in = np.stack([c - a, a - b, b - c], axis=1)  # edge k -> k-1
    dot = np.einsum("fki,fki->fk", e_out, e_in)
    cross = np.linalg.norm(np.cross(e_out, e_in), axis=2)
    scale = np.einsum("fki,fki->fk", e_out, e_out) + np.einsum("fki,fki->fk", e_in, e_in)
    # |cross| below 1e-12 of the squared edge lengths: the angle is within ~1e-12 rad of 0 or
    # π, the cotangent would exceed 1e12 and be rounding noise.
    ok = cross > 1e-12 * np.maximum(scale, 1e-300)
    return np.where(ok, dot / np.where(ok, cross, 1.0), 0.0)


def laplacian(
    vertices: np.ndarray,
    faces: np.ndarray,
    *,
    kind: str = "cotangent",
    intrinsic_delaunay: bool = False,
) -> sp.csr_matrix:
    """Symmetric positive semi-definite mesh Laplacian.

    Parameters
    ----------
    vertices : (N, 3) float
        Positions (mm).
    faces : (F, 3) int
        Triangles.
    kind : {"cotangent", "uniform"}
        Cotangent weights (robust, see module notes) or 1 per edge (graph Laplacian).
    intrinsic_delaunay : bool
        For ``"cotangent"``: use libigl's intrinsic Delaunay cotangent Laplacian.

    Returns
    -------
    (N, N) scipy.sparse.csr_matrix
        ``L`` with ``L @ ones = 0``, ``L = Lᵀ``, ``xᵀ L x ≥ 0``; unreferenced vertices get
        empty rows.
    """
    v, f = _check_mesh(vertices, faces)
    n = len(v)
    if kind == "uniform":
        e = np.sort(f[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
        e = np.unique(e[:, 0] * n + e[:, 1])
        i, j = e // n, e % n
        w = np.ones(len(i))
    elif kind == "cotangent":
        if intrinsic_delaunay:
            cot = igl.intrinsic_delaunay_cotmatrix(v, f)[0]
            off = sp.triu(sp.csr_matrix(cot), k=1).tocoo()
            i, j, w = off.row.astype(np.int64), off.col.astype(np.int64), off.data
        else:
            cot = _cotangents(v, f)
            # The weight of edge (k+1, k+2) comes from the angle at corner k.
            i = f[:, [1, 2, 0]].reshape(-1)
            j = f[:, [2, 0, 1]].reshape(-1)
            w = 0.5 * cot.reshape(-1)
        w = np.where(np.isfinite(w), w, 0.0)
    else:
        raise InvalidInputError(f"kind must be 'cotangent' or 'uniform', got {kind!r}")
    lo, hi = np.minimum(i, j), np.maximum(i, j)
    weights = sp.coo_matrix((w, (lo, hi)), shape=(n, n)).tocsr()  # sums both triangles
    weights.sum_duplicates()
    negative = weights.data < 0
    if negative.any():
        log.debug("laplacian: clamped %d negative cotangent edge weights", int(negative.sum()))
        weights.data[negative] = 0.0
    weights = weights + weights.T
    degree = np.asarray(weights.sum(axis=1)).ravel()
    lap = sp.diags(degree) - weights
    return sp.csr_matrix(lap)


def mass_matrix(
    vertices: np.ndarray, faces: np.ndarray, *, kind: str = "voronoi"
) -> sp.csr_matrix:
    """Diagonal lumped mass (vertex area) matrix.

    Parameters
    ----------
    vertices : (N, 3) float
    faces : (F, 3) int
    kind : {"voronoi", "barycentric"}
        libigl's hybrid Voronoi areas (falling back to barycentric for any vertex where they
        are not finite or not positive, e.g. around degenerate triangles) or one third of
        each incident triangle's area.

    Returns
    -------
    (N, N) scipy.sparse.csr_matrix
        Diagonal, entries in mm², summing to the surface area.
    """
    v, f = _check_mesh(vertices, faces)
    area = triangle_areas(v, f)
    bary = np.bincount(f.reshape(-1), weights=np.repeat(area / 3.0, 3), minlength=len(v))
    if kind == "barycentric":
        diag = bary
    elif kind == "voronoi":
        m = igl.massmatrix(v, f, igl.MASSMATRIX_TYPE_VORONOI)
        diag = np.asarray(m.diagonal()).ravel()
        bad = ~np.isfinite(diag) | (diag < 0) | ((diag == 0) & (bary > 0))
        diag = np.where(bad, bary, diag)
    else:
        raise InvalidInputError(f"kind must be 'voronoi' or 'barycentric', got {kind!r}")
    return sp.diags(diag).tocsr()


def detail(lap: sp.spmatrix, vertices: np.ndarray) -> np.ndarray:
    """Detail (differential coordinate) vectors ``δ = L @ V``.

    Parameters
    ----------
    lap : (N, N) sparse
        A Laplacian from :func:`laplacian`.
    vertices : (N, 3) float

    Returns
    -------
    (N, 3) float64
    """
    v = np.asarray(vertices, dtype=np.float64)
    if lap.shape != (len(v), len(v)):
        raise InvalidInputError(f"Laplacian {lap.shape} does not match {len(v)} vertices")
    return np.asarray(lap @ v)


def smoothed_vertices(vertices: np.ndarray, faces: np.ndarray, *, iterations: int = 2,
                      step: float = 0.5) -> np.ndarray:
    """The vertices ``(V, 3)`` after ``iterations`` steps of umbrella smoothing, each moving a
    vertex ``step`` of the way to the mean of its edge neighbours (the uniform Laplacian;
    vertices in no triangle stay). For normals that follow a scan's shape, not its noise."""
    lap = laplacian(vertices, faces, kind="uniform")
    degree = lap.diagonal()
    inverse = sp.diags(np.where(degree > 0, 1.0 / np.maximum(degree, 1e-300), 0.0))
    out = np.asarray(vertices, dtype=np.float64).copy()
    for _ in range(iterations):
        out -= step * (inverse @ (lap @ out))   # x + step (mean of neighbours − x)
    return out
