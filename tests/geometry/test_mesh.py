"""Triangle-mesh primitives."""

from __future__ import annotations

import numpy as np

from facefit.geometry.mesh import boundary_vertex_mask, smallest_eigenvectors
from facefit.geometry.pointcloud import estimate_point_normals


def test_boundary_mask_and_normals_helpers():
    # Two triangles forming a square: all four vertices are on the border.
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    assert boundary_vertex_mask(faces, 5).tolist() == [True, True, True, True, False]
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 100, (400, 2)), np.zeros(400)]
    normals = estimate_point_normals(plane, viewpoint=np.array([50.0, 50.0, -100.0]))
    np.testing.assert_allclose(normals, np.tile([0, 0, -1.0], (400, 1)), atol=1e-9)


def test_smallest_eigenvectors_match_eigh_including_degenerate_cases():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(500, 12, 3)) * np.array([4.0, 2.0, 0.05])
    points -= points.mean(axis=1, keepdims=True)
    covariances = np.einsum("nki,nkj->nij", points, points)
    degenerate = np.stack([np.eye(3), np.diag([2.0, 2.0, 0.0]), np.zeros((3, 3))])
    matrices = np.concatenate([covariances, degenerate])
    vectors = smallest_eigenvectors(matrices)
    values, reference = np.linalg.eigh(matrices)
    # unit length, and an eigenvector of the smallest eigenvalue: A v = λ_min v to rounding
    np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1.0, atol=1e-12)
    residual = np.einsum("nij,nj->ni", matrices, vectors) - values[:, :1] * vectors
    assert np.abs(residual).max() < 1e-9 * np.abs(matrices).max()
    # where the smallest eigenvalue is simple, it is the same axis as eigh's (up to sign)
    cosine = np.abs(np.einsum("ij,ij->i", vectors[:500], reference[:500, :, 0]))
    np.testing.assert_allclose(cosine, 1.0, atol=1e-9)
