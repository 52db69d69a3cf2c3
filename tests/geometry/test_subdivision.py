"""Repeated midpoint subdivision as one sparse operator (one level: tests/models/test_base.py)."""

from __future__ import annotations

import numpy as np
import trimesh

from facefit.geometry.subdivision import midpoint_subdivision, repeated_midpoint_subdivision


def test_repeated_levels_compose_the_single_steps():
    mesh = trimesh.creation.icosphere(subdivisions=0)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    identity, same = repeated_midpoint_subdivision(f, len(v), 0)
    np.testing.assert_array_equal(same, f)
    np.testing.assert_array_equal(identity.toarray(), np.eye(len(v)))
    first, f1 = midpoint_subdivision(f, len(v))
    second, f2 = midpoint_subdivision(f1, first.shape[0])
    operator, faces = repeated_midpoint_subdivision(f, len(v), 2)
    np.testing.assert_array_equal(faces, f2)
    np.testing.assert_allclose(operator @ v, second @ (first @ v), atol=1e-12)
    # every fine vertex is an average of coarse ones: rows sum to one
    np.testing.assert_allclose(np.asarray(operator.sum(axis=1)).ravel(), 1.0)
