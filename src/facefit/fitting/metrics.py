"""Distances between a fitted mesh and a scan, in millimetres."""

from __future__ import annotations

import numpy as np

from facefit.geometry.closest import ClosestPoints
from facefit.geometry.scan import Scan


def distance_summary(distances: np.ndarray) -> dict[str, float]:
    """RMS, median, 95th percentile and count of a distance sample ``(M,)`` (mm)."""
    d = np.asarray(distances, dtype=np.float64)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return {"rms": float("nan"), "median": float("nan"), "p95": float("nan"), "count": 0}
    return {"rms": float(np.sqrt(np.mean(d**2))), "median": float(np.median(d)),
            "p95": float(np.percentile(d, 95)), "count": int(d.size)}


def points_to_surface(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Distance ``(M,)`` from each point ``(M, 3)`` to the triangle mesh ``(vertices, faces)``."""
    return ClosestPoints(vertices, faces).locate(points)[4]


def fit_to_scan_distances(scan_index: ClosestPoints, fit_vertices: np.ndarray,
                          fit_mask: np.ndarray) -> np.ndarray:
    """Distance ``(N,)`` (mm) from each fit vertex to the scan; NaN where not comparable.

    A vertex is not comparable when it is masked (``fit_mask`` False) or when its closest
    scan point lies on a scan border or hole (the scan has no data there).

    Parameters
    ----------
    scan_index : ClosestPoints
        The scan's index (scan frame, mm).
    fit_vertices : (N, 3)
        The fitted mesh in the scan frame (mm).
    fit_mask : (N,) bool
    """
    out = np.full(len(fit_vertices), np.nan)
    ids = np.flatnonzero(fit_mask)
    if scan_index.is_point_cloud:
        result = scan_index.query(fit_vertices[ids])
        on_boundary, distance = result.on_boundary, result.distance
    else:   # the surface alone: no nearest-vertex search
        _, _, _, on_boundary, distance = scan_index.locate(fit_vertices[ids])
    out[ids] = np.where(on_boundary, np.nan, distance)
    return out


def surface_distance_stats(scan: Scan, fit_vertices: np.ndarray, fit_faces: np.ndarray,
                           fit_mask: np.ndarray, *, scan_index: ClosestPoints | None = None
                           ) -> dict[str, dict[str, float]]:
    """Both directed distances between a fit and its scan, in the scan frame (mm).

    Parameters
    ----------
    scan : Scan
        The scan (mm).
    fit_vertices : (N, 3)
        The fitted mesh in the scan frame (mm).
    fit_faces : (F, 3)
    fit_mask : (N,) bool
        Fit vertices that can be compared (not in masked regions).
    scan_index : ClosestPoints, optional
        The scan's index, when the caller has one already.

    Returns
    -------
    dict
        ``"scan_to_fit"``: from scan vertices whose closest fit point is not on the fit's
        border (scan parts the model does not cover, hair or shoulders, are left out);
        ``"fit_to_scan"``: see :func:`fit_to_scan_distances`.
    """
    scan_index = scan_index or ClosestPoints.from_scan(scan)
    return {"scan_to_fit": distance_summary(scan_to_fit_distances(scan, fit_vertices, fit_faces)),
            "fit_to_scan": distance_summary(fit_to_scan_distances(scan_index, fit_vertices,
                                                                  fit_mask))}


#: Scan vertices measured by :func:`scan_to_fit_distances` at most: a fixed random sample
#: of this size pins RMS, median and p95 to well under 1 % of their value.
MAX_SCAN_SAMPLES = 25_000


def scan_to_fit_distances(scan: Scan, fit_vertices: np.ndarray, fit_faces: np.ndarray
                          ) -> np.ndarray:
    """Distances ``(M,)`` (mm) from scan vertices to the fit, where the fit covers them.

    Scan vertices whose closest fit point lies on the fit's border (hair, shoulders, parts
    the model does not cover) are left out. Scans with more than
    :data:`MAX_SCAN_SAMPLES` vertices are measured on a fixed random sample of them.
    """
    points = scan.vertices
    if len(points) > MAX_SCAN_SAMPLES:
        rng = np.random.default_rng(0)
        points = points[np.sort(rng.choice(len(points), MAX_SCAN_SAMPLES, replace=False))]
    _, _, _, on_border, distance = ClosestPoints(fit_vertices, fit_faces).locate(points)
    return distance[~on_border]


def landmark_residuals(given: np.ndarray, fitted: np.ndarray) -> dict:
    """Distances (mm) between given landmarks and a fit's own, both ``(68, 3)`` in iBUG
    order and one frame, NaN where undefined.

    Returns
    -------
    dict
        ``median`` and ``max`` over the defined rows, ``inner51_median`` over the rows past
        the 17 jaw-contour points (``None`` without any), ``per_landmark``: 68 distances
        (``None`` where undefined), rounded to µm.
    """
    residual = np.linalg.norm(fitted - given, axis=1)
    defined = np.isfinite(residual)
    inner = defined & (np.arange(len(residual)) >= 17)
    return {"median": float(np.median(residual[defined])),
            "inner51_median": float(np.median(residual[inner])) if inner.any() else None,
            "max": float(np.max(residual[defined])),
            "per_landmark": [None if not np.isfinite(r) else round(float(r), 3)
                             for r in residual]}
