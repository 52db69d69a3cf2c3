"""Shared FaceModel behaviour, run on both model kinds: coefficients, derived models."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from facefit.errors import InvalidInputError
from facefit.geometry.subdivision import midpoint_subdivision
from facefit.models import CoefficientPrior


def random_coefficients(model, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=model.n_identity), rng.uniform(size=model.n_expression)


def test_fd_jacobians(any_model):
    theta, psi = random_coefficients(any_model)
    h = 1e-6
    for what, jac, n in (("identity", any_model.identity_jacobian, any_model.n_identity),
                         ("expression", any_model.expression_jacobian, any_model.n_expression)):
        exact = jac(theta, psi)
        assert exact.shape == (any_model.n_vertices, 3, n)
        for k in range(n):
            step = np.zeros(n)
            step[k] = h
            args = ((theta + step, psi), (theta - step, psi)) if what == "identity" else \
                ((theta, psi + step), (theta, psi - step))
            fd = (any_model.instance(*args[0]) - any_model.instance(*args[1])) / (2 * h)
            # Central differences of a (bi)linear map are exact up to rounding: values are
            # O(10), so rounding is ~1e-15 * 10 / 1e-6 ≈ 1e-8.
            np.testing.assert_allclose(exact[:, :, k], fd, atol=1e-7)


def test_expression_dict_equals_array(any_model):
    theta, _ = random_coefficients(any_model)
    as_dict = any_model.instance(theta, {"smile": 0.7, "blink": 0.25})
    as_array = any_model.instance(theta, [0.0, 0.7, 0.25])
    np.testing.assert_array_equal(as_dict, as_array)


def test_identity_none_uses_stored_identity(any_model):
    np.testing.assert_array_equal(any_model.instance(None, [0.1, 0.2, 0.3]),
                                  any_model.instance(any_model.identity, [0.1, 0.2, 0.3]))


@pytest.mark.parametrize("bad, quoted", [
    ({"grin": 1.0}, "grin"),
    ([1.0, 2.0], "got 2"),
    ([0.0, np.nan, 0.0], "NaN"),
])
def test_bad_expression_raises_and_quotes_input(any_model, bad, quoted):
    with pytest.raises(InvalidInputError, match=quoted):
        any_model.instance(None, bad)


def test_bad_identity_length_raises(any_model):
    with pytest.raises(InvalidInputError, match=r"identity coefficients must have length 4, got 7"):
        any_model.identity_jacobian(np.zeros(7), None)


def test_with_mean_replaces_mean_keeps_bases(any_model):
    theta, psi = random_coefficients(any_model)
    shift = np.array([1.0, -2.0, 3.0])
    moved = any_model.with_mean(any_model.mean + shift, identity=theta, metadata={"fit": 1})
    assert moved.kind == any_model.kind
    np.testing.assert_allclose(moved.instance(theta, psi), any_model.instance(theta, psi) + shift,
                               atol=1e-12)
    np.testing.assert_array_equal(moved.identity, theta)
    assert moved.metadata["fit"] == 1 and "fit" not in any_model.metadata
    with pytest.raises(InvalidInputError, match=r"new mean must have shape \(20, 3\)"):
        any_model.with_mean(np.zeros((3, 3)))


@pytest.mark.parametrize("levels", [1, 2])
def test_subdivided_instance_is_subdivided_instance(any_model, levels):
    theta, psi = random_coefficients(any_model, seed=3)
    fine = any_model.subdivided(levels)
    expected, faces, n = any_model.instance(theta, psi), any_model.faces, any_model.n_vertices
    for _ in range(levels):
        operator, faces = midpoint_subdivision(faces, n)
        expected, n = operator @ expected, operator.shape[0]
    np.testing.assert_allclose(fine.instance(theta, psi), expected, atol=1e-10)
    np.testing.assert_array_equal(fine.faces, faces)
    assert len(fine.faces) == 4**levels * len(any_model.faces)
    # Old vertices keep their ids, so landmark ids carry over unchanged.
    for name, ids in any_model.landmarks.items():
        np.testing.assert_array_equal(fine.landmarks[name], ids)
    assert fine.metadata["subdivision_levels"] == levels


def test_subdivided_regions_take_midpoints_of_edges_touching_them(any_model):
    fine = any_model.subdivided()
    operator, _ = midpoint_subdivision(any_model.faces, any_model.n_vertices)
    lips = set(any_model.regions["lips"].tolist())  # grid vertices 1, 2, 6, 7: a square
    expected = set(lips)
    rows = sp.csr_matrix(operator)[any_model.n_vertices:]
    for r in range(rows.shape[0]):
        parents = set(rows.indices[rows.indptr[r]:rows.indptr[r + 1]].tolist())
        if parents & lips:
            expected.add(any_model.n_vertices + r)
    assert set(fine.regions["lips"].tolist()) == expected
    # every edge touching the square 1-2-7-6 gets its midpoint: more than the 5 edges
    # inside it (4 sides, 1 diagonal), fewer than all edges
    assert 4 + 5 < len(expected) < fine.n_vertices


def test_subdivided_zero_levels_is_equal_copy(any_model):
    copy = any_model.subdivided(0)
    assert copy is not any_model
    np.testing.assert_array_equal(copy.instance(), any_model.instance())
    with pytest.raises(InvalidInputError, match=r"non-negative integer"):
        any_model.subdivided(-1)


def test_prior_validation_and_clip():
    prior = CoefficientPrior.bounded(3)
    np.testing.assert_array_equal(prior.clip(np.array([-1.0, 0.5, 2.0])), [0.0, 0.5, 1.0])
    assert np.all(np.isinf(prior.sigma))
    with pytest.raises(InvalidInputError, match=r"equal lengths"):
        CoefficientPrior(np.ones(2), np.zeros(3), np.ones(3))
    assert len(CoefficientPrior.gaussian([1, 2]).subset(np.array([1]))) == 1


def test_constructor_rejects_out_of_range_landmarks(linear_model):
    from facefit.models import LinearFaceModel

    with pytest.raises(InvalidInputError, match=r"landmark set 'x' holds vertex ids 0..99"):
        LinearFaceModel(linear_model.mean, linear_model.faces, linear_model.identity_basis,
                        linear_model.expression_basis, landmarks={"x": [0, 99]})


def test_constant_jacobians_are_what_the_capability_says(any_model):
    """``has_constant_jacobians``: a fit may compute the Jacobians once exactly when they
    are the same at any coefficients (linear), and must not when they change (multilinear:
    bilinear in ``(θ, ψ)``, each Jacobian is linear in the other block)."""
    theta, psi = random_coefficients(any_model, seed=4)
    pairs = [(any_model.identity_jacobian(None, None), any_model.identity_jacobian(theta, psi)),
             (any_model.expression_jacobian(None, None),
              any_model.expression_jacobian(theta, psi))]
    constant = all(np.array_equal(a, b) for a, b in pairs)
    assert any_model.has_constant_jacobians == constant
    assert any_model.has_constant_jacobians == (any_model.kind == "linear")
    # the capability carries over to the models derived from it
    assert any_model.subdivided().has_constant_jacobians == any_model.has_constant_jacobians
