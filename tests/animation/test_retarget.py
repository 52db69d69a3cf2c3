"""Retargeting expression weights from person A's model to person B's."""

from __future__ import annotations

import numpy as np
import pytest
from _synthetic import sphere_model

from facefit.animation.names import ARKIT_NAMES, ICT_NAMES
from facefit.animation.retarget import retarget
from facefit.errors import InvalidInputError


def _person(seed: int, names=ICT_NAMES):
    """Two 'people' from one base model: same expression names, different identities."""
    base = sphere_model(names, seed=0)
    rng = np.random.default_rng(seed)
    theta = rng.normal(size=base.n_identity)
    offset = rng.normal(scale=1.5, size=base.mean.shape)     # personalised correction U*
    return base.with_mean(base.mean + offset, identity=theta)


def test_identical_names_map_one_to_one():
    a, b = _person(1), _person(2)
    psi = np.random.default_rng(6).uniform(size=(5, a.n_expression))
    result = retarget(psi, a, b)
    assert result.mapping.is_identity
    assert result.unmapped == [] and result.missing == []
    np.testing.assert_array_equal(result.weights, psi)
    for t in range(5):
        frame = b.instance(None, result.weights[t])
        # B's face making A's expression: B's personalised instance with A's weights
        np.testing.assert_array_equal(frame, b.instance(None, psi[t]))
        # and not A's face
        assert np.abs(frame - a.instance(None, psi[t])).max() > 1.0


def test_arkit_tracked_ict_played():
    a = sphere_model(ARKIT_NAMES, seed=1)
    b = sphere_model(ICT_NAMES, seed=2)
    psi = np.random.default_rng(7).uniform(size=(3, 52))
    result = retarget(psi, a, b)
    assert result.unmapped == ["tongueOut"]
    assert result.missing == []
    src = {n: i for i, n in enumerate(ARKIT_NAMES)}
    dst = {n: i for i, n in enumerate(ICT_NAMES)}
    for target, source in [("eyeBlink_L", "eyeBlinkLeft"), ("browInnerUp_R", "browInnerUp"),
                           ("jawRight", "jawRight")]:
        np.testing.assert_array_equal(result.weights[:, dst[target]], psi[:, src[source]])


def test_ict_tracked_arkit_played_merges_sides():
    a = sphere_model(ICT_NAMES, seed=1)
    b = sphere_model(ARKIT_NAMES, seed=2)
    psi = np.zeros(53)
    psi[list(ICT_NAMES).index("browInnerUp_L")] = 0.2
    psi[list(ICT_NAMES).index("browInnerUp_R")] = 0.6
    result = retarget(psi, a, b)
    assert result.weights.shape == (52,)
    assert result.weights[list(ARKIT_NAMES).index("browInnerUp")] == pytest.approx(0.4)
    assert result.missing == ["tongueOut"]


def test_no_common_names():
    a = sphere_model(["x", "y"], seed=1, subdivisions=1)
    b = sphere_model(["p", "q"], seed=2, subdivisions=1)
    with pytest.raises(InvalidInputError, match="share no expression names"):
        retarget(np.zeros((1, 2)), a, b)


def test_wrong_shape():
    a = sphere_model(seed=1)
    with pytest.raises(InvalidInputError, match=r"shape \(T, 53\)"):
        retarget(np.zeros((2, 52)), a, a)
