"""Correspondence hygiene: borders, normals, masks, outliers, and the frame round trip."""

from __future__ import annotations

import numpy as np
import pytest

from facefit.fitting.correspondences import (
    CoverageSamples,
    find_correspondences,
    find_coverage_targets,
    fold_point_pairs,
)
from facefit.geometry.closest import ClosestPoints, paper_distance
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity

# Model frame → scan frame: scale 2.5 (e.g. a model in cm-sized units against a mm scan).
POSE = Similarity.from_rotvec(2.5, [0.3, -0.5, 0.2], [40.0, -10.0, 200.0])


def plane_scan(size: float = 100.0, n: int = 21) -> ClosestPoints:
    """A square z = 0 grid in the scan frame (mm), normals +Z, border on its rim."""
    x, y = np.meshgrid(np.linspace(-size / 2, size / 2, n), np.linspace(-size / 2, size / 2, n))
    v = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    ids = np.arange(n * n).reshape(n, n)
    a, b = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel()
    c, d = ids[1:, 1:].ravel(), ids[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return ClosestPoints(v, faces)


def model_points(scan_points: np.ndarray, normals_scan: np.ndarray):
    """Model-frame points and normals that map onto given scan-frame points and normals."""
    inverse = POSE.inverse()
    return inverse.apply(scan_points), normals_scan @ POSE.rotation  # Rᵀ n


def query(points_scan, normals_scan=None, candidates=None, **kwargs):
    normals_scan = np.tile([0.0, 0.0, 1.0], (len(points_scan), 1)) if normals_scan is None \
        else normals_scan
    points, normals = model_points(np.asarray(points_scan, float), np.asarray(normals_scan))
    candidates = np.ones(len(points), bool) if candidates is None else candidates
    kwargs.setdefault("max_distance", 10.0)
    return find_correspondences(points, normals, POSE, plane_scan(),
                                candidates=candidates, **kwargs)


def test_targets_round_trip_through_a_scaled_pose():
    rng = np.random.default_rng(0)
    scan_points = np.c_[rng.uniform(-40, 40, (50, 2)), rng.uniform(-5, 5, 50)]
    corr = query(scan_points)
    assert corr.n_accepted == 50
    # Plane branch: the projection onto z = 0, straight below/above each query.
    expected_scan = np.c_[scan_points[:, :2], np.zeros(50)]
    np.testing.assert_allclose(corr.scan_targets, expected_scan, atol=1e-9)
    np.testing.assert_allclose(POSE.apply(corr.targets), corr.scan_targets, atol=1e-9)
    # Model-frame distances are the scan distances divided by the pose scale.
    np.testing.assert_allclose(corr.distance, np.abs(scan_points[:, 2]) / POSE.scale,
                               atol=1e-9)
    points, _ = model_points(scan_points, np.tile([0.0, 0, 1], (50, 1)))
    np.testing.assert_allclose(np.linalg.norm(points - corr.targets, axis=1), corr.distance,
                               atol=1e-9)
    assert corr.use_plane[np.abs(scan_points[:, 2]) > 1e-6].all()


def test_query_above_a_vertex_targets_it():
    # Exactly above a grid vertex both of the paper's candidates coincide.
    corr = query(np.array([[0.0, 0.0, 2.0]]))
    np.testing.assert_allclose(corr.scan_targets, [[0.0, 0.0, 0.0]], atol=1e-9)
    assert corr.distance[0] == pytest.approx(2.0 / POSE.scale)


def test_mesh_targets_are_the_papers_minimum_of_both_candidates():
    # A curved mesh, where closest vertex and plane projection differ: the mesh path (plane
    # branch only) must give exactly the paper's min(‖m − t‖², ‖m − p‖²) and its argmin.
    x, y = np.meshgrid(np.linspace(-30, 30, 13), np.linspace(-30, 30, 13))
    v = np.c_[x.ravel(), y.ravel(), 0.02 * (x.ravel() ** 2 - 0.5 * y.ravel() ** 2)]
    ids = np.arange(169).reshape(13, 13)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, 1:].ravel(), \
        ids[1:, :-1].ravel()
    index = ClosestPoints(v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]))
    rng = np.random.default_rng(5)
    scan_points = rng.uniform([-25, -25, -8], [25, 25, 8], size=(300, 3))
    points = POSE.inverse().apply(scan_points)
    normals = np.tile([0.0, 0.0, 1.0], (300, 1))
    corr = find_correspondences(points, normals, POSE, index, candidates=np.ones(300, bool),
                                max_distance=1e3, max_angle_deg=180.0, reject_boundary=False)
    reference = index.query(scan_points)
    sqdist, use_plane = paper_distance(scan_points, reference)
    expected = np.where(use_plane[:, None], reference.plane_point, reference.vertex_point)
    # Where the closest point lies on an edge either adjacent triangle is "the closest" and
    # the pose round trip's 1e-14 may pick the other plane; compare the unambiguous ones.
    inside = np.all(reference.barycentric > 1e-6, axis=1)
    assert inside.sum() > 250
    np.testing.assert_allclose(corr.scan_targets[inside], expected[inside], atol=1e-9)
    np.testing.assert_allclose(corr.distance[inside], np.sqrt(sqdist[inside]) / POSE.scale,
                               atol=1e-9)


