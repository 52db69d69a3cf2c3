"""Similarity transforms and Umeyama estimation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facefit.errors import InvalidInputError
from facefit.geometry.transforms import Similarity, umeyama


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
