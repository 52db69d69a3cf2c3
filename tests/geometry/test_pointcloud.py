"""Point-cloud normals and rims."""

from __future__ import annotations

import numpy as np
from _geometry_helpers import sampled_cap
from scipy.spatial import cKDTree

from facefit.geometry.pointcloud import (
    CloudNeighbourhoods,
    cloud_boundary_mask,
    estimate_point_normals,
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