def test_rejects_pairs_whose_closest_point_is_on_the_border():
    inside = [[0.0, 0.0, 1.0], [30.0, -20.0, -1.0]]
    outside = [[70.0, 0.0, 1.0], [0.0, -60.0, 0.5], [55.0, 55.0, 0.0]]  # beyond the rim
    corr = query(np.array(inside + outside), max_distance=100.0)
    np.testing.assert_array_equal(corr.weights, [1, 1, 0, 0, 0])
    kept = query(np.array(inside + outside), max_distance=100.0, reject_boundary=False)
    np.testing.assert_array_equal(kept.weights, [1, 1, 1, 1, 1])


def test_rejects_normals_beyond_max_angle():
    angles = np.radians([0.0, 45.0, 59.0, 61.0, 125.0, 180.0])
    normals = np.c_[np.sin(angles), np.zeros(6), np.cos(angles)]
    points = np.c_[np.linspace(-20, 20, 6), np.zeros(6), np.full(6, 1.0)]
    corr = query(points, normals)
    np.testing.assert_array_equal(corr.weights, [1, 1, 1, 0, 0, 0])
    strict = query(points, normals, max_angle_deg=30.0)
    np.testing.assert_array_equal(strict.weights, [1, 0, 0, 0, 0, 0])
    # Point clouds with unknown orientation: a flipped normal is as good as a correct one.
    unsigned = query(points, normals, unsigned_normals=True)
    np.testing.assert_array_equal(unsigned.weights, [1, 1, 1, 0, 1, 1])


def test_masked_candidates_get_no_weight():
    points = np.c_[np.linspace(-20, 20, 8), np.zeros(8), np.full(8, 0.5)]
    mask = np.array([True, False, True, True, False, False, True, True])
    corr = query(points, candidates=mask)
    np.testing.assert_array_equal(corr.weights, mask.astype(float))
    assert corr.n_accepted == 5


def test_far_outliers_are_rejected_and_the_threshold_follows_the_median():
    rng = np.random.default_rng(1)
    near = np.c_[rng.uniform(-40, 40, (40, 2)), rng.uniform(-1, 1, 40)]
    far = np.c_[rng.uniform(-40, 40, (5, 2)), np.full(5, 150.0)]
    corr = query(np.vstack([near, far]), max_distance=5.0)
    np.testing.assert_array_equal(corr.weights, np.r_[np.ones(40), np.zeros(5)])
    # Model-frame threshold: the larger of max_distance and 3 × the median candidate distance.
    assert corr.threshold == pytest.approx(5.0)
    # A poor start (everything ~20 mm off in the scan, 8 mm in the model frame) keeps its pairs:
    # the threshold grows to 3 × the median instead of rejecting all of them.
    off = np.c_[near[:, :2], np.full(40, 20.0) + rng.uniform(-2, 2, 40)]
    poor = query(np.vstack([off, far]), max_distance=1.0)
    median = np.median(poor.distance)  # every pair is a candidate with agreeing normals
    assert poor.threshold == pytest.approx(3.0 * median)
    np.testing.assert_array_equal(poor.weights, np.r_[np.ones(40), np.zeros(5)])


