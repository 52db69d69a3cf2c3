"""LinearFaceModel: M(θ, ψ) = S + Σ θ_i U_i + Σ ψ_j V_j."""

from __future__ import annotations

import numpy as np
import pytest

from facefit.errors import InvalidInputError
from facefit.models import LinearFaceModel


def test_instance_is_the_linear_formula(linear_model):
    rng = np.random.default_rng(5)
    theta, psi = rng.normal(size=4), rng.uniform(size=3)
    expected = (linear_model.mean + np.einsum("vck,k->vc", linear_model.identity_basis, theta)
                + np.einsum("vck,k->vc", linear_model.expression_basis, psi))
    np.testing.assert_allclose(linear_model.instance(theta, psi), expected, atol=1e-12)


def test_defaults_neutral_and_priors(linear_model):
    neutral = linear_model.instance(np.zeros(4))
    np.testing.assert_array_equal(neutral, linear_model.mean)
    # blendshape weights default to [0, 1] bounds, identity to the given Gaussian
    np.testing.assert_array_equal(linear_model.expression_prior.upper, np.ones(3))
    np.testing.assert_array_equal(linear_model.identity_prior.sigma, [3.0, 2.0, 1.0, 0.5])
    assert linear_model.identity_names == [f"identity{i:03d}" for i in range(4)]


def test_basis_shape_mismatch_raises(linear_model):
    with pytest.raises(InvalidInputError,
                       match=r"identity basis must have shape .*got \(5, 3, 2\)"):
        LinearFaceModel(linear_model.mean, linear_model.faces, np.zeros((5, 3, 2)),
                        linear_model.expression_basis)
    with pytest.raises(InvalidInputError, match=r"2 expression names for 3"):
        LinearFaceModel(linear_model.mean, linear_model.faces, linear_model.identity_basis,
                        linear_model.expression_basis, expression_names=["a", "b"])


def test_bad_faces_raise(linear_model):
    with pytest.raises(InvalidInputError, match=r"faces index vertices 0..20"):
        LinearFaceModel(linear_model.mean, [[0, 1, 20]], linear_model.identity_basis,
                        linear_model.expression_basis)
