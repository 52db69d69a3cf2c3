"""Landmarks moved to where a person's annotations sit (fitting/landmark_embedding.py)."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from _fitting_helpers import POSES
from _synthetic import face_model
from test_personalize import FAST, METRES, make_person

from facefit.errors import InvalidInputError
from facefit.fitting.landmark_embedding import (
    MIN_LANDMARK_SHIFT_MM,
    annotated_landmark_ids,
    with_annotated_landmarks,
)
from facefit.fitting.personalize import personalize
from facefit.models import load_model
from facefit.output.personalization import write_personalization


@pytest.fixture(scope="module")
def fitted_vertices():
    """Three scans' 'fits' of a 400-vertex cloud, each in its own frame (mm)."""
    rng = np.random.default_rng(3)
    base = rng.uniform(-50, 50, size=(400, 3))
    return np.stack([base + rng.normal(scale=0.2, size=base.shape) + 100.0 * k
                     for k in range(3)])


def test_distances_match_a_naive_loop(fitted_vertices):
    rng = np.random.default_rng(4)
    annotations = rng.uniform(-50, 50, size=(3, 6, 3)) + 100.0 * np.arange(3)[:, None, None]
    annotations[1, 2] = np.nan               # landmark 2 not annotated on scan 1
    ids = np.array([0, 5, 9, -1, 17, 30])
    result = annotated_landmark_ids(fitted_vertices, annotations, ids, min_shift_mm=0.0)
    for row in range(6):
        seen = [k for k in range(3) if np.all(np.isfinite(annotations[k, row]))]
        rms = [np.sqrt(np.mean([np.sum((fitted_vertices[k, v] - annotations[k, row]) ** 2)
                                for k in seen])) for v in range(400)]
        assert result.annotated_mm[row] == pytest.approx(min(rms), abs=1e-9)
        assert result.ids[row] == int(np.argmin(rms))
        if ids[row] >= 0:
            assert result.model_mm[row] == pytest.approx(rms[ids[row]], abs=1e-9)
        else:
            assert np.isnan(result.model_mm[row])


def test_annotation_noise_moves_nothing(fitted_vertices):
    # The annotations are the model's own vertices plus 0.3 mm per axis: the model's vertex
    # is within noise of the best, so no landmark moves.
    rng = np.random.default_rng(5)
    ids = np.arange(0, 400, 7)
    annotations = fitted_vertices[:, ids] + rng.normal(scale=0.3, size=(3, len(ids), 3))
    result = annotated_landmark_ids(fitted_vertices, annotations, ids)
    assert not result.moved.any()
    np.testing.assert_array_equal(result.ids, ids)
    assert np.all(result.model_mm - result.annotated_mm <= MIN_LANDMARK_SHIFT_MM)


def test_a_consistent_offset_moves_the_landmark_to_the_annotated_vertex(fitted_vertices):
    # Landmark 0 is annotated, on every scan, where vertex 123 is (another convention);
    # landmark 1 where its own vertex is. Only landmark 0 moves, and to vertex 123.
    ids = np.array([10, 20, -1, 30])
    annotations = fitted_vertices[:, [123, 20, 77, 30]].copy()
    annotations[:, 3] = np.nan                # never annotated: keeps its id
    result = annotated_landmark_ids(fitted_vertices, annotations, ids)
    np.testing.assert_array_equal(result.ids, [123, 20, 77, 30])
    np.testing.assert_array_equal(result.moved, [True, False, True, False])
    assert result.annotated_mm[0] == pytest.approx(0.0, abs=1e-6)
    assert np.isnan(result.annotated_mm[3]) and np.isnan(result.model_mm[3])
    summary = result.summary()
    assert summary["moved"] == 2 and set(summary["landmarks"]) == {"0", "2"}
    assert summary["landmarks"]["2"]["model_mm"] is None


