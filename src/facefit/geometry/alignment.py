"""Rigid-plus-scale alignment of scans to a model frame: from landmarks, or automatically.

Conventions: every transform returned maps the SCAN frame into the MODEL frame (both in mm)
unless its name says otherwise. Scans and models are both in millimetres inside facefit, so the
scale between them is the size ratio of two heads (close to 1) and is bounded by default.

The two entry points are :func:`align_from_landmarks` and :func:`align_automatically`; the
parts they are made of live beside them: landmark files and iBUG row conventions in
:mod:`~facefit.geometry.landmarks`, ICP in :mod:`~facefit.geometry.icp`, the global
orientation search and the joint pose + shape refinement in
:mod:`~facefit.geometry.pose_search`. The landmark pose fit is here, not in ``landmarks``:
it is an alignment (weighted Umeyama with outlier rounds, optionally with shape modes), the
seed :func:`align_automatically` uses when landmarks are given, while ``landmarks`` stays
file reading and row bookkeeping that readers of landmark files (reports, tracking) import
without the alignment stack.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, field

import numpy as np

from facefit.errors import FacefitError, FileFormatError, FittingError, InvalidInputError
from facefit.geometry._arrays import as_points
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.icp import IcpResult, icp_similarity
from facefit.geometry.landmarks import IBUG_STABILITY_WEIGHTS, landmark_rows
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.pose_search import refine_with_shape, search_hypotheses
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity, umeyama

__all__ = [
    "AlignmentResult",
    "align_automatically",
    "align_from_landmarks",
]

log = logging.getLogger(__name__)


def align_from_landmarks(
    scan_landmarks: np.ndarray,
    model_vertices: np.ndarray,
    model_landmark_ids: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    with_scale: bool = True,
    outlier_factor: float = 3.0,
    iterations: int = 3,
    model_basis: np.ndarray | None = None,
    landmark_noise_mm: float = 2.0,
) -> Similarity:
    """Similarity mapping the scan frame onto the model frame from landmarks.

    A weighted Umeyama fit, repeated with landmarks whose residual exceeds
    ``outlier_factor`` times the median residual (mislabelled points, contour landmarks that
    slide) left out; NaN landmarks and undefined model ids (-1) are ignored.

    Parameters
    ----------
    scan_landmarks : (L, 3) float
        68 or 51 landmarks on the scan (scan frame, mm).
    model_vertices : (N, 3) float
        Model vertices (model frame, mm).
    model_landmark_ids : (68,) int
        Model vertex of each iBUG landmark, -1 where the model has none.
    weights : (68,) float, optional
        Per-iBUG-landmark weights; default ``IBUG_STABILITY_WEIGHTS`` (eyes and nose count
        most, jaw contour least), so expressions barely move the estimate.
    with_scale : bool
        Estimate scale (else rigid).
    outlier_factor : float
        Residual / median residual above which a landmark is dropped.
    iterations : int
        Re-weighting rounds.
    model_basis : (N, 3, K) float, optional
        Shape modes with standard-normal coefficients (mm per unit). When given, the model
        landmarks are those of the mean plus the modes fitted jointly (ridge prior), so the
        pose is that of the person's own instance, and the transform is rigid (both frames
        are in mm; size is in the modes).
    landmark_noise_mm : float
        Landmark placement noise weighing the data against the mode prior.

    Returns
    -------
    Similarity
        Scan → model.
    """
    lm = as_points(scan_landmarks, "scan_landmarks", rows="L")
    ids = np.asarray(model_landmark_ids, dtype=np.int64).reshape(-1)
    if ids.shape != (68,):
        raise InvalidInputError(f"model_landmark_ids must have 68 entries, got {ids.shape}")
    mv = np.asarray(model_vertices, dtype=np.float64)
    if ids.max() >= len(mv):
        raise InvalidInputError("model_landmark_ids index past the model's vertices")
    rows = landmark_rows(len(lm))
    vid = ids[rows]
    valid = (vid >= 0) & np.all(np.isfinite(lm), axis=1)
    if valid.sum() < 4:
        raise FittingError(f"only {int(valid.sum())} usable landmarks; need at least 4")
    base = IBUG_STABILITY_WEIGHTS if weights is None else np.asarray(weights, np.float64)
    if base.shape != (68,) or np.any(base < 0):
        raise InvalidInputError("weights must be (68,) and non-negative")
    src, dst, base = lm[valid], mv[vid[valid]], base[rows][valid]
    keep = base > 0
    if model_basis is not None:
        basis = np.asarray(model_basis, dtype=np.float64)
        if basis.ndim != 3 or basis.shape[:2] != (len(mv), 3):
            raise InvalidInputError(f"model_basis must be ({len(mv)}, 3, K), got {basis.shape}")
        return _landmarks_with_shape(
            src, dst, basis[vid[valid]], base * keep, noise_mm=landmark_noise_mm
        )
    transform = umeyama(src, dst, base * keep, with_scale=with_scale)
    for _ in range(iterations):
        res = np.linalg.norm(transform.apply(src) - dst, axis=1)
        med = float(np.median(res[base > 0]))
        new = (res <= outlier_factor * max(med, 1e-9)) & (base > 0)
        if new.sum() < 4 or np.array_equal(new, keep):
            break
        keep = new
        transform = umeyama(src, dst, base * keep, with_scale=with_scale)
    return transform


def _landmarks_with_shape(
    src: np.ndarray,
    dst: np.ndarray,
    basis: np.ndarray,
    weights: np.ndarray,
    *,
    noise_mm: float,
    iterations: int = 20,
) -> Similarity:
    """Rigid scan → model transform with the model landmarks reshaped by ridge-fitted modes.

    Alternates a weighted rigid Umeyama fit onto ``dst + B c`` and the linear solve of
    ``min Σ w ‖T(src) − (dst + B c)‖² / noise² + ‖c‖²``; both steps lower the same energy.
    """
    k = basis.shape[2]
    a = basis.reshape(-1, k)  # (3L, K)
    wr = np.repeat(weights / weights.max(), 3) / noise_mm**2
    lhs = a.T @ (a * wr[:, None]) + np.eye(k)
    coeff = np.zeros(k)
    transform = umeyama(src, dst, weights, with_scale=False)
    for _ in range(iterations):
        target = dst + basis @ coeff
        transform = umeyama(src, target, weights, with_scale=False)
        rhs = a.T @ (wr * (transform.apply(src) - dst).reshape(-1))
        new = np.linalg.solve(lhs, rhs)
        if np.max(np.abs(new - coeff)) < 1e-6:
            break
        coeff = new
    return transform


@dataclass
class AlignmentResult:
    """Outcome of :func:`align_automatically`.

    Attributes
    ----------
    transform : Similarity
        Scan → model frame.
    score : float
        Robust error of the best hypothesis: mean truncated squared distance (mm²) of the
        model sample points to the scan, truncated at ``truncation_mm``; lower is better.
    hypotheses_tried : int
        Poses scored by the global search (1 when seeded by landmarks).
    rms : float
        RMS (mm) of the final ICP inliers.
    inlier_fraction : float
        Fraction of model sample points matched in the final ICP.
    candidate_scores : (H,) float64
        Score of every hypothesis after the coarse refinement.
    refined : list of (float, Similarity)
        The ``keep_best`` finely refined hypotheses as ``(score, scan → model)``, best
        first, then the other coarsely refined ones: a caller with a better judge (a full
        fit) can try each.
    shape_coefficients : (K,) float64 or None
        Mode coefficients fitted alongside the pose when ``model_basis`` was given.
    """

    transform: Similarity
    score: float
    hypotheses_tried: int
    rms: float
    inlier_fraction: float
    candidate_scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    refined: list[tuple[float, Similarity]] = field(default_factory=list)
    shape_coefficients: np.ndarray | None = None


def _naming_the_scan(func):
    """Prefix an error of ``func(scan, ...)`` that names no file with the scan's path, so
    that "ICP: only 0 usable correspondences" says which scan it is about."""

    @functools.wraps(func)
    def wrapper(scan, *args, **kwargs):
        try:
            return func(scan, *args, **kwargs)
        except FileFormatError:
            raise
        except FacefitError as exc:
            path = getattr(scan, "path", None)
            if path is None or str(path) in str(exc):
                raise
            raise FittingError(f"{path}: automatic alignment failed: {exc} (is it a scan of "
                               "a face? landmarks help)") from exc

    return wrapper


@_naming_the_scan
def align_automatically(
    scan: Scan,
    model_vertices: np.ndarray,
    model_faces: np.ndarray,
    *,
    model_weights: np.ndarray | None = None,
    model_landmark_ids: np.ndarray | None = None,
    scan_landmarks: np.ndarray | None = None,
    index: ClosestPoints | None = None,
    scale_bounds: tuple[float, float] = (0.7, 1.45),
    n_coarse: int = 400,
    n_fine: int = 2000,
    n_search: int = 80,
    n_hypotheses: int = 8,
    keep_best: int = 2,
    coarse_trim: float = 0.7,
    fine_trim: float = 0.6,
    model_basis: np.ndarray | None = None,
    shape_rounds: int = 4,
    shape_noise_mm: float = 1.0,
    truncation_mm: float = 5.0,
    seed: int = 0,
) -> AlignmentResult:
    """Find the similarity from a scan to the model frame without landmarks.

    1. Global search (no assumption on orientation): 720 rotations covering SO(3) (60 forward
       directions × 12 rolls); for each, the model region is placed against the front-most
       slab of the scan along its forward direction and a grid of translations around that
       is scored by the truncated distance of ~80 model points to a voxel distance field of
       the scan, all vectorised (~54k poses). The best ``n_hypotheses`` distinct ones go on.
    2. Each is refined by a short trimmed rigid point-to-plane ICP (``n_coarse`` points) and
       ranked by a truncated robust error.
    3. The best ``keep_best`` are refined by trimmed point-to-plane ICP with scale
       (``n_fine`` points) and, when ``model_basis`` is given, by a joint Gauss-Newton fit of
       the rigid pose and the shape modes; the lowest robust error wins.

    Both ICPs match each model point through its nearest scan vertex and that vertex's
    tangent plane (:meth:`ClosestPoints.nearest_plane_query`, a KD-tree query) rather than
    the exact closest surface point: the pose they give is a start that the exact fits
    after the alignment refine, and exact queries far from the surface cost 10–100 times
    as much. The scores that rank the hypotheses use exact distances.

    Model points are matched to the scan (not the reverse), so scan clutter (hair,
    shoulders, clothing) does not pull; matches on scan borders/holes and with incompatible
    normals are dropped and the worst ones trimmed, so holes, missing parts and expressions
    have little influence.

    Without ``model_basis`` the pose is that of the mean face, which for a real person is a
    few mm (a few degrees of pitch) away from the pose of their own model instance; pass a
    few identity modes for a pose within ~1-2 mm of it.

    Parameters
    ----------
    scan : Scan
        The scan (mm).
    model_vertices : (N, 3) float
        Model mesh in its frame (mm).
    model_faces : (F, 3) int
        Model triangles (for normals).
    model_weights : (N,) float, optional
        Which model vertices to use (e.g. the face region), non-negative; default all.
    model_landmark_ids, scan_landmarks : optional
        When both are given the landmark alignment replaces the orientation search and is
        then refined by ICP.
    index : ClosestPoints, optional
        A prebuilt index of ``scan`` (saves building one).
    scale_bounds : (float, float)
        Allowed model → scan scale (two heads in mm differ by well under ±40 %).
    n_coarse, n_fine : int
        Model points used for the hypothesis search and for the final refinement.
    n_search : int
        Model points scored in the global search.
    n_hypotheses : int
        Distinct poses from the global search refined by the coarse (rigid) ICP.
    keep_best : int
        Hypotheses refined finely (with scale).
    coarse_trim : float
        Fraction of matches kept in the coarse (rigid) ICP of each hypothesis.
    fine_trim : float
        Fraction of matches kept in the fine ICP. The model is a mean face, not the person,
        and the scan may show an expression: keeping only the best-fitting 60 % lets the
        rigid parts (forehead, nose, eye sockets) decide the pose.
    model_basis : (N, 3, K) float, optional
        A few shape (identity) modes of the model, scaled so their coefficients are standard
        normal (mm per unit coefficient). When given, the pose is refined jointly with these
        modes, which removes most of the pose bias from the person not looking like the mean.
    shape_rounds : int
        Joint pose + mode Gauss-Newton iterations, in tens.
    shape_noise_mm : float
        Assumed residual noise (mm) weighing the data against the mode prior.
    truncation_mm : float
        Distance beyond which a point counts as an outlier in the score.
    seed : int
        Seed of the model point subsampling (the result is deterministic).

    Returns
    -------
    AlignmentResult
    """
    mv = as_points(model_vertices, "model_vertices")
    mf = np.asarray(model_faces, dtype=np.int64)
    w = np.ones(len(mv)) if model_weights is None else np.asarray(model_weights, np.float64)
    if w.shape != (len(mv),) or np.any(w < 0) or not np.any(w > 0):
        raise InvalidInputError("model_weights must be (N,), non-negative, not all zero")
    basis = None
    if model_basis is not None:
        basis = np.asarray(model_basis, dtype=np.float64)
        if basis.ndim != 3 or basis.shape[:2] != (len(mv), 3):
            raise InvalidInputError(f"model_basis must be ({len(mv)}, 3, K), got {basis.shape}")
    tree = index if index is not None else ClosestPoints.from_scan(scan)
    m_normals = vertex_normals(mv, mf)
    rng = np.random.default_rng(seed)
    candidates = np.flatnonzero(w > 0)
    fine_ids = rng.choice(candidates, size=min(n_fine, len(candidates)), replace=False)
    coarse_ids = fine_ids[: min(n_coarse, len(fine_ids))]

    m_w = w[candidates]

    if model_landmark_ids is not None and scan_landmarks is not None:
        from_landmarks = align_from_landmarks(
            scan_landmarks, mv, model_landmark_ids, model_basis=basis
        )
        inits = [from_landmarks.inverse()]
        n_tried = 1
    else:
        inits, n_tried = search_hypotheses(
            mv[fine_ids[:n_search]], m_normals[candidates], m_w, scan, keep=n_hypotheses,
        )
    def score_of(transform: Similarity, points: np.ndarray, weights: np.ndarray) -> float:
        _, _, on_boundary, distance = tree.surface_query(transform.apply(points))
        d = distance / transform.scale
        d = np.where(on_boundary, truncation_mm, np.minimum(d, truncation_mm))
        return float(np.average(d**2, weights=weights))

    coarse: list[tuple[float, Similarity]] = []
    for init in inits:
        try:
            r = icp_similarity(
                mv[coarse_ids], tree, init, source_normals=m_normals[coarse_ids],
                weights=w[coarse_ids], iterations=12, trim=coarse_trim, max_angle_deg=90,
                point_to_plane=True, with_scale=False, tolerance=1e-3, approximate=True,
            )
        except FittingError:
            continue
        coarse.append((score_of(r.transform, mv[coarse_ids], w[coarse_ids]), r.transform))
    if not coarse:
        raise FittingError("automatic alignment: no hypothesis found correspondences")
    order = np.argsort([c[0] for c in coarse])
    best: tuple[float, IcpResult, np.ndarray | None] | None = None
    refined: list[tuple[float, Similarity]] = []
    for k in order[:keep_best]:
        coefficients = None
        r = icp_similarity(
            mv[fine_ids], tree, coarse[k][1], source_normals=m_normals[fine_ids],
            weights=w[fine_ids], iterations=20, trim=fine_trim, max_angle_deg=60,
            point_to_plane=True, scale_bounds=scale_bounds, tolerance=1e-4, approximate=True,
        )
        if basis is None:
            sc = score_of(r.transform, mv[fine_ids], w[fine_ids])
        else:
            r, coefficients = refine_with_shape(
                mv[fine_ids], basis[fine_ids], tree, r, weights=w[fine_ids],
                normals=m_normals[fine_ids], trim=fine_trim, rounds=shape_rounds,
                noise_mm=shape_noise_mm,
            )
            shaped = mv[fine_ids] + basis[fine_ids] @ coefficients
            sc = score_of(r.transform, shaped, w[fine_ids])
        refined.append((sc, r.transform.inverse()))
        if best is None or sc < best[0]:
            best = (sc, r, coefficients)
    assert best is not None  # keep_best >= 1 and coarse is non-empty
    score, r, coefficients = best
    log.info(
        "automatic alignment: %d hypotheses, best score %.2f mm², rms %.2f mm, scale %.3f",
        n_tried, score, r.rms, r.transform.scale,
    )
    return AlignmentResult(
        transform=r.transform.inverse(),
        score=score,
        hypotheses_tried=n_tried,
        rms=r.rms,
        inlier_fraction=r.inlier_fraction,
        candidate_scores=np.array([c[0] for c in coarse]),
        refined=sorted(refined, key=lambda c: c[0])
        + [(c[0], c[1].inverse()) for c in sorted(coarse, key=lambda c: c[0])[keep_best:]],
        shape_coefficients=coefficients,
    )
