"""Automatic landmarks as a check of pass 1, and as the guide of its second try.

A surface fit of a scan without landmarks can settle where the surface agrees but the
features do not: on the ICT bench's open-mouth scans pass 1 closes the model's mouth over
the scan's open one, rolls the lower lip in and lays the chin's skin over the scan's lower
lip (lips 10–24 mm from the truth, surface RMS still 0.66–0.72 mm). MediaPipe's points on a
rendering of the scan (:mod:`facefit.video.scan_landmarks`) are never that far off, but
they are 2–4 mm off everywhere, and used as a pull on every fit they bend the identity of a
person the model fits well (measured on the exact bench: vertex error +0.05–0.2 mm). So they
are a check first: after pass 1, a scan whose fitted lips lie more than
:data:`MAX_LIP_RESIDUAL_MM` from where MediaPipe sees them is a misfit, and pass 1 is run
again from the start, pulled by every scan's automatic landmarks with a weight that decays
to nothing over the pass; the second try is kept when it brings the worst scan's lips
closer. Every scan's distances to its automatic landmarks go into its metrics
(:func:`automatic_landmark_metrics`), and a scan still beyond the limit gets a warning
(:func:`automatic_landmark_warning`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from facefit.errors import FacefitError
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel
from facefit.video import VIDEO_EXTRA_HINT

if TYPE_CHECKING:
    from facefit.fitting.passes import PassFitter, ScanState
    from facefit.video.scan_landmarks import ScanLandmarks

log = logging.getLogger(__name__)

#: Largest median distance (mm) of a scan's automatic lip points from the fitted lips.
#: Measured after pass 1 on the bench scans: 1.2–5.0 mm where the mouth is right (the worst
#: scan of each exact-bench person 2.6–4.0), 12.4 and 15.2 mm on ICT person011_0's and _2's
#: open-mouth scans, whose lips ended on the chin, and 7.9 mm on person011_1's, whose mouth
#: was half wrong (44 % of its squared error; with the guided retry its RMS went 0.69 →
#: 0.56 mm, the limit was 8 until then).
MAX_LIP_RESIDUAL_MM = 6.0


class AutomaticLandmarkDetector:
    """:func:`facefit.video.scan_landmarks.detect_scan_landmarks` for one model, called as
    ``detector(scan, pose)`` (``ScanLandmarks`` or None).

    MediaPipe is an optional helper: one that cannot start (a broken install, no GL or
    protobuf it needs) costs the check, never the fit: the first failure is logged and
    turns the detector off. Make it with :func:`automatic_landmark_detector`.
    """

    def __init__(self, model: FaceModel) -> None:
        self.model = model
        self.failed = False

    def prepare(self) -> None:
        """Load MediaPipe in this process now (about 1.5 s: its import and its models),
        e.g. while worker processes do other work; never in a forked worker (see
        :mod:`facefit.video.scan_landmarks`)."""
        from facefit.video.scan_landmarks import load_landmarker

        self._guarded(load_landmarker)

    def __call__(self, scan: Scan, pose: Similarity) -> ScanLandmarks | None:
        from facefit.video.scan_landmarks import detect_scan_landmarks

        return self._guarded(detect_scan_landmarks, self.model, scan, pose)

    def _guarded(self, func, *args):
        if self.failed:
            return None
        try:
            return func(*args)
        except Exception as exc:   # any failure of the optional detector
            self.failed = True
            log.warning("automatic landmarks are off: MediaPipe failed (%s: %s)",
                        type(exc).__name__, exc)
            return None


def automatic_landmark_detector(model: FaceModel, wanted: bool
                                ) -> AutomaticLandmarkDetector | None:
    """The :class:`AutomaticLandmarkDetector` of ``model``, or ``None`` when not
    ``wanted``, when MediaPipe is not installed or when the model has no mapping of its
    points (both said in the log)."""
    if not wanted:
        return None
    from facefit.video.scan_landmarks import mediapipe_available, scan_correspondence

    if not mediapipe_available():
        log.info("scans without landmarks are fitted without automatic landmarks: they need "
                 "MediaPipe (%s)", VIDEO_EXTRA_HINT)
        return None
    try:
        scan_correspondence(model)
    except FacefitError as exc:
        log.info("no automatic landmarks: %s", exc)
        return None
    return AutomaticLandmarkDetector(model)


def automatic_landmark_metrics(model: FaceModel, instance: np.ndarray, pose: Similarity,
                               marks: ScanLandmarks) -> dict:
    """How far a fit lies from a scan's automatic landmarks.

    Parameters
    ----------
    model : FaceModel
        The model ``marks`` were mapped onto (its ``lips`` region names the lip points).
    instance : (N, 3)
        The fitted model, model frame (mm); a subdivided instance keeps the model's vertices
        first.
    pose : Similarity
        Model frame → scan frame.
    marks : ScanLandmarks

    Returns
    -------
    dict
        ``points`` (int), ``median_mm`` over all points and ``lips_median_mm`` over the lip
        points (``None`` without any).
    """
    fitted = np.einsum("lc,lcd->ld", marks.barycentric, instance[marks.triangles])
    distance = np.linalg.norm(pose.inverse().apply(marks.points) - fitted, axis=1)
    lips = np.isin(marks.triangles, model.regions.get("lips", [])).all(axis=1)
    return {"points": len(marks), "median_mm": round(float(np.median(distance)), 3),
            "lips_median_mm": round(float(np.median(distance[lips])), 3) if lips.any()
            else None}


def automatic_landmark_warning(where: str, metrics: dict) -> str | None:
    """A warning when :func:`automatic_landmark_metrics` says the lips are misfitted."""
    lips = metrics.get("lips_median_mm")
    if lips is None or lips <= MAX_LIP_RESIDUAL_MM:
        return None
    return (f"{where}: the fitted lips end {lips:.1f} mm (median) from where MediaPipe sees "
            f"them on the scan (expected under {MAX_LIP_RESIDUAL_MM:g} mm); the mouth may be "
            f"misfitted: give this scan landmarks")


def worst_lip_residual(model: FaceModel, identity: np.ndarray, states: list[ScanState]
                       ) -> tuple[float, str | None]:
    """The largest lip residual (mm) over the scans with automatic landmarks, and its scan."""
    worst, name = 0.0, None
    for state in states:
        if state.auto_landmarks is None:
            continue
        lips = automatic_landmark_metrics(model, model.instance(identity, state.expression),
                                          state.pose, state.auto_landmarks)["lips_median_mm"]
        if lips is not None and lips > worst:
            worst, name = lips, state.name
    return worst, name


def guided_retry(fitter: PassFitter, identity: np.ndarray, starts: list[Similarity], *,
                 iterations: int, landmark_schedule: Callable[[int], float],
                 weight: float) -> np.ndarray:
    """Pass 1 again, guided by the automatic landmarks, when a scan's lips are off.

    Parameters
    ----------
    fitter : PassFitter
        Has just run pass 1 to ``identity``; its states hold the result.
    identity : (n_id,)
    starts : list of Similarity
        The scans' poses before pass 1: the second try starts where the first did.
    iterations : int
        Of the second try.
    landmark_schedule : callable
        Weight of given landmarks per iteration, as in the first try.
    weight : float
        Weight of each automatic landmark pair at the first iteration; it decays linearly
        to 0 at the last.

    Returns
    -------
    (n_id,)
        The identity kept; the states hold the poses and expressions that go with it.
    """
    model, states = fitter.source, fitter.states
    worst, name = worst_lip_residual(model, identity, states)
    if worst <= MAX_LIP_RESIDUAL_MM:
        return identity
    log.info("%s: the fitted lips are %.1f mm from the scan's automatic landmarks; pass 1 "
             "again, guided by them", name, worst)
    first = [(s.pose, s.expression) for s in states]
    for state, pose in zip(states, starts, strict=True):
        state.pose, state.expression = pose, model.expression_vector()
    guided, _ = fitter.run(model.identity_vector(), None, iterations=iterations,
                           landmark_schedule=landmark_schedule, label="pass 1 (guided)",
                           auto_landmark_schedule=lambda it: weight * max(
                               0.0, 1.0 - it / max(iterations - 1, 1)))
    new_worst, _ = worst_lip_residual(model, guided, states)
    log.info("guided pass 1: worst lips %.1f mm from the automatic landmarks (were %.1f mm)",
             new_worst, worst)
    if new_worst < worst:
        return guided
    for state, (pose, expression) in zip(states, first, strict=True):
        state.pose, state.expression = pose, expression
    return identity
