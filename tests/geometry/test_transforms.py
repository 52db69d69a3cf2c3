"""Similarity transforms and Umeyama estimation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facefit.errors import InvalidInputError
from facefit.geometry.transforms import (
    Similarity,
    increment_jacobian,
    increment_plane_rows,
    point_to_plane_step,
    similarity_increment,
    umeyama,
)


def random_similarity(rng: np.random.Generator) -> Similarity:
    return Similarity(
        float(rng.uniform(0.5, 2.0)), Rotation.random(random_state=rng).as_matrix(),
        rng.normal(0, 100, 3),
    )


def test_apply_inverse_compose_matrix_roundtrip():
    rng = np.random.default_rng(0)
    a, b = random_similarity(rng), random_similarity(rng)
    x = rng.normal(0, 50, (20, 3))
    # float64 round trips of O(100 mm) values: errors ~1e-13 mm.
    np.testing.assert_allclose(a.inverse().apply(a.apply(x)), x, atol=1e-9)
    np.testing.assert_allclose(a.compose(b).apply(x), a.apply(b.apply(x)), atol=1e-9)
    np.testing.assert_allclose((a @ b).matrix, a.matrix @ b.matrix, atol=1e-9)
    back = Similarity.from_matrix(a.matrix)
    np.testing.assert_allclose(back.matrix, a.matrix, atol=1e-9)
    same = Similarity.from_rotvec(a.scale, a.rotvec, a.translation)
    np.testing.assert_allclose(same.rotation, a.rotation, atol=1e-12)
    np.testing.assert_allclose(Similarity.identity().apply(x), x)
    # Points of any leading shape.
    np.testing.assert_allclose(a.apply(x.reshape(4, 5, 3)).reshape(20, 3), a.apply(x))


def test_invalid_similarity_rejected():
    with pytest.raises(InvalidInputError):
        Similarity(-1.0, np.eye(3), np.zeros(3))
    with pytest.raises(InvalidInputError):
        Similarity.from_matrix(np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection
    with pytest.raises(InvalidInputError):
        Similarity(1.0, np.eye(2), np.zeros(3))


def test_umeyama_recovers_exact_similarity():
    rng = np.random.default_rng(1)
    truth = random_similarity(rng)
    x = rng.normal(0, 30, (50, 3))
    est = umeyama(x, truth.apply(x))
    assert np.linalg.det(est.rotation) == pytest.approx(1.0, abs=1e-12)
    assert est.scale == pytest.approx(truth.scale, rel=1e-10)
    np.testing.assert_allclose(est.matrix, truth.matrix, atol=1e-8)


def test_umeyama_weights_ignore_outliers_and_rigid_mode():
    rng = np.random.default_rng(2)
    truth = Similarity(1.0, Rotation.random(random_state=rng).as_matrix(), [1.0, 2.0, 3.0])
    x = rng.normal(0, 30, (40, 3))
    y = truth.apply(x)
    y[:5] += 500.0  # gross outliers with weight 0
    w = np.r_[np.zeros(5), np.ones(35)]
    est = umeyama(x, y, w, with_scale=False)
    assert est.scale == 1.0
    np.testing.assert_allclose(est.matrix, truth.matrix, atol=1e-8)


def test_umeyama_never_returns_reflection():
    rng = np.random.default_rng(3)
    x = rng.normal(0, 10, (30, 3))
    mirrored = x * [-1.0, 1.0, 1.0]
    est = umeyama(x, mirrored)
    assert np.linalg.det(est.rotation) == pytest.approx(1.0, abs=1e-12)


def test_umeyama_bad_input():
    with pytest.raises(InvalidInputError):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(InvalidInputError):
        umeyama(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(InvalidInputError):
        umeyama(np.ones((5, 3)), np.ones((5, 3)))  # zero spread: scale undefined


def test_small_similarity_step_jacobian_is_the_derivative_of_the_increment():
    rng = np.random.default_rng(11)
    points = rng.normal(0, 80, (40, 3))  # mm, head-sized
    centre = rng.normal(0, 20, 3)
    normals = rng.normal(size=(40, 3))
    jac = increment_jacobian(points, centre, with_scale=True)
    eps = 1e-6
    for j in range(7):
        step = np.zeros(7)
        step[j] = eps
        moved = (similarity_increment(step, centre).apply(points)
                 - similarity_increment(-step, centre).apply(points)) / (2 * eps)
        # central differences: O(eps²) truncation, ~1e-16 · 100 mm / eps rounding
        np.testing.assert_allclose(moved, jac[:, :, j], atol=1e-6)
    rows = increment_plane_rows(points - centre, normals, with_scale=True)
    np.testing.assert_allclose(rows, np.einsum("pi,pij->pj", normals, jac), atol=1e-12)
    assert increment_jacobian(points, centre, with_scale=False).shape == (40, 3, 6)
    assert similarity_increment(np.zeros(6), centre).scale == 1.0


def test_point_to_plane_step_recovers_a_small_motion_of_a_plane_free_cloud():
    # targets: the points moved by a small similarity; point-to-plane + point-to-point
    # rows then vanish at it, so one linearised step lands within second order of it
    rng = np.random.default_rng(12)
    points = rng.normal(0, 50, (300, 3))
    normals = rng.normal(size=(300, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    truth = similarity_increment(np.array([0.01, -0.02, 0.015, 0.5, -0.3, 0.2, 0.01]),
                                 points.mean(0))
    targets = truth.apply(points)
    step = point_to_plane_step(points, targets, normals, np.ones(300), with_scale=True)
    # second order in a 0.02 rad, 1 % motion of 50 mm points: well under 0.1 mm
    assert np.abs(step.apply(points) - targets).max() < 0.1
    again = point_to_plane_step(step.apply(points), targets, normals, np.ones(300),
                                with_scale=True)
    assert np.abs(again.compose(step).apply(points) - targets).max() < 1e-4
