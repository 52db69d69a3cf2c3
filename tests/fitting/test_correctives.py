"""Personalised expression shapes: the ridge distribution of residuals onto units, the
residual fields they come from, and a person whose expressions differ from the model's."""

from __future__ import annotations

import numpy as np
import pytest
from _fitting_helpers import EXPRESSIONS, POSES
from _synthetic import bumps, face_model, person_detail, subdivide

from facefit.fitting.correctives import expression_correctives, unit_support
from facefit.fitting.passes import PassFitter, ScanState
from facefit.fitting.personalize import personalize
from facefit.fitting.personalize_options import PersonalizeOptions
from facefit.fitting.tracking import track
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity


def test_one_scan_one_unit_takes_its_share_of_the_residual():
    rng = np.random.default_rng(0)
    residual = rng.normal(size=(1, 50, 3))
    delta = expression_correctives(residual, np.array([[0.6, 0.0]]), ridge=0.1)
    assert delta.shape == (50, 3, 2)
    # ΔV = ψ r / (ψ² + λ): 0.6 / 0.46 of the residual; the unused unit keeps its shape
    np.testing.assert_allclose(delta[..., 0], residual[0] * 0.6 / 0.46, rtol=1e-12)
    np.testing.assert_array_equal(delta[..., 1], 0.0)


def test_independent_scans_recover_the_true_corrections():
    # Three scans, three units, weights of full rank: Ψ ΔV = R has one exact solution,
    # which a vanishing ridge returns; every scan is then explained exactly.
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(40, 3, 3))
    psi = np.array([[0.8, 0.1, 0.0], [0.0, 0.7, 0.3], [0.2, 0.0, 0.9]])
    residuals = np.einsum("kj,ncj->knc", psi, truth)
    delta = expression_correctives(residuals, psi, ridge=1e-10)
    np.testing.assert_allclose(delta, truth, atol=1e-6)
    # with the default ridge the scans are explained in part, never overshot
    partial = expression_correctives(residuals, psi)
    explained = np.einsum("kj,ncj->knc", psi, partial)
    ratio = np.sum(explained * residuals) / np.sum(residuals**2)
    assert 0.5 < ratio < 1.0


def test_support_shares_each_vertex_among_the_units_that_move_it():
    """Against a naive loop over vertices: at each vertex, the ridge solution over the
    units whose support holds it, zeros for the others."""
    rng = np.random.default_rng(2)
    k, n, units = 3, 12, 5
    residuals = rng.normal(size=(k, n, 3))
    psi = rng.uniform(0.0, 1.0, size=(k, units))
    support = rng.uniform(size=(n, units)) < 0.5
    support[0] = False                                  # a vertex no unit moves
    delta = expression_correctives(residuals, psi, ridge=0.1, support=support)
    for i in range(n):  # the reference: one small problem per vertex
        p_i = psi * support[i]
        expected = p_i.T @ np.linalg.solve(p_i @ p_i.T + 0.1 * np.eye(k), residuals[:, i])
        np.testing.assert_allclose(delta[i].T, expected, rtol=1e-10, atol=1e-12)
    np.testing.assert_array_equal(delta[~support.any(1)], 0.0)
    np.testing.assert_array_equal(delta.transpose(0, 2, 1)[~support], 0.0)


def test_a_residual_goes_to_the_unit_that_moves_there():
    # one scan: unit 0 (weight 0.6) moves vertex 0 only, unit 1 (weight 1.0) vertex 1 only.
    # Masking after an unmasked solve would give vertex 0 only 0.6 / 1.46 of its residual
    # (the rest went to unit 1, which cannot move it); solved with the support, 0.6 / 0.46.
    residual = np.ones((1, 2, 3))
    support = np.array([[True, False], [False, True]])
    delta = expression_correctives(residual, np.array([[0.6, 1.0]]), ridge=0.1,
                                   support=support)
    np.testing.assert_allclose(delta[0, :, 0], 0.6 / 0.46)
    np.testing.assert_allclose(delta[1, :, 1], 1.0 / 1.1)
    np.testing.assert_array_equal(delta[0, :, 1], 0.0)
    np.testing.assert_array_equal(delta[1, :, 0], 0.0)


def test_bad_shapes_and_ridge_are_refused():
    with pytest.raises(ValueError, match="same K"):
        expression_correctives(np.zeros((2, 5, 3)), np.zeros((3, 4)))
    with pytest.raises(ValueError, match="ridge"):
        expression_correctives(np.zeros((1, 5, 3)), np.zeros((1, 4)), ridge=0.0)
    with pytest.raises(ValueError, match=r"support must be \(N, n_ex\) = \(5, 4\)"):
        expression_correctives(np.zeros((1, 5, 3)), np.zeros((1, 4)),
                               support=np.ones((5, 3), dtype=bool))


