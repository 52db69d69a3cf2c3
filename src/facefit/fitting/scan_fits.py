"""One scan's fits in a personalisation, and how they are scored against the scan."""

from __future__ import annotations

import dataclasses

import numpy as np

from facefit.fitting.checks import fit_warnings
from facefit.fitting.inputs import in_scan_units
from facefit.fitting.metrics import distance_summary, landmark_residuals
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity

__all__ = ["ScanFit", "score_fit"]


@dataclasses.dataclass
class ScanFit:
    """The fits of one scan.

    Attributes
    ----------
    name : str
        Scan name (file stem).
    scan : Scan
        The scan (vertices in mm, in its own frame).
    pose : Similarity
        Maps the model frame into the scan frame (mm).
    expression : (n_ex,)
        ``ψ_k`` of pass 2.
    generic_vertices : (N, 3)
        Pass-1 fit ``M(θ₁, ψ_k¹)``, model frame, on the input model's mesh.
    personalized_vertices : (N', 3)
        Pass-2 fit ``M(θ, ψ_k) + U*``, model frame, on the (possibly subdivided) mesh.
    generic_errors, personalized_errors : (N,), (N',)
        Per fit vertex, the distance to the scan (mm); NaN where masked or off the scan.
    metrics : dict
        ``{"generic": {...}, "personalized": {...}}``, each with ``"fit_to_scan"`` (over the
        model vertices both fits put on the scan, so the passes compare like for like) and
        ``"scan_to_fit"`` distance statistics (mm); ``"coverage"``: fraction of the model's
        unmasked face on the scan; ``"landmarks"`` (when given): residuals (mm) between the
        given landmarks and the fitted model's own.
    landmarks : (68, 3), optional
        The given landmarks in the scan frame (mm), iBUG order, NaN where undefined.
    warnings : list of str
        Why this fit looks implausible, if it does.
    """

    name: str
    scan: Scan
    pose: Similarity
    expression: np.ndarray
    generic_pose: Similarity
    generic_expression: np.ndarray
    generic_vertices: np.ndarray
    personalized_vertices: np.ndarray
    generic_errors: np.ndarray | None = None
    personalized_errors: np.ndarray | None = None
    metrics: dict = dataclasses.field(default_factory=dict)
    landmarks: np.ndarray | None = None
    warnings: list[str] = dataclasses.field(default_factory=list)

    def to_scan_units(self, vertices: np.ndarray, pose: Similarity | None = None) -> np.ndarray:
        """Model-frame vertices ``(N, 3)`` in this scan's own frame and file units."""
        return in_scan_units(self.scan, pose or self.pose, vertices)


def score_fit(fit: ScanFit, generic_errors: np.ndarray, personalized_errors: np.ndarray,
              generic_scan_to_fit: dict, personalized_scan_to_fit: dict, *, n_model: int,
              face: np.ndarray, landmark_ids: np.ndarray | None) -> None:
    """Fill ``fit``'s errors, :attr:`ScanFit.metrics` and :attr:`ScanFit.warnings`.

    Parameters
    ----------
    fit : ScanFit
        With its vertices and given landmarks.
    generic_errors, personalized_errors : (N,), (N',) float
        Per fit vertex, the distance to the scan (mm), NaN where masked or off the scan;
        the personalised mesh keeps the model's ``n_model`` vertices first.
    generic_scan_to_fit, personalized_scan_to_fit : dict
        :func:`facefit.fitting.metrics.distance_summary` of the scan → fit distances.
    n_model : int
        Vertices of the input model (the like-for-like set is among those).
    face : (n_model,) bool
        The model's unmasked face, over which coverage is measured.
    landmark_ids : (68,) int or None
        The model's iBUG-68 vertices (−1 where undefined), for the landmark residuals.
    """
    fit.generic_errors, fit.personalized_errors = generic_errors, personalized_errors
    # like for like: the model's own vertices that both fits put on the scan
    common = np.isfinite(generic_errors) & np.isfinite(personalized_errors[:n_model])
    fit.metrics["generic"] = {"fit_to_scan": distance_summary(generic_errors[:n_model][common]),
                              "scan_to_fit": generic_scan_to_fit}
    fit.metrics["personalized"] = {
        "fit_to_scan": distance_summary(personalized_errors[:n_model][common]),
        "scan_to_fit": personalized_scan_to_fit}
    coverage = float(np.mean(np.isfinite(personalized_errors[:n_model])[face]))
    fit.metrics["coverage"] = coverage
    landmark_median = None
    if fit.landmarks is not None and landmark_ids is not None:
        fitted = fit.pose.apply(fit.personalized_vertices[np.maximum(landmark_ids, 0)])
        fitted[landmark_ids < 0] = np.nan
        fit.metrics["landmarks"] = landmark_residuals(fit.landmarks, fitted)
        landmark_median = fit.metrics["landmarks"]["median"]
    fit.warnings = fit_warnings(str(fit.scan.path or fit.name),
                                fit.metrics["personalized"]["fit_to_scan"]["median"],
                                coverage, landmark_median)
