"""Triangle-mesh primitives."""

from __future__ import annotations

import numpy as np
import trimesh

from facefit.geometry.mesh import (
    boundary_vertex_mask,
    face_normals,
    scan_normals,
    smallest_eigenvectors,
    smoothed_vertices,
)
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


def test_scan_normals_follow_the_shape_not_the_noise():
    # A 90 mm sphere at ~1.7 mm edges with 0.4 mm of noise along the normals, as a noisy
    # scanner gives: its triangles' own normals are tens of degrees off the sphere's, the
    # smoothed shape's a few.
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=90.0)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    radial = v / np.linalg.norm(v, axis=1, keepdims=True)
    noisy = v + radial * np.random.default_rng(0).normal(0.0, 0.4, (len(v), 1))
    centres = noisy[f].mean(axis=1)
    true = centres / np.linalg.norm(centres, axis=1, keepdims=True)

    def degrees(n):
        return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n, true), -1, 1)))

    triangles, vertices = scan_normals(noisy, f)
    assert np.median(degrees(face_normals(noisy, f))) > 15.0
    assert np.median(degrees(triangles)) < 6.0
    assert np.median(np.degrees(np.arccos(np.einsum("ij,ij->i", vertices, radial)))) < 4.0
    # smoothing moves the surface by about the noise, not more: the sphere shrinks a little
    radius = np.linalg.norm(smoothed_vertices(noisy, f), axis=1)
    assert abs(np.median(radius) - 90.0) < 0.1


def test_smoothing_keeps_a_plane_flat_and_lonely_vertices_put():
    x, y = np.meshgrid(np.arange(5.0), np.arange(5.0))
    v = np.c_[x.ravel(), y.ravel(), np.zeros(25)]
    ids = np.arange(25).reshape(5, 5)
    f = np.r_[np.c_[ids[:-1, :-1].ravel(), ids[1:, :-1].ravel(), ids[:-1, 1:].ravel()],
              np.c_[ids[1:, :-1].ravel(), ids[1:, 1:].ravel(), ids[:-1, 1:].ravel()]]
    v = np.r_[v, [[9.0, 9.0, 9.0]]]             # in no triangle
    out = smoothed_vertices(v, f, iterations=3)
    np.testing.assert_array_equal(out[:-1, 2], 0.0)
    np.testing.assert_array_equal(out[-1], [9.0, 9.0, 9.0])
    np.testing.assert_allclose(out[12], v[12])   # the centre of a symmetric grid stays
