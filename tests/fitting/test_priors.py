"""The semantic priors: frozen units, exclusive pairs, sparsity weights."""

from __future__ import annotations

import numpy as np
from _synthetic import face_model

from facefit.fitting.priors import (
    DEFAULT_FROZEN_EXPRESSIONS,
    exclusive_pairs,
    exclusive_pins,
    expression_sparsity,
    frozen_mask,
)
from facefit.models import CoefficientPrior

ARKIT = ["jawLeft", "jawRight", "jawOpen", "mouthLeft", "mouthRight", "mouthSmileLeft",
         "mouthSmileRight", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
         "eyeLookDownLeft", "eyeLookInRight", "eyeLookOutRight", "eyeBlinkLeft"]


def test_gaze_units_are_frozen_by_default():
    frozen = frozen_mask(ARKIT, DEFAULT_FROZEN_EXPRESSIONS)
    assert [n for n, f in zip(ARKIT, frozen, strict=True) if f] == [
        "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeLookDownLeft",
        "eyeLookInRight", "eyeLookOutRight"]
    assert not frozen_mask(ARKIT, ()).any()


def test_exclusive_pairs_are_opposite_motions_not_face_sides():
    pairs = {tuple(ARKIT[i] for i in p) for p in exclusive_pairs(ARKIT)}
    assert pairs == {("jawLeft", "jawRight"), ("mouthLeft", "mouthRight"),
                     ("eyeLookInLeft", "eyeLookOutLeft"), ("eyeLookUpLeft", "eyeLookDownLeft"),
                     ("eyeLookInRight", "eyeLookOutRight")}
    # the two sides of a smile are not opposites
    assert ("mouthSmileLeft", "mouthSmileRight") not in pairs


def test_exclusive_pairs_of_ict_style_names():
    names = ["jawLeft", "jawRight", "mouthLeft", "mouthRight", "mouthSmile_L", "mouthSmile_R"]
    pairs = {tuple(names[i] for i in p) for p in exclusive_pairs(names)}
    assert pairs == {("jawLeft", "jawRight"), ("mouthLeft", "mouthRight")}


def test_exclusive_pins_pick_the_weaker_of_an_active_pair():
    pairs = np.array([[0, 1], [3, 4]])
    weights = np.array([[0.8, 0.3, 0.5, 0.0, 0.2],    # jaw pair both on: pin 1
                        [0.1, 0.6, 0.0, 0.4, 0.7]])   # both pairs on: pin 0 and 3
    pins = exclusive_pins(weights, pairs)
    assert pins.tolist() == [[False, True, False, False, False],
                             [True, False, False, True, False]]
    assert not exclusive_pins(weights, np.zeros((0, 2), int)).any()


def test_sparsity_applies_to_one_sided_weights_only():
    model = face_model()
    assert np.all(expression_sparsity(model, 2.0) == 2.0)      # blendshapes in [0, 1]
    pca = model.with_mean(model.mean)
    pca.expression_prior = CoefficientPrior.gaussian(np.ones(model.n_expression))
    assert np.all(expression_sparsity(pca, 2.0) == 0.0)        # signed PCA coefficients
