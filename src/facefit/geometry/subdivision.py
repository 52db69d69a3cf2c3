"""Midpoint (1-to-4) subdivision as a sparse linear operator on per-vertex data."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def midpoint_subdivision(faces: np.ndarray, n_vertices: int) -> tuple[sp.csr_matrix, np.ndarray]:
    """Split every triangle into four at its edge midpoints.

    Parameters
    ----------
    faces : (F, 3) int
        Triangles.
    n_vertices : int
        Number of vertices ``N`` (unreferenced vertices are kept).

    Returns
    -------
    operator : (N + E, N) scipy.sparse.csr_matrix
        Maps per-vertex data of the coarse mesh to the fine one: the first ``N`` rows are
        the identity (old vertices keep their ids), the next ``E`` rows average the two ends
        of each unique edge.
    faces : (4F, 3) int64
        The fine triangles, orientation preserved.
    """
    faces = np.asarray(faces, dtype=np.int64)
    corners = faces[:, [[1, 2], [2, 0], [0, 1]]].reshape(-1, 2)  # edge opposite each corner
    edges, inverse = np.unique(np.sort(corners, axis=1), axis=0, return_inverse=True)
    mid = (n_vertices + inverse.reshape(-1, 3)).astype(np.int64)  # midpoint id per (face, corner)
    a, b, c = faces.T
    ma, mb, mc = mid.T  # midpoints opposite a, b, c
    fine = np.concatenate([
        np.stack([a, mc, mb], 1),
        np.stack([mc, b, ma], 1),
        np.stack([mb, ma, c], 1),
        np.stack([ma, mb, mc], 1),
    ])
    n_edges = len(edges)
    rows = np.concatenate([np.arange(n_vertices), np.repeat(n_vertices + np.arange(n_edges), 2)])
    cols = np.concatenate([np.arange(n_vertices), edges.reshape(-1)])
    vals = np.concatenate([np.ones(n_vertices), np.full(2 * n_edges, 0.5)])
    operator = sp.csr_matrix((vals, (rows, cols)), shape=(n_vertices + n_edges, n_vertices))
    return operator, fine


def repeated_midpoint_subdivision(faces: np.ndarray, n_vertices: int, levels: int
                                  ) -> tuple[sp.csr_matrix, np.ndarray]:
    """:func:`midpoint_subdivision` applied ``levels`` times, as one operator.

    Returns
    -------
    operator : (N', N) scipy.sparse.csr_matrix
        Coarse per-vertex data → the finest mesh (the identity for ``levels = 0``).
    faces : (4^levels F, 3) int64
    """
    operator = sp.identity(n_vertices, format="csr")
    faces = np.asarray(faces, dtype=np.int64)
    for _ in range(int(levels)):
        step, faces = midpoint_subdivision(faces, operator.shape[0])
        operator = (step @ operator).tocsr()
    return operator, faces
