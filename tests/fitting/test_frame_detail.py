"""The per-frame detail of tracked meshes (facefit.fitting.frame_detail)."""

from __future__ import annotations

import numpy as np
import pytest
from _synthetic import face_model, person_detail, subdivide

from facefit.fitting.correspondences import INNER_LIP_MM
from facefit.fitting.frame_detail import FrameDetail, detail_vertices
from facefit.fitting.frame_fit import FrameFitter, data_subset
from facefit.fitting.tracking import TrackOptions
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.transforms import Similarity

POSE = Similarity.from_rotvec(1.0, [0.1, 0.3, 0.0], [5.0, -3.0, 20.0])


@pytest.fixture(scope="module")
def setting():
    """The mean face, a frame that is the mean plus 1.5 mm of smooth normal detail the
    model cannot form (finer mesh, posed), and the tracking fit's data subset."""
    model = face_model(subdivisions=4)
    bump = person_detail(model, 1.5)
    field = np.einsum("ij,ij->i", bump, vertex_normals(model.mean, model.faces))
    vertices, faces = subdivide(POSE.apply(model.mean + bump), model.faces, 1)
    fitter = FrameFitter(model, TrackOptions().frame_settings())
    return model, field, vertices, faces, fitter


def test_detail_recovers_a_smooth_offset_along_the_normals(setting):
    model, field, vertices, faces, fitter = setting
    detail = FrameDetail(model.mean, model.faces, fitter.subset)
    offsets, normals = detail.offsets(model.mean, POSE,
                                      ClosestPoints(vertices, faces), iterations=2)
    assert offsets.shape == (model.n_vertices,) and normals.shape == (model.n_vertices, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-12)
    error = np.abs(offsets - field)[fitter.candidates]
    # measured: p95 0.027 mm, at most 0.22 (next to the masked cavities, which have no
    # data) of a field of up to 1.48 mm; the smoothness costs a little at the blobs' peaks
    assert np.percentile(error, 95) < 0.1
    assert error.max() < 0.5
    assert np.abs(field).max() > 1.4   # the detail was there to find


def test_detail_over_a_hole_stays_with_the_model(setting):
    """Where the frame shows nothing the model is kept: no detail is invented there."""
    model, field, vertices, faces, fitter = setting
    # cut the frame where the field is strongest: no data over the hole
    peak = POSE.apply(model.mean[np.argmax(np.abs(field))])
    near = np.linalg.norm(vertices - peak, axis=1) < 12.0
    kept = faces[~near[faces].any(axis=1)]
    detail = FrameDetail(model.mean, model.faces, fitter.subset)
    offsets, _ = detail.offsets(model.mean, POSE, ClosestPoints(vertices, kept),
                                iterations=2)
    over_hole = np.linalg.norm(POSE.apply(model.mean) - peak, axis=1) < 8.0
    assert over_hole.sum() > 5 and field[over_hole].min() > 1.0   # what the hole hides
    # measured: at most 0.19 mm over the hole (1.0–1.5 mm of detail hidden there)
    assert np.all(np.isfinite(offsets))
    assert np.abs(offsets[over_hole]).max() < 0.3


def test_smoothness_must_be_positive(setting):
    model, _, _, _, fitter = setting
    with pytest.raises(ValueError, match="smoothness must be positive, got 0"):
        FrameDetail(model.mean, model.faces, fitter.subset, smoothness=0.0)


def test_detail_vertices_are_the_face_and_the_inner_lips():
    # The default model: every unmasked face vertex, and of the mouth interior (masked in
    # the fit) only the vertices within INNER_LIP_MM of the lips.
    import facefit
    from facefit.fitting.correspondences import candidate_mask

    model = facefit.load_model("default")
    candidates = candidate_mask(model, TrackOptions().frame_settings().exclude_regions)
    ids = detail_vertices(model, candidates)
    face = np.intersect1d(model.regions["face"], np.flatnonzero(candidates))
    assert np.isin(face, ids).all()
    inside = model.regions["mouth_interior"]
    to_lips = np.min(np.linalg.norm(model.mean[inside, None] - model.mean[
        model.regions["lips"]][None], axis=2), axis=1)
    chosen = np.isin(inside, ids)
    assert chosen.any() and not chosen.all()
    np.testing.assert_array_equal(chosen, to_lips <= INNER_LIP_MM)
    # a model that names neither region: the face candidates alone
    synthetic = face_model()
    plain = np.ones(synthetic.n_vertices, dtype=bool)
    np.testing.assert_array_equal(detail_vertices(synthetic, plain),
                                  data_subset(synthetic, plain, synthetic.n_vertices))
