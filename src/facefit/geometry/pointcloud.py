"""Point clouds: normals and rim points by PCA of nearest neighbours, and principal axes.

:class:`CloudNeighbourhoods` keeps one KD-tree per cloud and computes the normal and the
rim flag of a point when first asked for it, with exactly the values the whole-cloud
functions :func:`estimate_point_normals` and :func:`cloud_boundary_mask` give.
"""

from __future__ import annotations

import threading

import numpy as np
from scipy.spatial import cKDTree

from facefit.geometry.mesh import smallest_eigenvectors, unit_vectors

__all__ = [
    "CLOUD_NEIGHBOURS",
    "CloudNeighbourhoods",
    "cloud_boundary_mask",
    "estimate_point_normals",
    "principal_axes",
    "separated_pieces",
]


def estimate_point_normals(
    points: np.ndarray, *, k: int = 16, viewpoint: np.ndarray | None = None,
    neighbours: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Unit normals of a point cloud by PCA of the ``k`` nearest neighbours.

    Parameters
    ----------
    points : (V, 3) float
    k : int
        Neighbours per point (including itself).
    viewpoint : (3,) float, optional
        Normals are flipped to face it. Default: oriented away from the centroid, which is
        outwards for a head or an open face scan.
    neighbours : ((V, k), (V, k)), optional
        A precomputed ``cKDTree.query(points, k)`` result (distances, indices).

    Returns
    -------
    (V, 3) float64
    """
    p = np.asarray(points, dtype=np.float64)
    if neighbours is None:
        k = int(min(max(k, 3), len(p)))
        neighbours = cKDTree(p).query(p, k=k, workers=-1)
    nb, centroid = _neighbourhoods(np.ascontiguousarray(p.T), neighbours[1])
    return _pca_normals(nb, centroid, p, viewpoint=viewpoint, centre=p.mean(0))


def _neighbourhoods(points: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The neighbours' coordinates ``(3, M, k)`` of ids ``idx`` ``(M, k)`` into the
    per-coordinate ``points`` ``(3, V)``, and their centroids ``(3, M)``."""
    nb = np.empty((3, *idx.shape))
    for c in range(3):
        np.take(points[c], idx, out=nb[c])
    return nb, nb.sum(axis=2) / idx.shape[1]


def _pca_normals(nb: np.ndarray, centroid: np.ndarray, rows: np.ndarray, *,
                 viewpoint: np.ndarray | None, centre: np.ndarray) -> np.ndarray:
    """Unit PCA normals ``(M, 3)`` at ``rows`` ``(M, 3)`` from their neighbourhoods
    (:func:`_neighbourhoods`), flipped to face ``viewpoint`` (else away from ``centre``).
    Row by row, so any subset of points gets the values the whole cloud does."""
    x, y, z = nb - centroid[:, :, None]
    xx, xy, xz = (np.einsum("nk,nk->n", x, c) for c in (x, y, z))
    yy, yz, zz = np.einsum("nk,nk->n", y, y), np.einsum("nk,nk->n", y, z), \
        np.einsum("nk,nk->n", z, z)
    cov = np.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], axis=1).reshape(-1, 3, 3)
    normals = smallest_eigenvectors(cov)
    towards = (np.asarray(viewpoint, dtype=np.float64) - rows if viewpoint is not None
               else rows - centre)
    normals[np.einsum("ij,ij->i", normals, towards) < 0] *= -1.0
    return unit_vectors(normals)


def _rim_flags(centroid: np.ndarray, rows: np.ndarray, normals: np.ndarray,
               dist: np.ndarray) -> np.ndarray:
    """:func:`cloud_boundary_mask` of ``rows`` ``(M, 3)`` with their neighbours' centroids
    ``(3, M)``, their unit normals and their neighbours' distances ``(M, k)``."""
    offset = centroid.T - rows
    offset -= np.einsum("ij,ij->i", offset, normals)[:, None] * normals
    radius = dist[:, -1]
    # Inside a uniformly sampled disc the neighbour centroid is ~0; at a straight rim it is
    # 4/(3π) ≈ 0.42 of the neighbourhood radius. 0.25 separates the two with margin for noise.
    return np.linalg.norm(offset, axis=1) > 0.25 * np.maximum(radius, 1e-12)


