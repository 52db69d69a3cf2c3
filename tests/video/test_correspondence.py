"""MediaPipe ↔ model correspondences: the shipped mapping, subdivided models, the iBUG
fallback and models without landmarks."""

from __future__ import annotations

from importlib.resources import files

import numpy as np
import pytest

import facefit
from facefit.errors import FacefitError
from facefit.video.correspondence import (
    MAPPING_FILE,
    MEDIAPIPE_TO_IBUG68,
    N_MESH_POINTS,
    landmark_correspondence,
    mapping_text,
    read_default_mapping,
)
from facefit.video.scan_landmarks import MAPPING_FILE as SCAN_MAPPING_FILE


@pytest.fixture(scope="module")
def model():
    return facefit.load_model("default")


def test_shipped_mapping_is_on_the_default_face(model):
    face_ids, bary, residual, _ = read_default_mapping()
    assert face_ids.shape == (N_MESH_POINTS,)
    np.testing.assert_allclose(bary.sum(1), 1.0, atol=1e-6)
    assert bary.min() >= 0
    # the registration left every landmark within a few mm of the fitted model (README:
    # median 0.57 mm, max 3.2 mm)
    assert np.median(residual) < 1.0 and residual.max() < 5.0
    corr = landmark_correspondence(model)
    assert corr.source == "mediapipe-468" and len(corr) == N_MESH_POINTS
    face = set(model.regions["face"].tolist())
    assert set(np.unique(corr.vertex_ids).tolist()) <= face


def test_mapping_agrees_with_the_ibug_table(model):
    """MediaPipe's points of the iBUG table land near the model's own ibug68 vertices on
    the mean face: inner 51 median within 6 mm (the two landmark definitions differ by
    ~2.5 mm on the registration fit, plus the mean face's own shape)."""
    corr = landmark_correspondence(model)
    points = corr.points(model.mean)
    d = np.linalg.norm(points[MEDIAPIPE_TO_IBUG68] - model.mean[model.landmarks["ibug68"]],
                       axis=1)
    assert np.median(d[17:]) < 6.0


def test_subdivided_and_personalised_models_use_the_same_points(model):
    fine = model.subdivided(1)
    corr, fine_corr = landmark_correspondence(model), landmark_correspondence(fine)
    assert fine_corr.source == "mediapipe-468"
    # midpoint subdivision is linear, so the points coincide
    np.testing.assert_allclose(fine_corr.points(fine.mean), corr.points(model.mean), atol=1e-4)
    moved = fine.with_mean(fine.mean + 1.0)
    np.testing.assert_allclose(landmark_correspondence(moved).points(moved.mean),
                               corr.points(model.mean) + 1.0, atol=1e-4)


def test_other_models_fall_back_to_ibug68_or_fail(model):
    from facefit.models.linear import LinearFaceModel

    other = LinearFaceModel(model.mean[:, [0, 1, 2]], model.faces[:, [0, 2, 1]],
                            identity_names=[], expression_names=[],
                            identity_basis=np.zeros((model.n_vertices, 3, 0)),
                            expression_basis=np.zeros((model.n_vertices, 3, 0)),
                            landmarks={"ibug68": model.landmarks["ibug68"]})
    corr = landmark_correspondence(other)
    assert corr.source == "ibug68" and len(corr) == 68
    np.testing.assert_array_equal(corr.detector_ids, MEDIAPIPE_TO_IBUG68)
    assert corr.weights[:17].max() < corr.weights[17:].min()  # jaw line down-weighted
    bare = LinearFaceModel(model.mean, model.faces[:, [0, 2, 1]], identity_names=[],
                           expression_names=[],
                           identity_basis=np.zeros((model.n_vertices, 3, 0)),
                           expression_basis=np.zeros((model.n_vertices, 3, 0)))
    with pytest.raises(FacefitError, match="no landmarks facefit can match"):
        landmark_correspondence(bare)


@pytest.mark.parametrize("name", [MAPPING_FILE, SCAN_MAPPING_FILE])
def test_mapping_text_writes_what_the_reader_reads(model, name):
    """The tools write the shipped mappings with mapping_text; the rows it writes from what
    read_default_mapping returns are the shipped file's rows, header hash included."""
    face_ids, bary, residual, sha = read_default_mapping(name)
    text = mapping_text(model.faces, face_ids, bary, residual, ["a comment"])
    shipped = (files("facefit.models") / "data" / name).read_text(encoding="utf-8")
    rows = [line for line in shipped.splitlines() if not line.startswith("#")]
    assert [line for line in text.splitlines() if not line.startswith("#")] == rows
    assert f"# default_faces_sha256={sha}" in text.splitlines()
    assert text.startswith("# a comment\n")
