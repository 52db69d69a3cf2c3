"""Automatic landmarks on scans: the lifting of pixels onto the rendered surface, MediaPipe
on a rendering of the bundled example scan against its truth, and the checks that turn a
false detection away."""

from __future__ import annotations

import importlib.util
import json
import os
from importlib.resources import files

import numpy as np
import pytest

import facefit
from facefit.errors import FacefitError
from facefit.fitting.metrics import points_to_surface
from facefit.geometry.scan import Scan, load_scan
from facefit.geometry.transforms import Similarity
from facefit.render import camera_for, render
from facefit.video.scan_landmarks import (
    MAPPING_FILE,
    detect_scan_landmarks,
    front_surface,
    lift_pixels,
    scan_correspondence,
    view_camera,
)

EXAMPLES = files("facefit") / "examples"


@pytest.fixture(scope="module")
def model():
    return facefit.load_model("default")


@pytest.fixture(scope="module")
def mediapipe_installed():
    if importlib.util.find_spec("mediapipe") is None:
        message = 'mediapipe not installed (pip install "facefit[video]")'
        if os.environ.get("FACEFIT_REQUIRE_VIDEO"):
            pytest.fail(message)
        pytest.skip(message)


@pytest.fixture(scope="module")
def example():
    """The example neutral scan (scan frame, mm) and its true pose and face."""
    truth = json.loads((EXAMPLES / "truth.json").read_text())
    record = truth["scans"][0]
    scan = load_scan(str(EXAMPLES / record["file"]))
    pose = Similarity(1.0, np.asarray(record["rotation"]), np.asarray(record["translation_mm"]))
    return scan, pose, np.asarray(truth["identity"])


def test_lifted_pixels_lie_on_the_surface_and_rims_are_dropped(model):
    camera = camera_for(model.mean[model.regions["face"]], width=256, height=256)
    picture = render(model.mean, model.faces, camera=camera)
    rows, cols = np.mgrid[0:256:7, 0:256:7]
    xy = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], axis=1)
    points = lift_pixels(picture, xy)
    lifted = np.all(np.isfinite(points), axis=1)
    assert lifted.sum() > 300
    # a pixel centre's depth is interpolated on its triangle: the point is on the mesh
    distance = points_to_surface(points[lifted], model.mean, model.faces)
    assert distance.max() < 1e-6
    # nothing lifted from the background, nor from pixels next to it (a silhouette)
    covered = picture.mask[rows.ravel(), cols.ravel()]
    assert not np.any(lifted & ~covered)
    near_edge = np.zeros_like(covered)
    for dr in (-2, 0, 2):
        for dc in (-2, 0, 2):
            r = np.clip(rows.ravel() + dr, 0, 255)
            c = np.clip(cols.ravel() + dc, 0, 255)
            near_edge |= ~picture.mask[r, c]
    assert not np.any(lifted & near_edge)


def test_scan_mapping_is_on_the_default_face(model):
    correspondence = scan_correspondence(model)
    assert correspondence.source == "mediapipe-468"
    np.testing.assert_allclose(correspondence.barycentric.sum(axis=1), 1.0, atol=1e-6)
    assert set(np.unique(correspondence.vertex_ids).tolist()) <= set(
        model.regions["face"].tolist())
    # subdivided (personalised) models carry the same points (to float32 rounding of the
    # stored model, 1e-5 mm)
    fine = model.subdivided(1)
    np.testing.assert_allclose(scan_correspondence(fine).points(fine.mean),
                               correspondence.points(model.mean), atol=1e-4)
    assert MAPPING_FILE.endswith(".csv")


def test_a_model_not_made_from_the_default_has_no_scan_mapping():
    from _synthetic import face_model

    with pytest.raises(FacefitError, match=r"not derived from the default model|no landmarks"):
        scan_correspondence(face_model())


def test_detects_the_example_scan_where_its_truth_is(mediapipe_installed, model, example):
    scan, pose, identity = example
    marks = detect_scan_landmarks(model, scan, pose)
    assert marks is not None and len(marks) > 200   # measured 243 of 468
    truth = pose.apply(model.instance(identity))
    expected = np.einsum("lc,lcd->ld", marks.barycentric, truth[marks.triangles])
    error = np.linalg.norm(marks.points - expected, axis=1)
    # measured: median 3.9 mm, p90 6.4 mm (smile 3.2 / 5.8, open jaw 5.3 / 11.3), the
    # example's 1-2 mm bumps included: a guide and a check, not a precise landmark (the
    # bound leaves ~25 % for another MediaPipe build)
    assert np.median(error) < 5.0, np.median(error)
    assert np.percentile(error, 90) < 8.0


def test_a_wrong_view_gives_no_landmarks(mediapipe_installed, model, example):
    scan, pose, _ = example
    # the head upside down in the picture: MediaPipe may "see" a face, not this one
    flip = Similarity(1.0, np.diag([-1.0, -1.0, 1.0]), np.zeros(3))
    assert detect_scan_landmarks(model, scan, pose.compose(flip)) is None
    # from behind: the inside of the shell
    behind = Similarity(1.0, np.diag([-1.0, 1.0, -1.0]), np.zeros(3))
    assert detect_scan_landmarks(model, scan, pose.compose(behind)) is None


def test_a_point_cloud_gets_landmarks_as_its_mesh_does(mediapipe_installed, model, example):
    scan, pose, identity = example
    cloud = Scan.from_arrays(scan.vertices, None, units="mm")
    marks = detect_scan_landmarks(model, cloud, pose)
    assert marks is not None and len(marks) > 200
    truth = pose.apply(model.instance(identity))
    error = np.linalg.norm(marks.points - np.einsum("lc,lcd->ld", marks.barycentric,
                                                    truth[marks.triangles]), axis=1)
    # measured: 257 points, median 3.2 mm, p90 5.3 mm (the mesh: 3.9 / 6.4)
    assert np.median(error) < 5.0 and np.percentile(error, 90) < 8.0


def test_front_surface_keeps_what_the_camera_sees(model):
    camera = view_camera(model)
    faces = front_surface(model.mean, camera)
    used = np.unique(faces)
    toward = np.zeros(model.n_vertices, bool)
    toward[used] = True
    # the face is seen, the back of the head is not
    face = model.regions["face"]
    assert toward[face].mean() > 0.8
    behind = model.mean[:, 2] < model.mean[:, 2].min() + 30.0
    assert not toward[behind].any()


def test_mediapipe_says_nothing_on_the_terminal(mediapipe_installed, model, example, capfd):
    # its C++ start-up notes (TFLite's "Created TensorFlow Lite XNNPACK delegate", absl's
    # "Feedback manager requires ...") bypass Python's logging and land on file descriptor 2
    scan, pose, _ = example
    for _ in range(2):
        assert detect_scan_landmarks(model, scan, pose) is not None
    err = capfd.readouterr().err
    assert "TensorFlow Lite" not in err and "Feedback manager" not in err, err