def test_support_is_where_a_unit_moves_the_face():
    basis = np.zeros((4, 3, 2))
    basis[0, :, 0] = [1.0, 0, 0]
    basis[1, :, 0] = [0, 0.005, 0]        # under 1 % of the unit's largest motion
    basis[2, :, 1] = [0, 0, 0.5]
    np.testing.assert_array_equal(unit_support(basis),
                                  [[True, False], [False, False], [False, True], [False, False]])


def test_a_person_who_smiles_differently_gets_their_own_expression_shapes():
    # The person's units 0 and 1 move the face as the model's do plus up to 1.5 mm along the
    # normals (inside each unit's own support); the scans show unit 0 at 0.7 (with unit 2)
    # and unit 1 at 0.8 (with unit 3). The personalised model's shapes of those units come
    # closer to the person's, and a held-out expression of the person is tracked closer to
    # the truth. Two scans cannot tell which of their units a residual belongs to, so the
    # gain is partial: measured, the shapes' RMS error 0.206 -> 0.184 and 0.201 -> 0.171 mm,
    # the held-out vertex error (tracked without per-frame detail, the shapes alone) 0.080
    # -> 0.067 mm.
    model = face_model()
    rng = np.random.default_rng(3)
    theta = rng.normal(size=model.n_identity)
    detail = person_detail(model, 1.0)
    normals = vertex_normals(model.mean, model.faces)
    support = unit_support(model.expression_basis)
    own = model.expression_basis.copy()
    for j, centre in ((0, [0.1, -0.5, 1.0]), (1, [-0.1, 0.55, 1.0])):
        u = model.mean / np.linalg.norm(model.mean, axis=1, keepdims=True)
        c = np.asarray(centre) / np.linalg.norm(centre)
        bump = 1.5 * np.exp(-np.sum((u - c) ** 2, axis=1) / (2 * 0.15**2))
        own[:, :, j] += (bump * support[:, j])[:, None] * normals
    person = model.with_expression_basis(own)

    def scan(psi, pose):
        truth = person.instance(theta, psi) + detail
        vertices, faces = subdivide(truth, model.faces)
        return Scan.from_arrays(pose.apply(vertices), faces, units="mm"), truth

    scans = [scan(psi, pose)[0] for psi, pose in zip(EXPRESSIONS, POSES, strict=True)]
    landmarks = [pose.apply((person.instance(theta, psi) + detail)[model.landmarks["ibug68"]])
                 for psi, pose in zip(EXPRESSIONS, POSES, strict=True)]
    with_own = personalize(model, scans, landmarks, neutral=0)
    without = personalize(model, scans, landmarks, neutral=0, expression_correctives=False)
    n = model.n_vertices
    for j in (0, 1):
        target = own[support[:, j], :, j]
        before = without.model.expression_basis[:n][support[:, j], :, j] - target
        after = with_own.model.expression_basis[:n][support[:, j], :, j] - target
        assert np.sqrt(np.mean(after**2)) < 0.95 * np.sqrt(np.mean(before**2))
    # and only inside each unit's support
    moved = np.linalg.norm(with_own.model.expression_basis[:n] - model.expression_basis, axis=1)
    assert np.all(moved[~support] == 0.0)
    held_out, truth = scan(np.array([0.5, 0.4, 0.0, 0.0]), POSES[0])
    errors = []
    for result in (without, with_own):
        fit = track(result.model, [held_out], detail=False).frames[0]   # the shapes alone
        errors.append(np.median(np.linalg.norm(fit.pose.apply(fit.vertices[:n])
                                               - POSES[0].apply(truth), axis=1)))
    assert errors[1] < 0.9 * errors[0]


def test_a_residual_field_several_mm_deep_is_reached_by_updating_its_correspondences():
    # A 4 mm bump along the normals, only 2-3 model edges wide: the first correspondences'
    # closest points on its flanks are not yet its own, so one step leaves 0.66 mm of its
    # top 6 vertices unreached; updated on the fit plus the field so far, 0.55 mm
    # (converged by the third update: the smooth prior holds the rest).
    model = face_model()
    normals = vertex_normals(model.mean, model.faces)
    unit = model.mean / np.linalg.norm(model.mean, axis=1, keepdims=True)
    bump = 4.0 * bumps(unit, [[0.3, -0.1, 1.0]], 0.12)[:, 0]
    vertices, faces = subdivide(model.mean + bump[:, None] * normals, model.faces)
    scan = Scan.from_arrays(vertices, faces, units="mm")
    state = ScanState("bump", scan, ClosestPoints.from_scan(scan), Similarity.identity(),
                      None, None, None, model.expression_vector())
    fitter = PassFitter(model, [state], PersonalizeOptions(), None)
    fitter.jobs, fitter.directions = 1, normals
    top = bump > 2.0
    errors = {}
    for updates in (1, 3, 5):
        field = fitter.residual_fields(model.identity_vector(), np.zeros(model.n_vertices),
                                       [0], landmark_weight=0.0, max_distance=10.0,
                                       updates=updates)[0]
        errors[updates] = np.mean(np.abs(field - bump)[top])
    assert errors[3] < 0.9 * errors[1]
    assert errors[5] == pytest.approx(errors[3], abs=0.01)
