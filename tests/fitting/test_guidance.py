"""Automatic landmarks as a check of pass 1: the lip residuals, the warning, and when the
guided second try runs and which result is kept."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import facefit
from facefit.fitting.guidance import (
    MAX_LIP_RESIDUAL_MM,
    automatic_landmark_metrics,
    automatic_landmark_warning,
    guided_retry,
)
from facefit.geometry.transforms import Similarity
from facefit.video.scan_landmarks import ScanLandmarks, scan_correspondence

POSE = Similarity.from_rotvec(1.0, [0.1, -0.3, 0.05], [20.0, -5.0, 300.0])


@pytest.fixture(scope="module")
def model():
    return facefit.load_model("default")


def marks_on(model, instance, lip_shift_mm: float) -> ScanLandmarks:
    """The scan-frame points of the mapping on ``instance``, lip points moved down."""
    corr = scan_correspondence(model)
    points = corr.points(instance)
    lips = np.isin(corr.vertex_ids, model.regions["lips"]).all(axis=1)
    points[lips, 1] -= lip_shift_mm
    return ScanLandmarks(POSE.apply(points), corr.vertex_ids, corr.barycentric, corr.weights)


def test_lip_residuals_measure_how_far_the_lips_are(model):
    marks = marks_on(model, model.mean, 12.0)
    metrics = automatic_landmark_metrics(model, model.mean, POSE, marks)
    assert metrics["points"] == len(marks)
    assert metrics["lips_median_mm"] == pytest.approx(12.0, abs=1e-6)
    assert metrics["median_mm"] < 1e-6        # most points are not on the lips
    warning = automatic_landmark_warning("open.ply", metrics)
    assert warning.startswith("open.ply: the fitted lips end 12.0 mm")
    assert automatic_landmark_warning("open.ply", {"lips_median_mm": 3.0}) is None
    assert automatic_landmark_warning("open.ply", {"lips_median_mm": None}) is None


class FakeFitter:
    """The part of PassFitter that guided_retry uses: its model, states and run."""

    def __init__(self, model, states, result_identity):
        self.source, self.states = model, states
        self.result_identity = result_identity
        self.calls = []

    def run(self, identity, offsets, *, iterations, landmark_schedule, label,
            auto_landmark_schedule=None):
        self.calls.append((label, [auto_landmark_schedule(i) for i in range(iterations)]))
        for state in self.states:
            state.pose = POSE
        return self.result_identity, None


def states_with_lips_off(model, shift_mm):
    expression = model.expression_vector()
    marks = marks_on(model, model.mean, shift_mm)
    return [SimpleNamespace(name="open", pose=POSE, expression=expression,
                            auto_landmarks=marks)]


def test_no_second_try_when_the_lips_are_right(model):
    states = states_with_lips_off(model, 3.0)
    fitter = FakeFitter(model, states, None)
    identity = model.identity_vector()
    assert guided_retry(fitter, identity, [POSE], iterations=5,
                        landmark_schedule=lambda it: 0.0, weight=2.0) is identity
    assert fitter.calls == []


def test_second_try_is_guided_and_kept_when_it_brings_the_lips_closer(model):
    states = states_with_lips_off(model, MAX_LIP_RESIDUAL_MM + 4.0)
    # a second try that ends with the lips 1 mm from the landmarks (emulated by moving
    # the landmarks rather than the fit)
    fitter = FakeFitter(model, states, model.identity_vector())

    def run_and_fix(*args, **kwargs):
        out = FakeFitter.run(fitter, *args, **kwargs)
        states[0].auto_landmarks = marks_on(model, model.mean, 1.0)
        return out

    fitter.run = run_and_fix
    start = Similarity.from_rotvec(1.0, [0.0, 0.0, 0.0], [0.0, 0.0, 300.0])
    states[0].expression = np.full(model.n_expression, 0.3)
    kept = guided_retry(fitter, model.identity_vector(), [start], iterations=5,
                        landmark_schedule=lambda it: 0.0, weight=2.0)
    assert kept is fitter.result_identity
    (label, schedule), = fitter.calls
    assert label == "pass 1 (guided)"
    np.testing.assert_allclose(schedule, [2.0, 1.5, 1.0, 0.5, 0.0])


def test_second_try_is_dropped_when_it_is_no_better(model):
    states = states_with_lips_off(model, MAX_LIP_RESIDUAL_MM + 4.0)
    first_expression = model.expression_vector()   # its own array: restored, not remade
    states[0].expression = first_expression
    fitter = FakeFitter(model, states, model.identity_vector())  # lips as far as before
    identity = model.identity_vector()
    start = Similarity.from_rotvec(1.0, [0.0, 0.0, 0.0], [0.0, 0.0, 300.0])
    kept = guided_retry(fitter, identity, [start], iterations=3,
                        landmark_schedule=lambda it: 0.0, weight=2.0)
    assert kept is identity
    # the first try's poses and expressions are back
    assert states[0].pose is POSE
    assert states[0].expression is first_expression


def test_a_broken_mediapipe_costs_the_check_not_the_fit(model, monkeypatch, caplog):
    pytest.importorskip("mediapipe")
    import facefit.video.scan_landmarks as scan_landmarks
    from facefit.fitting.guidance import automatic_landmark_detector

    calls = []

    def broken(*args):
        calls.append(args)
        raise RuntimeError("could not create the graph")

    monkeypatch.setattr(scan_landmarks, "detect_scan_landmarks", broken)
    detect = automatic_landmark_detector(model, True)
    with caplog.at_level("WARNING", logger="facefit"):
        assert detect(None, POSE) is None
        assert detect(None, POSE) is None          # tried once, then left alone
    assert len(calls) == 1
    assert "MediaPipe failed (RuntimeError: could not create the graph)" in caplog.text
    assert automatic_landmark_detector(model, False) is None


def test_a_mediapipe_that_cannot_load_turns_the_detector_off(model, monkeypatch, caplog):
    pytest.importorskip("mediapipe")
    import facefit.video.scan_landmarks as scan_landmarks
    from facefit.fitting.guidance import automatic_landmark_detector

    def broken():
        raise OSError("libGLESv2.so.2: cannot open shared object file")

    detections = []
    monkeypatch.setattr(scan_landmarks, "load_landmarker", broken)
    monkeypatch.setattr(scan_landmarks, "detect_scan_landmarks",
                        lambda *args: detections.append(args))
    detect = automatic_landmark_detector(model, True)
    with caplog.at_level("WARNING", logger="facefit"):
        detect.prepare()                            # loading ahead fails: said once
        assert detect(None, POSE) is None           # and no detection is tried
    assert detections == []
    assert "MediaPipe failed (OSError: libGLESv2" in caplog.text
