"""Landmark fitting of monocular video against synthetic truth (no detector needed).

The default model's MediaPipe points, posed along known head-pose and expression curves,
are projected through a pinhole camera with 0.5 px of Gaussian noise; the fit must recover
the curves. Tolerances: Pearson >= 0.9 for every animated unit (range >= 0.3) and the
pose within 2 degrees and 5 mm (issue 13), with the personalised (here: the true)
identity fixed.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import facefit
from facefit.fitting.video import (
    LandmarkFitter,
    PinholeCamera,
    VideoOptions,
    _interpolate,
    _interpolate_rotations,
    fit_frames,
    head_angles,
)
from facefit.video.correspondence import landmark_correspondence

ANIMATED = {"jawOpen": 0.8, "eyeBlinkLeft": 0.9, "eyeBlinkRight": 0.7,
            "mouthSmileLeft": 0.6, "browInnerUp": 0.7, "mouthPucker": 0.5}


@pytest.fixture(scope="module")
def model():
    return facefit.load_model("default")


def synthetic_sequence(model, n=80, noise=0.5, seed=0):
    rng = np.random.default_rng(seed)
    corr = landmark_correspondence(model)
    camera = PinholeCamera.from_fov(512, 512, 50.0)
    t = np.linspace(0, 1, n)
    names = model.expression_names
    psi = np.zeros((n, model.n_expression))
    for j, (name, amp) in enumerate(ANIMATED.items()):
        psi[:, names.index(name)] = amp * np.clip(np.sin(2 * np.pi * (t * (1 + j % 3) + j / 7)),
                                                  0, None)
    angles = np.stack([np.radians(20) * np.sin(2 * np.pi * t),          # yaw
                       np.radians(10) * np.sin(4 * np.pi * t + 1),      # pitch
                       np.radians(8) * np.sin(2 * np.pi * t + 2)], 1)   # roll
    rot = Rotation.from_euler("YXZ", angles)
    trans = np.stack([30 * np.sin(2 * np.pi * t), 15 * np.cos(2 * np.pi * t),
                      -420 + 40 * np.sin(2 * np.pi * t)], 1)
    observed, detected = {}, {}
    for k in range(n):
        verts = model.instance(expression=psi[k])
        cam = corr.points(verts) @ rot[k].as_matrix().T + trans[k]
        px = camera.project(cam) + rng.normal(0, noise, (len(cam), 2))
        depth = (cam[:, 2] - cam[:, 2].mean()) * camera.focal / -cam[:, 2].mean()
        observed[k] = px
        detected[k] = np.column_stack([px, -depth])  # like MediaPipe: px, nearer = smaller
    return corr, camera, observed, detected, psi, rot, trans


def test_synthetic_truth_curves_and_pose(model):
    corr, camera, observed, detected, psi, rot, trans = synthetic_sequence(model)
    opts = VideoOptions(calibrate_landmarks=False)
    fitter = LandmarkFitter(model, corr, camera, opts)
    rotvecs, translations, expressions, errors, _ = fit_frames(fitter, observed, detected,
                                                                len(observed))
    names = model.expression_names
    for name in ANIMATED:
        j = names.index(name)
        r = np.corrcoef(psi[:, j], expressions[:, j])[0, 1]
        assert r >= 0.9, (name, r)
    angle = (Rotation.from_rotvec(rotvecs) * rot.inv()).magnitude()
    assert np.degrees(angle).max() < 2.0
    assert np.linalg.norm(translations - trans, axis=1).max() < 5.0
    assert np.median([e.mean() for e in errors.values()]) < 1.0  # noise 0.5 px per axis


def test_lost_frames_are_interpolated_not_filled(model):
    times = np.arange(6) / 30
    known = np.array([True, True, False, False, True, True])
    values = np.array([[0.0], [0.3], [9.0], [9.0], [0.6], [0.6]])
    out = _interpolate(times, known, values)
    np.testing.assert_allclose(out[:, 0], [0.0, 0.3, 0.4, 0.5, 0.6, 0.6])
    rv = np.zeros((6, 3))
    rv[4:, 1] = 0.3
    rot = _interpolate_rotations(times, known, rv)
    np.testing.assert_allclose(rot[2:4, 1], [0.1, 0.2], atol=1e-9)


def test_camera_projection_and_head_angles():
    camera = PinholeCamera.from_fov(640, 480, 60.0)
    assert camera.fov_deg == pytest.approx(60.0)
    np.testing.assert_allclose(camera.project(np.array([[0.0, 0.0, -500.0]])), [[320, 240]])
    # +Y up in the camera is up (smaller v) in the image
    assert camera.project(np.array([[0.0, 10.0, -500.0]]))[0, 1] < 240
    p = np.array([[12.0, -7.0, -400.0]])
    eps = 1e-6
    num = np.stack([(camera.project(p + eps * e) - camera.project(p - eps * e)) / (2 * eps)
                    for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(camera.jacobian(p), num, rtol=1e-6)
    yaw = Rotation.from_euler("Y", 0.3).as_rotvec()[None]
    np.testing.assert_allclose(head_angles(yaw), [[0.3, 0.0, 0.0]], atol=1e-12)


def test_identity_from_video_lowers_the_error(model):
    """A person unlike the mean: estimating the identity from key frames fits better."""
    from facefit.fitting.reprojection import estimate_identity, key_frames

    person = model.with_mean(model.instance(np.random.default_rng(3).normal(0, 1.0,
                                                                          model.n_identity)))
    corr, camera, observed, detected, *_ = synthetic_sequence(person, n=30)
    fixed = LandmarkFitter(model, corr, camera, VideoOptions(calibrate_landmarks=False))
    _, _, _, err_fixed, _ = fit_frames(fixed, observed, detected, 30)
    video = LandmarkFitter(model, corr, camera, VideoOptions(calibrate_landmarks=False))
    estimate_identity(video, observed, detected, key_frames(list(range(30)), 10))
    _, _, _, err_video, _ = fit_frames(video, observed, detected, 30)
    fixed_mean = np.mean([e.mean() for e in err_fixed.values()])
    video_mean = np.mean([e.mean() for e in err_video.values()])
    assert video_mean < 0.6 * fixed_mean