def test_mismatched_shapes_are_refused(fitted_vertices):
    with pytest.raises(ValueError, match=r"\(K, N, 3\).*\(3, 5, 3\)"):
        annotated_landmark_ids(fitted_vertices, np.zeros((3, 5, 3)), np.arange(4))


def test_the_model_copy_has_the_moved_set_and_the_original_is_untouched():
    model = face_model()
    ids = model.landmarks["ibug68"].copy()
    fitted = [model.mean, model.mean + 1.0]
    annotations = [model.mean[ids], None]
    annotations[0][5] = model.mean[ids[40]]   # landmark 5 annotated at landmark 40's vertex
    moved, embedding = with_annotated_landmarks(model, fitted, annotations)
    assert embedding.moved.sum() == 1
    assert moved.landmarks["ibug68"][5] == ids[40]
    np.testing.assert_array_equal(model.landmarks["ibug68"], ids)
    assert with_annotated_landmarks(model, fitted, [None, None]) == (model, None)


def test_with_mean_refuses_landmark_ids_beyond_the_mesh():
    model = face_model()
    with pytest.raises(InvalidInputError, match=r"'ibug68' holds vertex ids .* has \d+ vert"):
        model.with_mean(model.mean, landmarks={"ibug68": [0, model.n_vertices]})


def test_personalized_models_follow_a_consistently_offset_annotation(tmp_path):
    # Every scan's landmark 19 (a brow point) is annotated 5-7 mm away, at another vertex's
    # true position: both saved models move it there; the other (exact) landmarks stay.
    model = face_model()
    person = make_person(model)
    ids = model.landmarks["ibug68"]
    distance = np.linalg.norm(model.mean - model.mean[ids[19]], axis=1)
    target = int(np.flatnonzero((distance > 5.0) & (distance < 7.0))[0])
    landmarks = [lm.copy() for lm in person["landmarks"]]
    for k, truth in enumerate(person["truths"]):
        to_file = 1e-3 if k == METRES else 1.0
        landmarks[k][19] = POSES[k].apply(truth[target][None])[0] * to_file
    result = personalize(model, person["scans"], landmarks, **FAST)
    assert np.flatnonzero(result.landmark_embedding.moved).tolist() == [19]
    assert result.model.landmarks["ibug68"][19] == target
    assert result.identity_model.landmarks["ibug68"][19] == target
    out = write_personalization(result, tmp_path / "out")
    report = json.loads((out / "report.json").read_text())
    assert set(report["landmark_embedding"]["landmarks"]) == {"19"}
    assert report["landmark_embedding"]["landmarks"]["19"]["model_mm"] > 4.0
    assert load_model(out / "personalized.npz").landmarks["ibug68"][19] == target


def test_moved_landmarks_are_logged_with_the_largest_gain(caplog):
    model = face_model()
    ids = model.landmarks["ibug68"].copy()
    undefined = model.with_mean(model.mean, landmarks={"ibug68": np.where(
        np.arange(len(ids)) == 7, -1, ids)})
    annotations = model.mean[ids].copy()
    annotations[5] = model.mean[ids[40]]
    with caplog.at_level(logging.INFO, logger="facefit.fitting.landmark_embedding"):
        with_annotated_landmarks(undefined, [model.mean], [annotations])
    gain = np.linalg.norm(model.mean[ids[40]] - model.mean[ids[5]])
    assert (f"2 of 68 'ibug68' landmarks moved to the vertices the annotations mark (row 5 "
            f"the most: {gain:.1f} mm") in caplog.text
    caplog.clear()
    only_undefined = model.mean[ids].copy()          # row 7 alone moves: it had no vertex
    with caplog.at_level(logging.INFO, logger="facefit.fitting.landmark_embedding"):
        with_annotated_landmarks(undefined, [model.mean], [only_undefined])
    assert "1 of 68 'ibug68' landmarks moved" in caplog.text and "row 7" in caplog.text
    assert "nan mm" in caplog.text