def coverage_grid(n: int = 11, size: float = 20.0):
    """A model-frame z = 0 grid (mm) of ``n × n`` vertices."""
    x, y = np.meshgrid(np.linspace(0, size, n), np.linspace(0, size, n))
    v = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    ids = np.arange(n * n).reshape(n, n)
    a, b = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel()
    c, d = ids[1:, 1:].ravel(), ids[1:, :-1].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def coverage_samples(points_model, normals_model=None, area=1.0):
    points = POSE.apply(np.asarray(points_model, float))
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1)) if normals_model is None \
        else np.asarray(normals_model, float)
    return CoverageSamples(points, normals @ POSE.rotation.T, area)


def test_coverage_pull_has_the_exact_gradient_and_majorises_the_pair_energy():
    v, f = coverage_grid()
    rng = np.random.default_rng(3)
    samples = rng.uniform([3, 3, 0.2], [17, 17, 0.8], size=(40, 3))
    cover = find_coverage_targets(ClosestPoints(v, f), POSE, coverage_samples(samples),
                                  weight=0.7, max_distance=5.0)
    assert cover.n_accepted == 40
    # The pair energy E(m) = Σ w ‖Σ_j b_j m_j − q‖² at m = v: its gradient is the closed form
    # below; the folded per-vertex quadratic Σ_j W_j ‖m_j − c_j‖² must have the same one.
    index = ClosestPoints(v, f)
    result = index.query(samples)
    tri = f[result.face_index]
    residual = result.surface_point - samples
    expected = np.zeros_like(v)
    for k in range(3):
        np.add.at(expected, tri[:, k], 2 * 0.7 * result.barycentric[:, [k]] * residual)
    folded = 2 * cover.weights[:, None] * (v - cover.targets)
    np.testing.assert_allclose(folded, expected, atol=1e-9)  # exact up to rounding
    # Majoriser: for any displacement the folded energy exceeds the pair energy by the
    # same constant as at m = v (Jensen with Σ b = 1), i.e. it never undershoots.
    def pair_energy(m):
        p = np.einsum("sk,skc->sc", result.barycentric, m[tri])
        return 0.7 * np.sum((p - samples) ** 2)

    def folded_energy(m):
        return np.sum(cover.weights * np.sum((m - cover.targets) ** 2, axis=1))

    gap = folded_energy(v) - pair_energy(v)
    for _ in range(5):
        m = v + rng.normal(scale=0.5, size=v.shape)
        assert folded_energy(m) - pair_energy(m) >= gap - 1e-9


def test_coverage_drops_border_far_and_flipped_samples():
    v, f = coverage_grid()
    samples = np.array([[10.0, 10.0, 0.5],    # inside: kept
                        [25.0, 10.0, 0.5],    # beyond the grid's edge: closest point on border
                        [10.0, 10.0, 9.0],    # too far
                        [12.0, 12.0, 0.5]])   # normal pointing away
    normals = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, -1.0]])
    cover = find_coverage_targets(ClosestPoints(v, f), POSE,
                                  coverage_samples(samples, normals), weight=1.0,
                                  max_distance=5.0)
    assert cover.n_accepted == 1
    # The kept sample's pull sums to its weight over its triangle's corners, and moves them
    # by the sample's offset from the surface (0.5 mm up).
    assert cover.weights.sum() == pytest.approx(1.0)
    pulled = cover.weights > 0
    np.testing.assert_allclose(cover.targets[pulled] - v[pulled], [[0, 0, 0.5]] * pulled.sum(),
                               atol=1e-9)


