"""Robust ICP."""

from __future__ import annotations

import numpy as np
import pytest
from _geometry_helpers import bumpy_half_head
from scipy.spatial.transform import Rotation

from facefit.errors import FittingError, InvalidInputError
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.icp import icp_similarity
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.transforms import Similarity


def test_icp_similarity_recovers_pose_and_scale():
    v, f = bumpy_half_head()
    target = ClosestPoints(v, f)
    truth = Similarity(1.1, Rotation.from_euler("xyz", [20, -30, 10], degrees=True).as_matrix(),
                       [30.0, -20.0, 400.0])
    # Source: the same surface in another frame; the target sees it through `truth`.
    source = truth.inverse().apply(v)
    normals = truth.inverse().apply_vectors(vertex_normals(v, f))
    init = Similarity(1.0, Rotation.from_rotvec([0.1, -0.15, 0.1]).as_matrix() @ truth.rotation,
                      truth.translation + np.array([8.0, -6.0, 5.0]))
    # Exact data: the only error left is convergence. Point-to-plane converges in a few
    # iterations to ~1e-3 mm; point-to-point creeps along the surface (linear convergence).
    near = Similarity(1.05, Rotation.from_rotvec([0.03, -0.03, 0.0]).as_matrix() @ truth.rotation,
                      truth.translation + np.array([2.0, -2.0, 1.0]))
    for p2p, start, iterations, tol in ((True, init, 30, 0.01), (False, near, 400, 0.5)):
        res = icp_similarity(source[::3], target, start, source_normals=normals[::3],
                             point_to_plane=p2p, iterations=iterations, trim=0.9)
        err = np.linalg.norm(res.transform.apply(source) - v, axis=1)
        assert np.median(err) < tol, (p2p, np.median(err))
        assert res.transform.scale == pytest.approx(1.1, rel=tol / 100)
        assert res.rms < tol
        assert 0.5 < res.inlier_fraction <= 0.9


def test_icp_rejects_borders_and_bad_normals():
    v, f = bumpy_half_head()
    target = ClosestPoints(v, f)
    # Source points beyond the target's border all land on it: they are rejected.
    extra = np.c_[np.zeros(50), np.zeros(50), -np.linspace(100, 150, 50)]
    source = np.vstack([v[::4], extra])
    res = icp_similarity(source, target, Similarity.identity(), trim=1.0, iterations=3)
    # Surface points that are themselves border vertices are rejected too.
    interior = (~target.boundary_vertices[::4]).sum()
    assert res.inlier_fraction == pytest.approx(interior / len(source), abs=1e-9)
    assert res.rms < 1e-6
    # Flipped source normals disagree with every match: nothing usable is left.
    flipped = -vertex_normals(v, f)[::4]
    with pytest.raises(FittingError):
        icp_similarity(v[::4], target, Similarity.identity(), source_normals=flipped)
    with pytest.raises(InvalidInputError):
        icp_similarity(source, target, Similarity.identity(), trim=0.0)
