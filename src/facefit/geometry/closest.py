"""Closest points on a scan: the data term of the fitting.

One :class:`ClosestPoints` index per scan is built once (libigl's AABB tree over the
triangles, exact in float64, plus a scipy KD-tree over the vertices) and answers many queries
at once. For point clouds the "surface" is the set of points with their tangent planes.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass

import igl
import numpy as np
from scipy.spatial import cKDTree

from facefit.errors import InvalidInputError
from facefit.geometry._arrays import as_faces, as_points
from facefit.geometry.mesh import face_border_edges, face_normals, vertex_normals
from facefit.geometry.morton import morton_order
from facefit.geometry.pointcloud import CloudNeighbourhoods, estimate_point_normals
from facefit.geometry.scan import scan_normals

__all__ = ["ClosestPointResult", "ClosestPoints", "paper_distance"]

#: Barycentric tolerance for "the closest point lies on this edge / at this vertex". Closest
#: points on an edge come out of the AABB query with a zero coordinate up to rounding (~1e-12).
BARY_TOL = 1e-7

#: Fewer queries than this are asked in their own order (sorting would cost more).
MORTON_MIN_QUERIES = 1000


@dataclass
class ClosestPointResult:
    """Closest-point answers for ``Q`` query points (arrays in the scan frame, mm).

    Attributes
    ----------
    vertex_index : (Q,) int64
        Closest scan vertex.
    vertex_point : (Q, 3) float64
        Its position ``t_m``.
    face_index : (Q,) int64
        Triangle of the closest surface point; -1 for point clouds.
    surface_point : (Q, 3) float64
        Closest point on the surface (the closest vertex for clouds).
    barycentric : (Q, 3) float64
        Of ``surface_point`` in its triangle (``(1, 0, 0)`` for clouds).
    plane_point : (Q, 3) float64
        Projection ``p_m`` of the query onto the plane of that triangle (for clouds, the
        tangent plane of the closest point).
    normal : (Q, 3) float64
        Unit normal of that triangle (vertex normal for clouds).
    on_boundary : (Q,) bool
        The closest surface point lies on a border/hole edge or a border vertex.
    distance : (Q,) float64
        Distance from the query to ``surface_point``.
    """

    vertex_index: np.ndarray
    vertex_point: np.ndarray
    face_index: np.ndarray
    surface_point: np.ndarray
    barycentric: np.ndarray
    plane_point: np.ndarray
    normal: np.ndarray
    on_boundary: np.ndarray
    distance: np.ndarray

    def subset(self, mask: np.ndarray) -> ClosestPointResult:
        """The answers for ``mask`` (bool or index array) only."""
        return ClosestPointResult(**{k: v[mask] for k, v in self.__dict__.items()})


class ClosestPoints:
    """Closest-point index over a triangle mesh or a point cloud, built once.

    Parameters
    ----------
    vertices : (V, 3) float
        Scan vertices (mm).
    faces : (F, 3) int or None
        Triangles; ``None`` or empty for a point cloud.
    normals : (V, 3) float, optional
        Vertex normals for point clouds (estimated by PCA when absent). Ignored for meshes,
        whose triangle normals follow the winding.
    boundary_vertices : (V,) bool, optional
        Border vertices; computed from the triangles for meshes, none for clouds unless given.
    neighbourhoods : CloudNeighbourhoods, optional
        For a point cloud (over these ``vertices``): the source of the normals and the
        border flags, which are then computed only for the points queries return (its
        KD-tree is shared). Overrides ``normals`` and ``boundary_vertices``.
    triangle_normals : (F, 3) float, optional
        Unit normals of a mesh's triangles, the planes queries project onto (a scan's:
        :func:`facefit.geometry.scan.scan_normals`); default each triangle's own. A
        :meth:`moved` copy has its own.
    """

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray | None,
        *,
        normals: np.ndarray | None = None,
        boundary_vertices: np.ndarray | None = None,
        neighbourhoods: CloudNeighbourhoods | None = None,
        triangle_normals: np.ndarray | None = None,
    ) -> None:
        v = as_points(vertices, "vertices", rows="V", min_rows=1, finite=True, contiguous=True)
        f = np.zeros((0, 3), np.int64) if faces is None else np.asarray(faces)
        f = as_faces(f.reshape(-1, 3), len(v))
        self.vertices = v
        self.faces = f
        self._cloud = None
        if neighbourhoods is not None and not len(f):
            if neighbourhoods.points.shape != v.shape:
                raise InvalidInputError(f"neighbourhoods of {len(neighbourhoods)} points for "
                                        f"{len(v)} vertices")
            self._tree = None
            self._cloud = neighbourhoods
            self.__dict__["kdtree"] = neighbourhoods.tree
            self._normals = self._boundary = None
            return
        if len(f):
            self._index_triangles()
            if triangle_normals is not None:
                n = np.asarray(triangle_normals, dtype=np.float64)
                if n.shape != f.shape:
                    raise InvalidInputError(f"triangle_normals must be {f.shape}, got {n.shape}")
                self.face_normals = n
            self.normals = None
            self._border_edge = face_border_edges(f)
            if boundary_vertices is None:  # the ends of those edges (one edge count for both)
                boundary_vertices = np.zeros(len(v), dtype=bool)
                boundary_vertices[f[:, [[1, 2], [2, 0], [0, 1]]][self._border_edge]] = True
            # Triangles touching the border at all: the only ones whose points can be on it.
            self._face_on_border = self._border_edge.any(1) | boundary_vertices[f].any(1)
        else:
            self._tree = None
            if normals is None:
                normals = estimate_point_normals(v)
            n = np.asarray(normals, dtype=np.float64)
            if n.shape != v.shape:
                raise InvalidInputError(f"normals must be {v.shape}, got {n.shape}")
            self.normals = _unit(n)
            if boundary_vertices is None:
                boundary_vertices = np.zeros(len(v), dtype=bool)
        bv = np.asarray(boundary_vertices, dtype=bool)
        if bv.shape != (len(v),):
            raise InvalidInputError(f"boundary_vertices must be ({len(v)},), got {bv.shape}")
        self.boundary_vertices = bv

    @property
    def normals(self) -> np.ndarray | None:
        """Unit vertex normals ``(V, 3)`` of a point cloud (``None`` for a mesh)."""
        if self._normals is None and self._cloud is not None:
            self._normals = _unit(self._cloud.normals)
        return self._normals

    @normals.setter
    def normals(self, value) -> None:
        self._normals = value

    @property
    def boundary_vertices(self) -> np.ndarray:
        """``(V,)`` bool: border vertices (a cloud's rim points)."""
        if self._boundary is None and self._cloud is not None:
            self._boundary = self._cloud.rim
        return self._boundary

    @boundary_vertices.setter
    def boundary_vertices(self, value) -> None:
        self._boundary = value

    def _cloud_normals(self, ids: np.ndarray) -> np.ndarray:
        """Unit normals ``(Q, 3)`` of cloud points ``ids``, computed only for those."""
        if self._cloud is None or self._normals is not None:
            return self.normals[ids]
        return _unit(self._cloud.normals_at(ids))

    def _cloud_border(self, ids: np.ndarray) -> np.ndarray:
        if self._cloud is None or self._boundary is not None:
            return self.boundary_vertices[ids]
        return self._cloud.rim_at(ids)

    def _index_triangles(self) -> None:
        """AABB tree and unit face normals of the current vertex positions."""
        v, f = self.vertices, self.faces
        self._tree = igl.AABB()
        self._tree.init(v, f)
        self.face_normals = face_normals(v, f)

    def _squared_distance(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """libigl's AABB query ``(squared distance (Q,), face (Q,), closest point (Q, 3))``,
        asked in the Morton order of the queries: neighbouring queries walk the same
        branches of the tree, which is what keeps them in cache (random-order queries,
        such as scan samples, run about 3x faster so; the answers are the same)."""
        if len(q) < MORTON_MIN_QUERIES:
            return self._tree.squared_distance(self.vertices, self.faces, q)
        order = morton_order(q)
        sqd, fidx, closest = self._tree.squared_distance(
            self.vertices, self.faces, np.ascontiguousarray(q[order]))
        out_sqd = np.empty_like(sqd)
        out_fidx = np.empty_like(fidx)
        out_closest = np.empty_like(closest)
        out_sqd[order], out_fidx[order], out_closest[order] = sqd, fidx, closest
        return out_sqd, out_fidx, out_closest

    def moved(self, vertices: np.ndarray) -> ClosestPoints:
        """The same triangle mesh with its vertices at new positions ``(V, 3)`` (mm).

        Reuses what depends only on the triangles (borders), so re-indexing a deforming
        mesh, such as a model instance during a fit, costs only the tree.
        """
        v = np.ascontiguousarray(vertices, dtype=np.float64)
        if v.shape != self.vertices.shape or self.is_point_cloud:
            raise InvalidInputError(f"moved() needs a triangle mesh and {self.vertices.shape} "
                                    f"vertices, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise InvalidInputError("vertices contain NaN or inf")
        self._surface_vertex_ids  # noqa: B018 (computed once, then shared by the copies)
        out = copy.copy(self)
        out.vertices = v
        out.__dict__.pop("kdtree", None)
        for cached in ("_vertex_normals", "_surface_vertex_tree"):
            out.__dict__.pop(cached, None)
        out._index_triangles()
        return out

    @functools.cached_property
    def _surface_vertex_ids(self) -> np.ndarray:
        """Vertices the triangles use (topology only: shared by :meth:`moved` copies)."""
        return np.unique(self.faces)

    def surface_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Corners ``(3,), (3,)`` of the bounding box of the triangles (of the points for a
        cloud): no surface point lies outside it."""
        used = self.vertices if self.is_point_cloud else self.vertices[self._surface_vertex_ids]
        return used.min(axis=0), used.max(axis=0)

    @functools.cached_property
    def kdtree(self) -> cKDTree:
        """Nearest-vertex tree, built on first use (surface queries do not need it)."""
        return cKDTree(self.vertices)

    @property
    def is_point_cloud(self) -> bool:
        return len(self.faces) == 0

    @classmethod
    def from_scan(cls, scan) -> ClosestPoints:
        """Index a :class:`facefit.geometry.scan.Scan` (keeps its normals and borders; a
        cloud's are computed only where queries land, see :class:`CloudNeighbourhoods`; a
        mesh's triangles project onto the planes of :func:`~facefit.geometry.scan.scan_normals`)."""
        cloud = scan.own_neighbourhoods() if scan.is_point_cloud else None
        if cloud is not None:
            return cls(scan.vertices, scan.faces, neighbourhoods=cloud)
        border, planes = scan.boundary_vertices, None
        if not scan.is_point_cloud:   # kept from loading, else computed here
            kept = scan.face_normals
            planes = kept if kept is not None and kept.shape == scan.faces.shape \
                else scan_normals(scan.vertices, scan.faces)[0]
        return cls(
            scan.vertices,
            scan.faces,
            normals=scan.normals if scan.is_point_cloud else None,
            boundary_vertices=border if len(border) == len(scan.vertices) else None,
            triangle_normals=planes,
        )

    def nearest_vertex(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q,) distances and (Q,) indices of the closest vertices."""
        q = _as_queries(points)
        dist, idx = self.kdtree.query(q, workers=_workers(len(q)))
        return dist, idx.astype(np.int64)

    def surface_query(
        self, points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The part of :meth:`query` that ICP needs, without the nearest-vertex search.

        Returns
        -------
        surface_point : (Q, 3) float64
        normal : (Q, 3) float64
        on_boundary : (Q,) bool
        distance : (Q,) float64
        """
        if self._tree is None:
            r = self.query(points)
            return r.surface_point, r.normal, r.on_boundary, r.distance
        q = _as_queries(points)
        sqd, fidx, closest = self._squared_distance(q)
        fidx = np.asarray(fidx, dtype=np.int64)
        closest = np.asarray(closest, dtype=np.float64)
        return (
            closest,
            self.face_normals[fidx],
            self._boundary_of(fidx, closest),
            np.sqrt(np.maximum(np.asarray(sqd, dtype=np.float64), 0.0)),
        )

    def nearest_plane_query(
        self, points: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`surface_query`, cheaper, through each query's nearest vertex (KD-tree):
        the query projected onto that vertex's tangent plane, its normal and border flag,
        and the distance to it (above the surface's by at most about half an edge). For
        steps an exact fit follows (the automatic alignment's ICP): libigl's exact queries
        cost 10–100 µs each away from the surface, the KD-tree's about 1. A point cloud
        answers :meth:`surface_query`, which is this already."""
        if self.is_point_cloud:
            return self.surface_query(points)
        q = _as_queries(points)
        tree, used = self._surface_vertex_tree
        distance, ids = tree.query(q, workers=_workers(len(q)))
        ids = ids if used is None else used[ids]
        normal = self._vertex_normals[ids]
        offset = np.einsum("ij,ij->i", q - self.vertices[ids], normal)
        return q - offset[:, None] * normal, normal, self.boundary_vertices[ids], distance

    @functools.cached_property
    def _surface_vertex_tree(self) -> tuple[cKDTree, np.ndarray | None]:
        """KD-tree over the vertices the triangles use, with their ids (None: all are)."""
        used = self._surface_vertex_ids
        full = len(used) == len(self.vertices)
        return (self.kdtree, None) if full else (cKDTree(self.vertices[used]), used)

    @functools.cached_property
    def _vertex_normals(self) -> np.ndarray:
        """Unit vertex normals ``(V, 3)`` of a mesh (for :meth:`nearest_plane_query`)."""
        return vertex_normals(self.vertices, self.faces)

    def locate(self, points: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Closest surface points with their triangles (meshes only; no vertex search).

        Returns
        -------
        face_index : (Q,) int64
        barycentric : (Q, 3) float64
            Of the closest point in its triangle.
        surface_point : (Q, 3) float64
        on_boundary : (Q,) bool
        distance : (Q,) float64
        """
        if self._tree is None:
            raise InvalidInputError("locate() needs a triangle mesh, this index is a cloud")
        q = _as_queries(points)
        sqd, fidx, closest = self._squared_distance(q)
        fidx = np.asarray(fidx, dtype=np.int64)
        closest = np.asarray(closest, dtype=np.float64)
        tri = self.faces[fidx]
        bary = _barycentric(closest, *(self.vertices[tri[:, k]] for k in range(3)))
        on_edge = (bary <= BARY_TOL) & self._border_edge[fidx]
        at_vertex = (bary >= 1.0 - BARY_TOL) & self.boundary_vertices[tri]
        return (fidx, bary, closest, on_edge.any(1) | at_vertex.any(1),
                np.sqrt(np.maximum(np.asarray(sqd, dtype=np.float64), 0.0)))

    def _boundary_of(self, fidx: np.ndarray, closest: np.ndarray) -> np.ndarray:
        """(Q,) bool: ``closest`` (in triangle ``fidx``) is on a border edge or vertex."""
        candidates = self._face_on_border[fidx]
        out = np.zeros(len(fidx), dtype=bool)
        if not candidates.any():
            return out
        tri = self.faces[fidx[candidates]]
        bary = _barycentric(closest[candidates], *(self.vertices[tri[:, k]] for k in range(3)))
        on_edge = (bary <= BARY_TOL) & self._border_edge[fidx[candidates]]
        at_vertex = (bary >= 1.0 - BARY_TOL) & self.boundary_vertices[tri]
        out[candidates] = on_edge.any(1) | at_vertex.any(1)
        return out

    def query(self, points: np.ndarray) -> ClosestPointResult:
        """Closest vertex, closest surface point, plane projection and border flag.

        Parameters
        ----------
        points : (Q, 3) float
            Query points in the scan frame.

        Returns
        -------
        ClosestPointResult
        """
        q = _as_queries(points)
        _, vidx = self.kdtree.query(q, workers=_workers(len(q)))
        vidx = vidx.astype(np.int64)
        tm = self.vertices[vidx]
        if self._tree is None:
            n = self._cloud_normals(vidx)
            offset = np.einsum("ij,ij->i", q - tm, n)
            return ClosestPointResult(
                vertex_index=vidx,
                vertex_point=tm,
                face_index=np.full(len(q), -1, dtype=np.int64),
                surface_point=tm.copy(),
                barycentric=np.tile([1.0, 0.0, 0.0], (len(q), 1)),
                plane_point=q - offset[:, None] * n,
                normal=n,
                on_boundary=self._cloud_border(vidx),
                distance=np.linalg.norm(q - tm, axis=1),
            )
        sqd, fidx, closest = self._squared_distance(q)
        fidx = np.asarray(fidx, dtype=np.int64)
        closest = np.asarray(closest, dtype=np.float64)
        tri = self.faces[fidx]
        bary = _barycentric(closest, *(self.vertices[tri[:, k]] for k in range(3)))
        n = self.face_normals[fidx]
        offset = np.einsum("ij,ij->i", q - closest, n)   # the plane through the closest point
        plane = q - offset[:, None] * n
        degenerate = ~np.any(n != 0, axis=1)
        plane[degenerate] = closest[degenerate]
        on_edge = (bary <= BARY_TOL) & self._border_edge[fidx]
        at_vertex = (bary >= 1.0 - BARY_TOL) & self.boundary_vertices[tri]
        return ClosestPointResult(
            vertex_index=vidx,
            vertex_point=tm,
            face_index=fidx,
            surface_point=closest,
            barycentric=bary,
            plane_point=plane,
            normal=n,
            on_boundary=on_edge.any(1) | at_vertex.any(1),
            distance=np.sqrt(np.maximum(np.asarray(sqd, dtype=np.float64), 0.0)),
        )


def paper_distance(
    points: np.ndarray, result: ClosestPointResult
) -> tuple[np.ndarray, np.ndarray]:
    """The paper's data term ``min(‖m − t_m‖², ‖m − p_m‖²)`` per query.

    Parameters
    ----------
    points : (Q, 3) float
        The queries ``m`` that produced ``result``.
    result : ClosestPointResult

    Returns
    -------
    sqdist : (Q,) float64
        Squared distance (mm²).
    use_plane : (Q,) bool
        True where the plane branch ``‖m − p_m‖²`` is the smaller one.
    """
    q = _as_queries(points)
    if len(q) != len(result.vertex_index):
        raise InvalidInputError(
            f"{len(q)} points but the result has {len(result.vertex_index)} answers"
        )
    d_vertex = np.einsum("ij,ij->i", q - result.vertex_point, q - result.vertex_point)
    d_plane = np.einsum("ij,ij->i", q - result.plane_point, q - result.plane_point)
    use_plane = d_plane < d_vertex
    return np.where(use_plane, d_plane, d_vertex), use_plane


def _unit(n: np.ndarray) -> np.ndarray:
    """Rows of ``n`` ``(Q, 3)`` scaled to unit length (zero rows stay zero)."""
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _workers(n: int) -> int:
    # Starting threads costs more than small queries take (ICP calls this hundreds of times).
    return -1 if n >= 20_000 else 1


def _as_queries(points: np.ndarray) -> np.ndarray:
    return as_points(points, "query points", rows="Q", finite=True, contiguous=True)


def _barycentric(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """(Q, 3) barycentric coordinates of points lying in their triangles (a, b, c).

    Degenerate triangles fall back to the nearest corner.
    """
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    denom = d00 * d11 - d01 * d01
    ok = denom > 1e-300
    safe = np.where(ok, denom, 1.0)
    w1 = (d11 * d20 - d01 * d21) / safe
    w2 = (d00 * d21 - d01 * d20) / safe
    bary = np.stack([1.0 - w1 - w2, w1, w2], axis=1)
    if not ok.all():
        corners = np.stack([a, b, c], axis=1)[~ok]
        nearest = np.argmin(np.linalg.norm(corners - p[~ok, None], axis=2), axis=1)
        bary[~ok] = np.eye(3)[nearest]
    # The closest point is inside its triangle; clip rounding so edge points read exactly 0.
    bary = np.clip(bary, 0.0, 1.0)
    return bary / bary.sum(1, keepdims=True)
