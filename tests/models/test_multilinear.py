"""MultilinearFaceModel and the HOSVD builder (Vlasic et al. 2005)."""

from __future__ import annotations

import numpy as np
import pytest

from facefit.errors import InvalidInputError
from facefit.models import MultilinearFaceModel, hosvd_model
from facefit.models.native import load_native, save_native


def test_instance_is_the_tucker_formula(multilinear_model):
    rng = np.random.default_rng(4)
    theta, psi = rng.normal(size=4), rng.normal(size=3)
    core = multilinear_model.core
    expected = multilinear_model.mean + np.einsum("vcij,i,j->vc", core, theta, psi)
    np.testing.assert_allclose(multilinear_model.instance(theta, psi), expected, atol=1e-12)


def test_expression_none_is_the_neutral_expression(multilinear_model):
    np.testing.assert_array_equal(multilinear_model.instance(),
                                  multilinear_model.instance(None, [1.0, 0.2, -0.3]))
    # defaults: Gaussian priors on both modes (not blendshape bounds)
    assert np.all(np.isinf(multilinear_model.expression_prior.upper))
    np.testing.assert_array_equal(multilinear_model.expression_prior.sigma, np.ones(3))


def test_core_shape_mismatch_raises(multilinear_model):
    with pytest.raises(InvalidInputError, match=r"core must have shape .*got \(20, 3, 4\)"):
        MultilinearFaceModel(multilinear_model.mean, multilinear_model.faces, np.zeros((20, 3, 4)))
    with pytest.raises(InvalidInputError, match=r"neutral expression coefficients must have"):
        MultilinearFaceModel(multilinear_model.mean, multilinear_model.faces,
                             multilinear_model.core, neutral_expression=[1.0])


def known_rank_tensor(grid_mesh, n_id=7, n_ex=6, ranks=(3, 2), seed=0):
    """``S + G ×₂ A ×₃ B`` with column-centred ``A``, ``B``: multilinear rank ``ranks`` after
    the mean shape ``S`` is subtracted (centring keeps the mean equal to ``S``)."""
    rng = np.random.default_rng(seed)
    mean, faces = grid_mesh()
    a = rng.normal(size=(n_id, ranks[0]))
    b = rng.normal(size=(n_ex, ranks[1]))
    a -= a.mean(0)
    b -= b.mean(0)
    g = rng.normal(size=(len(mean), 3, *ranks)) * 5.0
    data = mean[:, :, None, None] + np.einsum("vcrs,ir,es->vcie", g, a, b)
    return data, faces


def training_shape(model, i, e):
    theta = np.array(model.metadata["training_identity_coefficients"][i])
    psi = np.array(model.metadata["training_expression_coefficients"][e])
    return model.instance(theta, psi)


def test_hosvd_reproduces_known_multilinear_rank(grid):
    data, faces = known_rank_tensor(grid)
    model = hosvd_model(data, faces, ranks=(3, 2))
    assert model.core.shape == (20, 3, 3, 2)
    worst = max(np.abs(training_shape(model, i, e) - data[:, :, i, e]).max()
                for i in range(7) for e in range(6))
    assert worst < 1e-9  # exact up to SVD rounding on O(100) mm values
    # one rank fewer in either mode is clearly not enough
    for ranks in ((2, 2), (3, 1)):
        low = hosvd_model(data, faces, ranks=ranks)
        assert np.abs(training_shape(low, 0, 0) - data[:, :, 0, 0]).max() > 1e-3 or \
            max(np.abs(training_shape(low, i, e) - data[:, :, i, e]).max()
                for i in range(7) for e in range(6)) > 1e-3


def test_hosvd_accepts_interleaved_3n_layout(grid):
    data, faces = known_rank_tensor(grid)
    flat = data.reshape(-1, 7, 6)  # (N, 3) rows -> xyzxyz
    a, b = hosvd_model(data, faces, ranks=(3, 2)), hosvd_model(flat, faces, ranks=(3, 2))
    np.testing.assert_allclose(a.core, b.core, atol=1e-12)


def test_hosvd_truncation_error_is_monotone_in_both_ranks(grid):
    rng = np.random.default_rng(1)
    mean, faces = grid()
    data = mean[:, :, None, None] + rng.normal(size=(20, 3, 6, 5))  # full multilinear rank
    error = np.zeros((6, 5))
    for r_id in range(1, 7):
        for r_ex in range(1, 6):
            model = hosvd_model(data, faces, ranks=(r_id, r_ex))
            error[r_id - 1, r_ex - 1] = np.sqrt(sum(
                np.sum((training_shape(model, i, e) - data[:, :, i, e]) ** 2)
                for i in range(6) for e in range(5)))
    # Truncated HOSVD is an orthogonal projection onto nested subspaces, so the error can
    # only fall as either rank grows (1e-9: rounding slack); full ranks are exact.
    assert np.all(np.diff(error, axis=0) <= 1e-9)
    assert np.all(np.diff(error, axis=1) <= 1e-9)
    assert error[0, 0] > 1.0 and error[-1, -1] < 1e-9


def test_hosvd_defaults_priors_identity_neutral(grid):
    data, faces = known_rank_tensor(grid)
    model = hosvd_model(data, faces, ranks=(3, 2), neutral_index=2)
    u_id = np.array(model.metadata["training_identity_coefficients"])
    u_ex = np.array(model.metadata["training_expression_coefficients"])
    # orthonormal columns: RMS of each coefficient over I samples is 1/sqrt(I)
    np.testing.assert_allclose(model.identity_prior.sigma, np.full(3, 1 / np.sqrt(7)), rtol=1e-12)
    np.testing.assert_allclose(model.expression_prior.sigma, np.full(2, 1 / np.sqrt(6)), rtol=1e-12)
    np.testing.assert_allclose(model.identity, u_id.mean(0), atol=1e-15)
    np.testing.assert_array_equal(model.neutral_expression, u_ex[2])
    # mean identity in the neutral expression = average over identities of expression 2
    np.testing.assert_allclose(model.instance(), data[:, :, :, 2].mean(2), atol=1e-9)


@pytest.mark.parametrize("ranks, message", [
    ((0, 2), "ranks must satisfy"),
    ((8, 2), "r_id <= 7"),
    (3, "ranks must be two integers"),
])
def test_hosvd_bad_ranks(ranks, message, grid):
    data, faces = known_rank_tensor(grid)
    with pytest.raises(InvalidInputError, match=message):
        hosvd_model(data, faces, ranks=ranks)


def test_hosvd_bad_tensor_shape():
    with pytest.raises(InvalidInputError, match=r"got \(4, 5\)"):
        hosvd_model(np.zeros((4, 5)), np.zeros((0, 3), int), ranks=(1, 1))


def test_hosvd_model_survives_native_round_trip(tmp_path, grid):
    data, faces = known_rank_tensor(grid)
    model = hosvd_model(data, faces, ranks=(3, 2), neutral_index=1)
    save_native(model, tmp_path / "m.npz")
    back = load_native(tmp_path / "m.npz")
    np.testing.assert_array_equal(back.neutral_expression, model.neutral_expression)
    np.testing.assert_array_equal(back.instance(), model.instance())
    np.testing.assert_array_equal(training_shape(back, 4, 3), training_shape(model, 4, 3))
