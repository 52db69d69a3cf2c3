"""Triangle-mesh primitives: face cross products, areas and normals, vertex normals,
borders and edge counts, and the closed-form 3×3 eigen-solver.

:func:`face_cross_products` is the one place the face cross product
``(v₁ − v₀) × (v₂ − v₀)`` is written; everything that needs face areas or normals (scans,
closest points, fitting, rendering, glTF export) builds on it. All functions are vectorised
over the faces; none validates its input (callers hold checked arrays, see
:mod:`facefit.geometry._arrays`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

__all__ = [
    "boundary_edges",
    "boundary_vertex_mask",
    "edge_use_counts",
    "face_border_edges",
    "face_cross_products",
    "face_normals",
    "smallest_eigenvectors",
    "triangle_areas",
    "unit_vectors",
    "vertex_normals",
]


def face_cross_products(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Cross products ``(v₁ − v₀) × (v₂ − v₀)`` of the triangles, twice their area times
    their unit normal (right-handed in the corner order).

    Parameters
    ----------
    vertices : (V, 3) float
        Positions; the result has their dtype.
    faces : (F, 3) int
        Triangles.

    Returns
    -------
    (F, 3)
    """
    v, f = vertices, faces
    return np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Areas ``(F,)`` of the triangles ``faces`` ``(F, 3)`` over ``vertices`` ``(V, 3)``
    (squared units of the vertices)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return 0.5 * np.linalg.norm(face_cross_products(v, f), axis=1)


def face_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit normals of the triangles.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int

    Returns
    -------
    (F, 3) float64
        Unit normals; zero rows for degenerate (zero-area) triangles.
    """
    cross = face_cross_products(np.asarray(vertices, dtype=np.float64), faces)
    norm = np.linalg.norm(cross, axis=1)
    out = np.zeros_like(cross)
    ok = norm > 0
    out[ok] = cross[ok] / norm[ok, None]
    return out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int

    Returns
    -------
    (V, 3) float64
        Unit normals; isolated vertices get ``(0, 0, 1)``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    cross = face_cross_products(v, f)
    # each face's cross product summed onto its three corners, per coordinate (bincount:
    # the whole normals of a 17k-vertex mesh in 7 ms, against 16 with np.add.at)
    corners = f.ravel()
    n = np.stack([np.bincount(corners, weights=np.repeat(cross[:, c], 3), minlength=len(v))
                  for c in range(3)], axis=1)
    return unit_vectors(n)


def unit_vectors(n: np.ndarray) -> np.ndarray:
    """Rows of ``n`` ``(M, 3)`` scaled to unit length ``(M, 3)``; zero rows become
    ``(0, 0, 1)``."""
    norm = np.linalg.norm(n, axis=1)
    out = np.empty_like(n)
    ok = norm > 0
    out[ok] = n[ok] / norm[ok, None]
    out[~ok] = (0.0, 0.0, 1.0)
    return out


def boundary_vertex_mask(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Vertices on an edge used by exactly one triangle (borders and holes).

    Parameters
    ----------
    faces : (F, 3) int
    n_vertices : int

    Returns
    -------
    (n_vertices,) bool
    """
    edges = boundary_edges(faces)
    mask = np.zeros(n_vertices, dtype=bool)
    mask[edges.reshape(-1)] = True
    return mask


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(B, 2) int64 edges used by exactly one triangle."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(f[:, [[1, 2], [2, 0], [0, 1]]].reshape(-1, 2), axis=1)
    counts = edge_use_counts(e)
    return e[counts == 1]


def edge_use_counts(edges: np.ndarray) -> np.ndarray:
    """(E,) how often each row of sorted ``edges`` (E, 2) occurs among all rows."""
    e = np.asarray(edges, dtype=np.int64)
    if len(e) == 0:
        return np.zeros(0, dtype=np.int64)
    # 1-D keys: np.unique(axis=0) is ~15x slower. Safe for up to ~3e9 vertices.
    key = e[:, 0] * (int(e.max()) + 1) + e[:, 1]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    return counts[inverse.reshape(-1)]


def face_border_edges(faces: np.ndarray) -> np.ndarray:
    """(F, 3) bool: the edge opposite corner k of face f is used by no other triangle."""
    e = np.sort(faces[:, [[1, 2], [2, 0], [0, 1]]].reshape(-1, 2), axis=1)
    return (edge_use_counts(e) == 1).reshape(-1, 3)


def smallest_eigenvectors(matrices: np.ndarray) -> np.ndarray:
    """Unit eigenvectors ``(M, 3)`` of the smallest eigenvalue of symmetric ``(M, 3, 3)``.

    Closed form instead of ``np.linalg.eigh``, which loops over the matrices in LAPACK
    (3× slower for 20k neighbourhoods, measured): the eigenvalues from the trigonometric
    solution of the characteristic cubic, then the eigenvector as the longest cross product
    of two rows of ``A − λI``.
    """
    a = np.asarray(matrices, dtype=np.float64)
    trace = np.trace(a, axis1=1, axis2=2) / 3.0
    shifted = a - trace[:, None, None] * np.eye(3)
    scale = np.sqrt(np.einsum("nij,nij->n", shifted, shifted) / 6.0)
    safe = np.where(scale > 0, scale, 1.0)
    b = shifted / safe[:, None, None]
    half_det = (b[:, 0, 0] * (b[:, 1, 1] * b[:, 2, 2] - b[:, 1, 2] * b[:, 2, 1])
                - b[:, 0, 1] * (b[:, 1, 0] * b[:, 2, 2] - b[:, 1, 2] * b[:, 2, 0])
                + b[:, 0, 2] * (b[:, 1, 0] * b[:, 2, 1] - b[:, 1, 1] * b[:, 2, 0])) / 2.0
    angle = np.arccos(np.clip(half_det, -1.0, 1.0)) / 3.0
    smallest = trace + 2.0 * scale * np.cos(angle + 2.0 * np.pi / 3.0)
    rows = a - smallest[:, None, None] * np.eye(3)
    crosses = np.stack([np.cross(rows[:, 0], rows[:, 1]), np.cross(rows[:, 0], rows[:, 2]),
                        np.cross(rows[:, 1], rows[:, 2])], axis=1)
    lengths = np.einsum("nkj,nkj->nk", crosses, crosses)
    best = crosses[np.arange(len(a)), np.argmax(lengths, axis=1)]
    norm = np.linalg.norm(best, axis=1)
    degenerate = norm < 1e-12 * np.maximum(np.abs(a).reshape(len(a), -1).max(axis=1), 1e-300)
    out = best / np.where(degenerate, 1.0, norm)[:, None]
    if degenerate.any():  # repeated smallest eigenvalue (a line or a point): fall back
        out[degenerate] = np.linalg.eigh(a[degenerate])[1][:, :, 0]
    return out


def connected_pieces(faces: np.ndarray, n_vertices: int) -> tuple[int, np.ndarray]:
    """Pieces of a mesh connected through shared triangle vertices.

    Parameters
    ----------
    faces : (F, 3) int
    n_vertices : int

    Returns
    -------
    n_pieces : int
    labels : (n_vertices,) int
        The piece of every vertex (a vertex in no triangle is a piece of its own).
    """
    rows = np.repeat(np.arange(len(faces)), 3)
    incidence = sp.csr_matrix((np.ones(len(rows)), (rows, np.asarray(faces).reshape(-1))),
                              shape=(len(faces), n_vertices))
    return connected_components(incidence.T @ incidence, directed=False)
