"""Plausibility checks: is the input a face in the given units, is the fit believable.

Two kinds, by what they mean for the user:

- **errors** (:class:`facefit.errors.FittingError`, naming the file): the input cannot be a
  face of the model's kind in the given units: a scan far too small or large for a head, a
  shape the model can only lie on by ceasing to be a face (a sphere, a box, a plane),
  landmarks that are not on their scan. Nothing is written.
- **warnings** (strings naming the file, logged and listed in ``report.json``; the CLI's
  ``--strict`` turns them into an error): the fit ran but looks wrong, e.g. a scan fits far
  worse than a face of the person should, or the landmarks end far from the fitted model's.

The thresholds were measured on the shared benches and the example scans (see each).
"""

from __future__ import annotations

import logging

import numpy as np

from facefit.errors import FittingError
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import umeyama
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

#: Largest ratio between a scan's extent (mm) and the model's head, either way: head scans
#: with shoulders, or only the front of the face, stay well inside; a wrong unit (×10,
#: ×1000) does not.
MAX_SIZE_RATIO = 4.0

#: Landmarks farther than this (median, mm) from their scan's surface are not that scan's.
MAX_LANDMARK_OFF_SCAN_MM = 10.0

#: Fewest model face vertices (as a fraction of the unmasked ones) that must find the scan
#: at the end of pass 1, and the largest median distance (mm) of those that do. Bench and
#: example faces end pass 1 at 80–90 % and 0.1–0.4 mm, what one camera 50° to the side
#: sees of them at 48–57 % and 0.1–0.2 mm, a 300 mm slab at 26 % and 2.4 mm.
MIN_OVERLAP = 0.4
MAX_PASS1_MEDIAN_MM = 2.0

#: A face fitted to a face stays within this RMS distance (mm) of the model's mean face,
#: over the face region, after the best similarity: measured 2.7–5.5 mm on the bench people
#: (ICT-FaceKit and default-model identities) and the example scans; the model bent onto a
#: 100 mm sphere 19 mm, onto a 180 mm box 17 mm.
MAX_FACE_DEVIATION_MM = 12.0

#: Warnings: a scan of the person fits at 0.05–0.4 mm (median, fit to scan) after pass 2;
#: landmarks end 1–3 mm (median) from the fitted model's own.
WARN_MEDIAN_MM = 0.8
WARN_COVERAGE = 0.6
WARN_LANDMARK_MM = 5.0


def check_scan_size(scan: Scan, model: FaceModel, where: str) -> None:
    """Raise when a scan is implausibly small or large for a head in its units."""
    size = float(np.linalg.norm(np.ptp(scan.vertices, axis=0)))
    model_size = float(np.linalg.norm(np.ptp(model.mean, axis=0)))
    if not 1 / MAX_SIZE_RATIO < size / model_size < MAX_SIZE_RATIO:
        raise FittingError(
            f"{where}: the scan is {size:.3g} mm across in units '{scan.units}' "
            f"({size / scan.to_mm:.3g} file units), {size / model_size:.2g} times the "
            f"model's head ({model_size:.0f} mm); it is not a head scan in these units — "
            f"check --units")


def check_landmarks_on_scan(landmarks: np.ndarray, index: ClosestPoints, where: str) -> None:
    """Raise when landmarks ``(L, 3)`` (scan frame, mm) are not on their scan."""
    finite = np.all(np.isfinite(landmarks), axis=1)
    if not finite.any():
        return
    _, _, _, distance = index.surface_query(landmarks[finite])
    median = float(np.median(distance))
    if median > MAX_LANDMARK_OFF_SCAN_MM:
        raise FittingError(
            f"{where}: the landmarks lie {median:.3g} mm (median) from the scan's surface; "
            f"they do not belong to this scan, or are in other units than the scan")


def check_face_overlap(where: str, units: str, covered: float, median: float) -> None:
    """Raise when, after pass 1, a scan covers too little of the model's face (fraction
    ``covered``) or lies too far from it (``median`` mm)."""
    if covered < MIN_OVERLAP or median > MAX_PASS1_MEDIAN_MM:
        raise FittingError(
            f"{where}: after fitting, {covered:.0%} of the model's face lies on the scan "
            f"at a median distance of {median:.2f} mm (need ≥ {MIN_OVERLAP:.0%} and ≤ "
            f"{MAX_PASS1_MEDIAN_MM} mm); it does not look like a face scan in the given "
            f"units ({units}) — check the file, --units and landmarks")


def check_face_shape(model: FaceModel, identity: np.ndarray, where: str) -> None:
    """Raise when the fitted identity ``(n_id,)`` bends the face far from any face.

    The model's neutral face with the fitted identity is compared with its mean face over
    the ``face`` region after the best similarity (so size and pose do not count).
    """
    face = model.regions.get("face")
    ids = np.arange(model.n_vertices) if face is None or not len(face) else face
    fitted = model.instance(identity)[ids]
    mean = model.mean[ids]
    aligned = umeyama(fitted, mean).apply(fitted)
    deviation = float(np.sqrt(np.mean(np.sum((aligned - mean) ** 2, axis=1))))
    log.debug("fitted face: %.2f mm RMS from the mean face", deviation)
    if deviation > MAX_FACE_DEVIATION_MM:
        raise FittingError(
            f"{where}: the model can only follow these scans by bending its face "
            f"{deviation:.1f} mm (RMS) away from its mean face, where faces stay within "
            f"{MAX_FACE_DEVIATION_MM:g} mm; they do not look like faces")


def fit_warnings(where: str, median: float, coverage: float,
                 landmark_median: float | None) -> list[str]:
    """Why a finished fit looks implausible (empty when it does not)."""
    out = []
    if median > WARN_MEDIAN_MM or coverage < WARN_COVERAGE:
        out.append(f"{where}: implausible fit: median distance {median:.2f} mm on "
                   f"{coverage:.0%} of the face (a face of the person fits under "
                   f"{WARN_MEDIAN_MM} mm on ≥ {WARN_COVERAGE:.0%}); it may be misaligned")
    if landmark_median is not None and landmark_median > WARN_LANDMARK_MM:
        out.append(f"{where}: the given landmarks end {landmark_median:.1f} mm (median) from "
                   f"the fitted model's (expected under {WARN_LANDMARK_MM:g} mm); check "
                   f"that they belong to this scan")
    return out