def test_coverage_asks_no_sample_beyond_the_box_and_keeps_every_pull():
    """Samples farther than max_distance from the triangles' bounding box are never asked;
    the pulls are those of asking every sample and dropping the far ones."""
    v, f = coverage_grid()
    rng = np.random.default_rng(5)
    near = rng.uniform([-2, -2, -3], [22, 22, 3], size=(300, 3))
    far = rng.uniform([30, 30, 8], [40, 40, 20], size=(50, 3))   # > 5 mm from the box
    samples = np.vstack([near, far])
    index = ClosestPoints(v, f)
    asked = []
    locate = index.locate
    index.locate = lambda q: asked.append(len(q)) or locate(q)
    cover = find_coverage_targets(index, POSE, coverage_samples(samples), weight=0.7,
                                  max_distance=5.0)
    assert asked == [len(near)]
    # reference: every sample queried, the distance test applied afterwards
    face, bary, _, border, distance = ClosestPoints(v, f).locate(samples)
    ok = ~border & (distance <= 5.0)          # the grid's normals all agree (+z)
    assert cover.n_accepted == int(ok.sum())
    expected = np.bincount(f[face[ok]].ravel(), (0.7 * bary[ok]).ravel(), minlength=len(v))
    np.testing.assert_allclose(cover.weights, expected, rtol=1e-12)


def test_coverage_samples_weigh_the_sampled_area_alone():
    """A sample stands for the area of the scan inside the box over the number of samples,
    however large the rest of the scan is (a table beside the face must not make each face
    sample weigh more), for a mesh and for the same points as a cloud."""
    v, f = coverage_grid(61, 60.0)               # 1 mm grid, 3600 mm²
    far_v, far_f = coverage_grid(6, 250.0)       # a coarse 250 mm "table", well away
    mesh = Scan.from_arrays(np.r_[v, far_v + np.array([0.0, 0.0, -80.0])], np.r_[f, far_f + len(v)],
                            units="mm")
    box = (np.array([-1.0, -1.0, -1.0]), np.array([61.0, 61.0, 1.0]))
    pose = Similarity(1.0, np.eye(3), np.zeros(3))
    samples = CoverageSamples.from_scan(mesh, pose, box)
    interior = ~mesh.boundary_vertices[: len(v)]
    assert len(samples.points) == int(interior.sum())
    # interior vertices' thirds of their triangles: 1 mm² each on a regular 1 mm grid
    assert samples.area == pytest.approx(1.0, rel=1e-9)
    strays = np.random.default_rng(0).uniform(-100, 100, (20, 3)) + np.array([0, 0, 100])
    cloud = Scan.from_arrays(np.r_[v, strays], units="mm")
    inside = CoverageSamples.from_scan(cloud, pose, box)
    assert inside.area == pytest.approx(1.0, rel=1e-9)   # the median spacing, 1 mm


def test_folded_pairs_have_the_gradient_and_bound_of_the_pairs():
    """Pairs on triangles folded onto their corners: the per-vertex quadratic has the same
    gradient as Σ w‖p − q‖² (a naive loop over the pairs) and lies above it."""
    rng = np.random.default_rng(3)
    vertices = rng.normal(size=(30, 3)) * 10.0
    triangles = np.stack([rng.choice(30, 3, replace=False) for _ in range(50)])
    bary = rng.dirichlet(np.ones(3), size=50)
    weights = rng.uniform(0.1, 2.0, 50)
    targets = np.einsum("lc,lcd->ld", bary, vertices[triangles]) + rng.normal(size=(50, 3))

    def pair_energy(v):
        p = np.einsum("lc,lcd->ld", bary, v[triangles])
        return float(np.sum(weights * np.sum((p - targets) ** 2, axis=1)))

    residuals = targets - np.einsum("lc,lcd->ld", bary, vertices[triangles])
    folded_w, folded_t = fold_point_pairs(vertices, triangles, bary, weights, residuals)
    naive = np.zeros_like(vertices)
    for pair in range(50):
        for corner in range(3):
            naive[triangles[pair, corner]] -= 2 * weights[pair] * bary[pair, corner] * \
                residuals[pair]
    np.testing.assert_allclose(2 * folded_w[:, None] * (vertices - folded_t), naive,
                               atol=1e-9)
    unused = np.setdiff1d(np.arange(30), triangles)
    assert np.all(folded_w[unused] == 0)

    def folded_energy(v):
        return float(np.sum(folded_w * np.sum((v - folded_t) ** 2, axis=1)))

    # a majoriser: equal gradients here, never below the pairs' energy after a move
    for _ in range(5):
        moved = vertices + rng.normal(size=vertices.shape)
        assert folded_energy(moved) - folded_energy(vertices) >= \
            pair_energy(moved) - pair_energy(vertices) - 1e-9
