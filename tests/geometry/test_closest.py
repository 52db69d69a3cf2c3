"""ClosestPoints against brute force, on meshes with and without holes, and point clouds."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from facefit.errors import InvalidInputError
from facefit.geometry.closest import ClosestPoints, paper_distance


def noisy_sphere(seed: int = 0, radius: float = 80.0) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    rng = np.random.default_rng(seed)
    v = mesh.vertices * (1.0 + rng.normal(0, 0.02, (len(mesh.vertices), 1)))
    return v, np.asarray(mesh.faces, dtype=np.int64)


def with_hole(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove the triangles around +Z, leaving a hole with a border."""
    centre = v[f].mean(1)
    keep = centre[:, 2] < 0.8 * np.linalg.norm(centre, axis=1).max()
    return v, f[keep]


def brute_force(v: np.ndarray, f: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest point on every triangle for every query, via trimesh's per-triangle routine."""
    tris = v[f]
    best_d = np.full(len(q), np.inf)
    best_p = np.zeros_like(q)
    for i in range(len(q)):  # test-only reference: a few queries × all triangles
        p = trimesh.triangles.closest_point(tris, np.repeat(q[i : i + 1], len(tris), 0))
        d = np.linalg.norm(p - q[i], axis=1)
        k = int(np.argmin(d))
        best_d[i], best_p[i] = d[k], p[k]
    return best_d, best_p


def test_matches_brute_force_on_noisy_mesh_with_hole():
    v, f = with_hole(*noisy_sphere(1))
    rng = np.random.default_rng(2)
    # Queries near the surface, near vertices, near edge midpoints, and far away.
    near = v[rng.integers(0, len(v), 40)] + rng.normal(0, 2.0, (40, 3))
    at_vertex = v[rng.integers(0, len(v), 20)] * 1.05
    mid = v[f[:20, 0]] * 0.5 + v[f[:20, 1]] * 0.5
    edge = mid + rng.normal(0, 0.5, mid.shape)
    far = rng.normal(0, 300.0, (20, 3))
    q = np.vstack([near, at_vertex, edge, far])
    cp = ClosestPoints(v, f)
    res = cp.query(q)
    d_ref, p_ref = brute_force(v, f, q)
    # Both are exact float64 point-triangle distances: agreement to ~1e-9 mm.
    np.testing.assert_allclose(res.distance, d_ref, atol=1e-8)
    np.testing.assert_allclose(res.surface_point, p_ref, atol=1e-6)
    # Barycentric coordinates reproduce the surface point in the reported triangle.
    tri = v[f[res.face_index]]
    np.testing.assert_allclose(np.einsum("qk,qki->qi", res.barycentric, tri), res.surface_point,
                               atol=1e-8)
    assert np.all(res.barycentric >= 0) and np.allclose(res.barycentric.sum(1), 1)
    # Closest vertex matches brute force.
    dv = np.linalg.norm(q[:, None] - v[None], axis=2)
    np.testing.assert_array_equal(res.vertex_index, np.argmin(dv, axis=1))
    np.testing.assert_allclose(res.vertex_point, v[res.vertex_index])


def test_plane_point_normal_and_paper_distance():
    v, f = noisy_sphere(3)
    rng = np.random.default_rng(4)
    q = v[rng.integers(0, len(v), 200)] * 1.03 + rng.normal(0, 1.0, (200, 3))
    cp = ClosestPoints(v, f)
    res = cp.query(q)
    a, b, c = (v[f[res.face_index, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(res.normal, n, atol=1e-12)
    # p_m lies in the triangle's plane and q - p_m is along the normal.
    np.testing.assert_allclose(np.einsum("ij,ij->i", res.plane_point - a, n), 0, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(np.cross(q - res.plane_point, n), axis=1), 0,
                               atol=1e-9)
    sq, use_plane = paper_distance(q, res)
    d_t = np.sum((q - res.vertex_point) ** 2, 1)
    d_p = np.sum((q - res.plane_point) ** 2, 1)
    np.testing.assert_allclose(sq, np.minimum(d_t, d_p))
    np.testing.assert_array_equal(use_plane, d_p < d_t)
    # Outside the sphere along the normal, the plane branch wins nearly always.
    assert use_plane.mean() > 0.9
    # The plane distance never exceeds the surface distance.
    assert np.all(np.sqrt(d_p) <= res.distance + 1e-9)
    with pytest.raises(InvalidInputError):
        paper_distance(q[:5], res)


def test_on_boundary_flags_border_edges_and_vertices():
    # A 3x3-vertex flat grid: the border is the outer square.
    x, y = np.meshgrid(np.arange(3.0), np.arange(3.0))
    v = np.c_[x.ravel() * 10, y.ravel() * 10, np.zeros(9)]
    f = np.array([[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4],
                  [3, 4, 7], [3, 7, 6], [4, 5, 8], [4, 8, 7]])
    cp = ClosestPoints(v, f)
    q = np.array([
        [10.0, 10.0, 5.0],  # above the interior vertex
        [5.0, 12.0, 3.0],  # above an interior triangle
        [15.0, -5.0, 2.0],  # beyond the bottom border edge: closest point on it
        [-5.0, -5.0, 1.0],  # beyond the corner vertex
        [10.0, 0.0, 4.0],  # above a border vertex exactly
        [5.0, 5.0, 0.0],  # on an interior edge
    ])
    res = cp.query(q)
    assert res.on_boundary.tolist() == [False, False, True, True, True, False]
    np.testing.assert_allclose(res.surface_point[2], [15.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(res.distance[3], np.sqrt(51.0))


def test_surface_query_agrees_with_query():
    v, f = with_hole(*noisy_sphere(6))
    rng = np.random.default_rng(7)
    q = v[rng.integers(0, len(v), 300)] * 1.02 + rng.normal(0, 3.0, (300, 3))
    cp = ClosestPoints(v, f)
    full = cp.query(q)
    surface, normal, border, distance = cp.surface_query(q)
    np.testing.assert_array_equal(surface, full.surface_point)
    np.testing.assert_array_equal(normal, full.normal)
    np.testing.assert_array_equal(border, full.on_boundary)
    np.testing.assert_array_equal(distance, full.distance)
    assert border.any() and not border.all()  # the hole's rim is hit by some queries


def test_point_cloud_uses_tangent_planes():
    rng = np.random.default_rng(5)
    pts = np.c_[rng.uniform(-50, 50, (2000, 2)), np.zeros(2000)]
    cp = ClosestPoints(pts, None, normals=np.tile([0, 0, 1.0], (2000, 1)))
    q = np.c_[rng.uniform(-40, 40, (50, 2)), rng.uniform(1, 5, 50)]
    res = cp.query(q)
    assert np.all(res.face_index == -1)
    np.testing.assert_allclose(res.plane_point[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(res.plane_point[:, :2], q[:, :2], atol=1e-12)
    sq, use_plane = paper_distance(q, res)
    np.testing.assert_allclose(sq, q[:, 2] ** 2, atol=1e-9)
    assert use_plane.all()
    d_ref = np.min(np.linalg.norm(q[:, None] - pts[None], axis=2), axis=1)
    np.testing.assert_allclose(res.distance, d_ref)
    # Normals are estimated when not given (sign: away from the centroid, here ±z).
    est = ClosestPoints(pts, None)
    assert np.allclose(np.abs(est.normals[:, 2]), 1.0, atol=1e-6)


def test_invalid_inputs():
    v, f = noisy_sphere()
    with pytest.raises(InvalidInputError):
        ClosestPoints(v[:, :2], f)
    with pytest.raises(InvalidInputError):
        ClosestPoints(v, f + len(v))
    cp = ClosestPoints(v, f)
    with pytest.raises(InvalidInputError):
        cp.query(np.array([[np.nan, 0, 0]]))


def test_locate_and_moved_agree_with_a_fresh_full_query():
    v, f = with_hole(*noisy_sphere(3))
    rng = np.random.default_rng(4)
    q = rng.normal(size=(400, 3)) * 90.0
    index = ClosestPoints(v, f)
    # a deformed copy of the same triangles: moved() must answer as a fresh index does
    bent = v * np.array([1.2, 0.9, 1.0]) + 2.0 * np.sin(v[:, [1]] / 20.0)
    for tree, vertices in ((index, v), (index.moved(bent), bent)):
        fresh = ClosestPoints(vertices, f).query(q)
        face, bary, point, on_border, distance = tree.locate(q)
        np.testing.assert_allclose(distance, fresh.distance, atol=1e-9)  # exact up to rounding
        np.testing.assert_allclose(point, fresh.surface_point, atol=1e-9)
        np.testing.assert_array_equal(on_border, fresh.on_boundary)
        corners = vertices[f[face]]
        np.testing.assert_allclose(np.einsum("qk,qkc->qc", bary, corners), point, atol=1e-9)
    assert index.moved(bent).vertices is not index.vertices
    with pytest.raises(InvalidInputError, match="moved"):
        index.moved(bent[:-1])


def test_cloud_index_computes_normals_only_for_the_points_it_returns():
    from facefit.geometry.scan import Scan

    rng = np.random.default_rng(7)
    points = rng.normal(size=(4000, 3)) * np.array([60.0, 70.0, 3.0])
    scan = Scan.from_arrays(points)
    lazy = ClosestPoints.from_scan(scan)
    assert lazy.kdtree is scan.neighbourhoods.tree  # one tree per cloud
    queries = points[rng.choice(len(points), 300)] + rng.normal(scale=0.5, size=(300, 3))
    got = lazy.query(queries)
    assert np.count_nonzero(scan.neighbourhoods._known) == len(np.unique(got.vertex_index))
    full = ClosestPoints(points, None, normals=scan.normals,
                         boundary_vertices=scan.boundary_vertices)
    expected = full.query(queries)
    for key, value in expected.__dict__.items():
        np.testing.assert_array_equal(getattr(got, key), value, err_msg=key)
    np.testing.assert_array_equal(lazy.normals, full.normals)
    np.testing.assert_array_equal(lazy.boundary_vertices, full.boundary_vertices)


def test_queries_in_morton_order_answer_each_query_as_alone():
    """Many queries are asked in Morton order (for the tree's cache) and put back: every
    answer is the one the query gets in a batch too small to be sorted."""
    from facefit.geometry.closest import MORTON_MIN_QUERIES
    from facefit.geometry.morton import morton_order

    v, f = with_hole(*noisy_sphere(3))
    index = ClosestPoints(v, f)
    rng = np.random.default_rng(4)
    q = rng.normal(0, 60, (3 * MORTON_MIN_QUERIES, 3))
    order = morton_order(q)
    assert np.array_equal(np.sort(order), np.arange(len(q)))
    whole = index.locate(q)
    small = MORTON_MIN_QUERIES // 2
    parts = [index.locate(q[i: i + small]) for i in range(0, len(q), small)]
    for got, want in zip(whole, zip(*parts, strict=True), strict=True):
        assert np.array_equal(got, np.concatenate(want))
    # the order follows space: consecutive queries are far closer than random pairs
    steps = np.linalg.norm(np.diff(q[order], axis=0), axis=1)
    assert np.median(steps) < 0.5 * np.median(np.linalg.norm(np.diff(q, axis=0), axis=1))


def test_nearest_plane_query_approximates_the_surface_within_half_an_edge():
    v, f = with_hole(*noisy_sphere(8))
    rng = np.random.default_rng(9)
    q = v[rng.integers(0, len(v), 400)] * 1.01 + rng.normal(0, 1.0, (400, 3))
    cp = ClosestPoints(v, f)
    surface, normal, border, distance = cp.nearest_plane_query(q)
    exact_surface, _, _, exact = cp.surface_query(q)
    used = np.unique(f)   # the hole's vertices are left in the mesh, unused
    nearest = used[np.argmin(np.linalg.norm(q[:, None] - v[used][None], axis=2), axis=1)]
    edge = np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).max()
    # the distance is to the nearest vertex: never below the surface's, at most half an
    # edge above it (edges up to 15 mm here; measured at most 2.7 mm above)
    assert np.all(distance >= exact - 1e-9)
    assert np.all(distance <= exact + 0.5 * edge)
    # its point lies on that vertex's tangent plane, under the query along the normal
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", surface - v[nearest], normal), 0.0,
                               atol=1e-9)
    np.testing.assert_allclose(np.cross(q - surface, normal), 0.0, atol=1e-9)
    # and it stays near the exact closest point (measured: 0.26 mm median)
    assert np.median(np.linalg.norm(surface - exact_surface, axis=1)) < 1.0
    np.testing.assert_array_equal(border, cp.boundary_vertices[nearest])
    assert border.any() and not border.all()
    moved = cp.moved(v * 1.1)   # a moved copy answers for its new positions
    np.testing.assert_allclose(moved.nearest_plane_query(q * 1.1)[3], distance * 1.1,
                               rtol=1e-9)


def test_a_scan_index_projects_onto_the_planes_of_the_scan_normals():
    from facefit.geometry.mesh import face_normals
    from facefit.geometry.scan import Scan, scan_normals

    v, f = with_hole(*noisy_sphere(4))
    scan = Scan.from_arrays(v, f, units="mm")
    index = ClosestPoints.from_scan(scan)
    np.testing.assert_allclose(index.face_normals, scan_normals(scan.vertices, scan.faces)[0])
    q = scan.vertices[::7] * 1.03
    r = index.query(q)
    # the plane point is q projected along its triangle's (smoothed) normal through the
    # closest surface point
    offset = np.einsum("ij,ij->i", q - r.surface_point, r.normal)
    np.testing.assert_allclose(r.plane_point, q - offset[:, None] * r.normal, atol=1e-9)
    moved = index.moved(scan.vertices * 1.1)   # a deforming mesh has its own normals
    np.testing.assert_allclose(moved.face_normals, face_normals(scan.vertices * 1.1, scan.faces))
    with pytest.raises(InvalidInputError, match="triangle_normals"):
        ClosestPoints(v, f, triangle_normals=np.zeros((3, 3)))