def cloud_boundary_mask(points: np.ndarray, normals: np.ndarray, *, k: int = 16,
                        neighbours: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Points at the rim of a sampled surface: their neighbours lie mostly on one side.

    Parameters
    ----------
    points : (V, 3) float
    normals : (V, 3) float
    k : int
        Neighbours used.
    neighbours : ((V, k), (V, k)), optional
        A precomputed ``cKDTree.query(points, k)`` result (distances, indices).

    Returns
    -------
    (V,) bool
    """
    p = np.asarray(points, dtype=np.float64)
    if neighbours is None:
        k = int(min(max(k, 4), len(p)))
        neighbours = cKDTree(p).query(p, k=k, workers=-1)
    dist, idx = neighbours
    _, centroid = _neighbourhoods(np.ascontiguousarray(p.T), idx)
    return _rim_flags(centroid, p, np.asarray(normals, dtype=np.float64), dist)


#: Neighbours per point behind a point cloud's normals and rim flags.
CLOUD_NEIGHBOURS = 16


class CloudNeighbourhoods:
    """A point cloud's ``k`` nearest neighbours per point, with the PCA normal and the rim
    flag each gives, computed for the points asked for and kept.

    A tracked 20k-point frame is only asked for the few thousand points the model's face
    lands on, so the neighbour search and the PCA run on those; asking for all of them
    gives exactly what :func:`estimate_point_normals` and :func:`cloud_boundary_mask`
    compute for the whole cloud.

    Parameters
    ----------
    points : (V, 3) float
        The cloud (mm).
    normals : (V, 3) float, optional
        Normals that came with the cloud (normalised here); PCA normals otherwise.
    k : int
        Neighbours per point, itself included (at most ``V``).

    Attributes
    ----------
    tree : scipy.spatial.cKDTree
        Over ``points``; the closest-point index of the cloud shares it.
    given_normals : (V, 3) float64 or None
        The normals given, normalised.
    """

    def __init__(self, points: np.ndarray, *, normals: np.ndarray | None = None,
                 k: int = CLOUD_NEIGHBOURS):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        n = len(self.points)
        self.k = int(min(k, n))
        # sliding-midpoint splits and 32-point leaves: the same neighbours, a third less
        # time to build, and queries of a tracked frame no slower (20k points, measured)
        self.tree = cKDTree(self.points, leafsize=32, balanced_tree=False)
        self.centre = self.points.mean(0)
        self._coordinates = np.ascontiguousarray(self.points.T)  # (3, V): fast gathers
        self.given_normals = None if normals is None else unit_vectors(
            np.asarray(normals, dtype=np.float64))
        self._normals = (np.zeros((n, 3)) if self.given_normals is None
                         else self.given_normals)
        self._rim = np.zeros(n, dtype=bool)
        self._known = np.zeros(n, dtype=bool)
        self._lock = threading.Lock()  # tracking computes a frame's ahead in a thread

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_lock"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.points)

    def ensure(self, ids: np.ndarray) -> None:
        """Compute the normals and rim flags of the points ``ids`` that lack them."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if self._known[ids].all():
            return
        with self._lock:
            self._compute(np.unique(ids[~self._known[ids]]))

    def _compute(self, todo: np.ndarray) -> None:
        rows = self.points[todo]
        dist, idx = self.tree.query(rows, k=self.k, workers=-1 if len(todo) >= 20_000 else 1)
        dist, idx = dist.reshape(len(todo), -1), idx.reshape(len(todo), -1)
        nb, centroid = _neighbourhoods(self._coordinates, idx)
        if self.given_normals is None:
            self._normals[todo] = _pca_normals(nb, centroid, rows, viewpoint=None,
                                               centre=self.centre)
        self._rim[todo] = _rim_flags(centroid, rows, self._normals[todo], dist)
        self._known[todo] = True

    def normals_at(self, ids: np.ndarray) -> np.ndarray:
        """Unit normals ``(Q, 3)`` of the points ``ids`` ``(Q,)``."""
        self.ensure(ids)
        return self._normals[ids]

    def rim_at(self, ids: np.ndarray) -> np.ndarray:
        """``(Q,)`` bool: the points ``ids`` lie at the rim of the sampled surface."""
        self.ensure(ids)
        return self._rim[ids]

    @property
    def normals(self) -> np.ndarray:
        """Unit normals ``(V, 3)`` of every point."""
        self.ensure(np.arange(len(self.points)))
        return self._normals

    @property
    def rim(self) -> np.ndarray:
        """``(V,)`` bool rim flags of every point."""
        self.ensure(np.arange(len(self.points)))
        return self._rim


def principal_axes(points: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Principal axes of a point set (PCA of its weighted covariance).

    Parameters
    ----------
    points : (P, 3) float
    weights : (P,) float, optional
        Non-negative weights; default all 1.

    Returns
    -------
    (3, 3) float64
        The axes as columns, largest variance first, right-handed (det = +1).
    """
    w = np.ones(len(points)) if weights is None else weights
    c = np.average(points, axis=0, weights=w)
    cov = ((points - c) * w[:, None]).T @ (points - c) / w.sum()
    _, vecs = np.linalg.eigh(cov)
    axes = vecs[:, ::-1]
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return axes


def separated_pieces(points: np.ndarray, *, gap_factor: float = 4.0,
                     min_fraction: float = 0.05, min_extent_mm: float = 60.0,
                     max_pieces: int = 3) -> list[np.ndarray]:
    """The pieces of a point set that lie apart from one another, largest first.

    Points are connected when closer than ``gap_factor`` times the median distance from a
    point to its nearest neighbour; a piece is a connected set. Only pieces that could hold
    a face are returned: at least ``min_fraction`` of the points and ``min_extent_mm``
    across. Stray points (a cloud's outliers) and small objects are left out, so a caller
    can look for the face in each piece rather than in the whole scene.

    Parameters
    ----------
    points : (P, 3) float
        A thinned scan (mm): a few thousand points are enough.
    gap_factor, min_fraction, min_extent_mm, max_pieces : float, float, float, int
        See above; at most ``max_pieces`` are returned.

    Returns
    -------
    list of (P_i,) int64
        Indices into ``points`` of each piece, largest first; empty when no piece qualifies.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return []
    tree = cKDTree(p)
    nearest, _ = tree.query(p, k=2)
    radius = gap_factor * float(np.median(nearest[:, 1]))
    pairs = tree.query_pairs(radius, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                       shape=(len(p), len(p)))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    pieces = []
    for label in np.argsort(-sizes, kind="stable")[:max_pieces]:
        if sizes[label] < min_fraction * len(p):
            break
        ids = np.flatnonzero(labels == label)
        if float(np.ptp(p[ids], axis=0).max()) >= min_extent_mm:
            pieces.append(ids)
    return pieces
