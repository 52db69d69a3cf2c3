"""Point-cloud normals and rims."""

from __future__ import annotations

import numpy as np
from _geometry_helpers import sampled_cap
from scipy.spatial import cKDTree

from facefit.geometry.pointcloud import (
    CloudNeighbourhoods,
    cloud_boundary_mask,
    estimate_point_normals,
    separated_pieces,
)


def test_cloud_normals_and_rims_on_demand_equal_the_whole_cloud_ones():
    points = sampled_cap()
    neighbours = cKDTree(points).query(points, k=16)
    normals = estimate_point_normals(points, neighbours=neighbours)
    rim = cloud_boundary_mask(points, normals, neighbours=neighbours)
    assert 0 < rim.sum() < 0.3 * len(points)
    cloud = CloudNeighbourhoods(points)
    ids = np.random.default_rng(0).choice(len(points), 500)
    # per point, in any order and batch: exactly the whole-cloud values
    np.testing.assert_array_equal(cloud.normals_at(ids), normals[ids])
    np.testing.assert_array_equal(cloud.rim_at(ids), rim[ids])
    assert np.count_nonzero(cloud._known) == len(np.unique(ids))
    np.testing.assert_array_equal(cloud.normals, normals)
    np.testing.assert_array_equal(cloud.rim, rim)
    # normals that came with the cloud are kept (normalised); the rims use them
    given = CloudNeighbourhoods(points, normals=3.0 * normals)
    np.testing.assert_allclose(given.normals_at(ids), normals[ids], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(
        given.rim, cloud_boundary_mask(points, given.given_normals, neighbours=neighbours))


def test_separated_pieces_are_the_face_sized_parts_without_strays():
    def grid(half: float, step: float) -> np.ndarray:
        g = np.arange(-half, half + 1e-9, step)
        x, y = np.meshgrid(g, g)
        return np.c_[x.ravel(), y.ravel()]

    xy = grid(70.0, 3.0)
    xy = xy[np.hypot(*xy.T) < 70.0]
    cap = np.c_[xy, np.sqrt(90.0**2 - (xy**2).sum(1))]             # a face-sized cap
    table = np.c_[grid(100.0, 4.0), np.zeros(51 * 51)][:, [0, 2, 1]] - [0.0, 150.0, 0.0]
    speck = np.c_[grid(10.0, 3.0), np.zeros(49)] + [0.0, 0.0, 300.0]  # too small a piece
    strays = np.random.default_rng(2).uniform(-300, 300, (30, 3)) + np.array([0.0, 0.0, 900.0])
    points = np.r_[cap, table, speck, strays]
    pieces = separated_pieces(points)
    assert [len(p) for p in pieces] == [len(table), len(cap)]
    np.testing.assert_array_equal(pieces[0], len(cap) + np.arange(len(table)))
    np.testing.assert_array_equal(pieces[1], np.arange(len(cap)))
    assert [len(p) for p in separated_pieces(cap)] == [len(cap)]
    assert separated_pieces(speck) == []   # nothing face-sized
