"""Robust ICP estimating a similarity between a point set and a surface.

Matches are the closest surface points of a :class:`facefit.geometry.closest.ClosestPoints`
index; border matches, matches with incompatible normals and far matches are rejected and
the worst trimmed, and each update is a linearised point-to-plane step (or Umeyama's
point-to-point solution). Transforms map the SOURCE frame into the TARGET frame (both mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facefit.errors import FittingError, InvalidInputError
from facefit.geometry._arrays import as_points
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.transforms import Similarity, point_to_plane_step, umeyama

__all__ = ["IcpResult", "icp_similarity"]


@dataclass
class IcpResult:
    """Outcome of :func:`icp_similarity`.

    Attributes
    ----------
    transform : Similarity
        Source → target frame.
    rms : float
        RMS distance (target units, mm) of the final inlier correspondences.
    inlier_fraction : float
        Fraction of source points kept as correspondences in the last iteration.
    iterations : int
        Iterations run.
    """

    transform: Similarity
    rms: float
    inlier_fraction: float
    iterations: int


def icp_similarity(
    source_points: np.ndarray,
    target: ClosestPoints,
    init: Similarity,
    *,
    source_normals: np.ndarray | None = None,
    weights: np.ndarray | None = None,
    iterations: int = 30,
    trim: float = 0.8,
    max_angle_deg: float = 60.0,
    reject_boundary: bool = True,
    point_to_plane: bool = True,
    with_scale: bool = True,
    scale_bounds: tuple[float, float] | None = None,
    max_distance: float | None = None,
    tolerance: float = 1e-5,
    approximate: bool = False,
) -> IcpResult:
    """Robust ICP estimating a similarity (rotation, translation and scale).

    Each iteration matches the transformed source points to their closest target surface
    points, rejects matches on the target's border, matches whose normals disagree by more than
    ``max_angle_deg`` and matches farther than ``max_distance``, keeps the ``trim`` fraction of
    the closest remaining ones, and solves for the update: point-to-plane (linearised, with a
    small point-to-point term that keeps scale and sliding well posed) or point-to-point
    (Umeyama).

    Parameters
    ----------
    source_points : (P, 3) float
        Points to move (source frame).
    target : ClosestPoints
        Index of the fixed surface (target frame).
    init : Similarity
        Initial source → target transform.
    source_normals : (P, 3) float, optional
        Unit normals of the source points (source frame) for the compatibility test.
    weights : (P,) float, optional
        Non-negative per-point weights (e.g. a face-region mask).
    iterations : int
        Maximum iterations.
    trim : float
        Fraction in (0, 1] of the valid matches kept (the closest ones).
    max_angle_deg : float
        Largest angle between matched normals.
    reject_boundary : bool
        Drop matches whose closest point is on a border/hole of the target.
    point_to_plane : bool
        Point-to-plane update (faster convergence on smooth surfaces) instead of
        point-to-point.
    with_scale : bool
        Estimate the scale; otherwise it stays at ``init.scale``.
    scale_bounds : (float, float), optional
        Clamp the total scale to this range.
    max_distance : float, optional
        Matches farther than this (target units) are rejected.
    tolerance : float
        Stop when the update moves the points by less than this fraction of their spread.
    approximate : bool
        Match through each point's nearest target vertex and its tangent plane
        (:meth:`ClosestPoints.nearest_plane_query`) instead of the exact closest surface
        point: for refinements that an exact fit follows. The reported ``rms`` is then of
        the distances to those vertices.

    Returns
    -------
    IcpResult
    """
    src = as_points(source_points, "source_points", rows="P", min_rows=3)
    if not 0 < trim <= 1:
        raise InvalidInputError(f"trim must be in (0, 1], got {trim}")
    w_all = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w_all.shape != (len(src),) or np.any(w_all < 0):
        raise InvalidInputError("weights must be (P,) and non-negative")
    use = w_all > 0
    src, w_all = src[use], w_all[use]
    nrm = None
    if source_normals is not None:
        nrm = np.asarray(source_normals, dtype=np.float64)
        if nrm.shape != (len(use), 3):
            raise InvalidInputError("source_normals must match source_points")
        nrm = nrm[use]
    cos_max = np.cos(np.deg2rad(max_angle_deg))
    spread = float(np.sqrt(np.mean(np.sum((src - src.mean(0)) ** 2, axis=1)))) or 1.0
    transform = init
    query = target.nearest_plane_query if approximate else target.surface_query
    rms, inlier_fraction, it = np.inf, 0.0, 0
    for it in range(1, iterations + 1):  # noqa: B007 - `it` is reported
        y = transform.apply(src)
        surface, normal, on_boundary, distance = query(y)
        valid = np.ones(len(y), dtype=bool)
        if reject_boundary:
            valid &= ~on_boundary
        if nrm is not None:
            valid &= np.einsum("ij,ij->i", transform.apply_vectors(nrm), normal) >= cos_max
        if max_distance is not None:
            valid &= distance <= max_distance
        if valid.sum() < 6:
            raise FittingError(
                f"ICP: only {int(valid.sum())} usable correspondences (of {len(y)})"
            )
        cut = np.quantile(distance[valid], trim) if trim < 1 else np.inf
        inl = valid & (distance <= cut)
        inlier_fraction = float(inl.mean())
        rms = float(np.sqrt(np.average(distance[inl] ** 2, weights=w_all[inl])))
        if point_to_plane and not target.is_point_cloud:
            delta = point_to_plane_step(
                y[inl], surface[inl], normal[inl], w_all[inl], with_scale=with_scale
            )
        else:
            delta = umeyama(y[inl], surface[inl], w_all[inl], with_scale=with_scale)
        new = delta.compose(transform)
        if scale_bounds is not None:
            s = float(np.clip(new.scale, *scale_bounds))
            if s != new.scale:
                # Keep the inlier centroid fixed while clamping.
                c = new.apply(src[inl]).mean(0)
                shrink = Similarity(s / new.scale, np.eye(3), c - (s / new.scale) * c)
                new = shrink.compose(new)
        move = np.sqrt(np.mean(np.sum((new.apply(src) - y) ** 2, axis=1)))
        transform = new
        if move < tolerance * spread * transform.scale:
            break
    return IcpResult(transform, rms, inlier_fraction, it)
