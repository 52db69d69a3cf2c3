"""Rigid-plus-scale alignment of scans to a model frame: landmarks, robust ICP, automatic.

Conventions: every transform returned maps the SCAN frame into the MODEL frame (both in mm)
unless its name says otherwise. Scans and models are both in millimetres inside facefit, so the
scale between them is the size ratio of two heads (close to 1) and is bounded by default.
"""

from __future__ import annotations

import functools
import logging
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from facefit.errors import FacefitError, FileFormatError, FittingError, InvalidInputError
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.scan import Scan, vertex_normals
from facefit.geometry.transforms import Similarity, umeyama

__all__ = [
    "AlignmentResult",
    "IcpResult",
    "align_automatically",
    "align_from_landmarks",
    "icp_similarity",
    "landmark_rows",
    "read_landmarks",
]

log = logging.getLogger(__name__)

#: Rows of the 68 iBUG landmarks that make up the "inner 51" set (iBUG 18-68, 1-based), the
#: one FLAME-based tools use: eyebrows, nose, eyes and mouth without the jaw contour.
INNER51_ROWS = np.arange(17, 68)


def _ibug_stability_weights() -> np.ndarray:
    """(68,) default landmark weights: how little each iBUG point moves with expression.

    Eye corners and the nose (rows 27-47) are nearly rigid; brows (17-26) move with brow
    raises, the mouth (48-67) and the jaw contour (0-16, also ill-defined on a 3D surface)
    move with speech and smiles.
    """
    w = np.empty(68)
    w[0:17] = 0.1
    w[17:27] = 0.3
    w[27:48] = 1.0
    w[48:68] = 0.2
    return w


IBUG_STABILITY_WEIGHTS = _ibug_stability_weights()


# --------------------------------------------------------------------------- landmarks
#: Largest landmark file read (bytes): 68 rows of text take about 3 kB.
MAX_LANDMARK_FILE_BYTES = 10_000_000


def read_landmarks(path: str | PathLike) -> np.ndarray:
    """Read 3D landmarks from ``.txt`` (rows ``x y z``), ``.npy`` or MeshLab ``.pp``.

    Parameters
    ----------
    path : path
        The file. ``.txt``/``.csv`` may use whitespace or commas; ``.pp`` is MeshLab's picked
        points XML (``<point x= y= z= name= active=/>``, in file order; inactive points are
        returned as NaN so row positions keep their meaning).

    Returns
    -------
    (L, 3) float64
        Landmarks in the file's frame and units.

    Raises
    ------
    FileFormatError
        Missing, empty, oversized or malformed file; not 68 or 51 rows; fewer than 4
        defined landmarks, or landmarks that coincide or lie on a line; entity declarations
        in a ``.pp`` file. The message names the landmark file.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(p, "landmark file not found")
    if p.stat().st_size > MAX_LANDMARK_FILE_BYTES:
        raise FileFormatError(p, f"{p.stat().st_size:,} bytes is far too large for a landmark "
                                 f"file (at most {MAX_LANDMARK_FILE_BYTES:,})")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise FileFormatError(p, f"expected a numeric .npy array: {exc}") from exc
    elif suffix == ".pp":
        arr = _read_pp(p)
    elif suffix in {".txt", ".csv", ".lmk", ".xyz"}:
        try:
            text = p.read_text().replace(",", " ")
            rows = [ln.split() for ln in text.splitlines() if ln.strip() and ln[0] != "#"]
            arr = np.array(rows, dtype=np.float64) if rows else np.zeros((0, 3))
        except (ValueError, UnicodeDecodeError) as exc:
            raise FileFormatError(p, f"expected rows of three numbers 'x y z': {exc}") from exc
    else:
        raise FileFormatError(p, f"unsupported landmark extension {suffix!r}; "
                                 "expected .txt, .npy or .pp")
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise FileFormatError(p, f"expected (L, 3) landmarks, found shape {arr.shape}")
    if len(arr) == 0:
        raise FileFormatError(p, "no landmarks in file")
    if np.isinf(arr).any():
        raise FileFormatError(p, "expected finite coordinates, found inf")
    if len(arr) not in (68, 51):
        raise FileFormatError(p, f"expected 68 (iBUG) or 51 (inner iBUG 18-68) landmarks, "
                                 f"found {len(arr)} rows")
    defined = arr[np.all(np.isfinite(arr), axis=1)]
    if len(defined) < 4:
        raise FileFormatError(p, f"only {len(defined)} of {len(arr)} landmarks are defined "
                                 "(not NaN or inactive); need at least 4")
    spread = np.linalg.svd(defined - defined.mean(0), compute_uv=False)
    if spread[0] == 0 or spread[1] <= 1e-6 * spread[0]:
        raise FileFormatError(p, "the landmarks coincide or lie on one line; expected points "
                                 "spread over a face")
    return arr


def _read_pp(path: Path) -> np.ndarray:
    data = path.read_bytes()
    if b"<!ENTITY" in data.upper():
        raise FileFormatError(path, "XML entity declarations are not allowed in a .pp file "
                                    "(MeshLab writes none)")
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise FileFormatError(path, f"expected MeshLab .pp XML: {exc}") from exc
    points = root.findall(".//point")
    if not points:
        raise FileFormatError(path, "expected <point x= y= z=> elements, found none")
    out = np.full((len(points), 3), np.nan)
    for i, pt in enumerate(points):  # a handful of XML elements, not mesh data
        try:
            xyz = [float(pt.attrib[k]) for k in ("x", "y", "z")]
        except (KeyError, ValueError) as exc:
            raise FileFormatError(path, f"point {i} lacks numeric x/y/z: {exc}") from exc
        if pt.attrib.get("active", "1") != "0":
            out[i] = xyz
    return out


def landmark_rows(n: int) -> np.ndarray:
    """Indices into the 68 iBUG landmarks of a file with ``n`` rows.

    Parameters
    ----------
    n : int
        68 (full iBUG/Multi-PIE) or 51 (inner 51: iBUG 18-68, 1-based).

    Returns
    -------
    (n,) int64

    Raises
    ------
    InvalidInputError
        Any other count.
    """
    if n == 68:
        return np.arange(68, dtype=np.int64)
    if n == 51:
        return INNER51_ROWS.astype(np.int64)
    raise InvalidInputError(
        f"expected 68 (iBUG) or 51 (inner iBUG 18-68) landmarks, got {n}"
    )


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
    lm = np.asarray(scan_landmarks, dtype=np.float64)
    if lm.ndim != 2 or lm.shape[1] != 3:
        raise InvalidInputError(f"scan_landmarks must be (L, 3), got {lm.shape}")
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


# --------------------------------------------------------------------------- ICP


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

    Returns
    -------
    IcpResult
    """
    src = np.asarray(source_points, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise InvalidInputError(f"source_points must be (P, 3) with P >= 3, got {src.shape}")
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
    rms, inlier_fraction, it = np.inf, 0.0, 0
    for it in range(1, iterations + 1):  # noqa: B007 - `it` is reported
        y = transform.apply(src)
        surface, normal, on_boundary, distance = target.surface_query(y)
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
            delta = _point_to_plane_step(
                y[inl], surface[inl], normal[inl], w_all[inl], with_scale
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


def _point_to_plane_step(
    y: np.ndarray, c: np.ndarray, n: np.ndarray, w: np.ndarray, with_scale: bool,
    *, point_weight: float = 0.01,
) -> Similarity:
    """One linearised step minimising Σ w[(n·(y' − c))² + λ‖y' − c‖²] over a small similarity.

    ``y' = y + ω × (y − ȳ) + σ (y − ȳ) + τ`` about the weighted centroid ``ȳ``; the
    point-to-point term (λ = ``point_weight``) keeps tangential sliding and scale determined
    on nearly flat patches.
    """
    wn = w / w.sum()
    centre = wn @ y
    yc = y - centre
    r_plane = np.einsum("ij,ij->i", y - c, n)
    cols = 7 if with_scale else 6
    # Plane rows: d/dω = (yc × n), d/dτ = n, d/dσ = n·yc.
    a_plane = np.zeros((len(y), cols))
    a_plane[:, :3] = np.cross(yc, n)
    a_plane[:, 3:6] = n
    if with_scale:
        a_plane[:, 6] = np.einsum("ij,ij->i", n, yc)
    # Point rows for each axis k: d/dω = e_k × ... = -[yc]_× row k, d/dτ = e_k, d/dσ = yc_k.
    skew = np.zeros((len(y), 3, 3))
    skew[:, 0, 1], skew[:, 0, 2] = yc[:, 2], -yc[:, 1]
    skew[:, 1, 0], skew[:, 1, 2] = -yc[:, 2], yc[:, 0]
    skew[:, 2, 0], skew[:, 2, 1] = yc[:, 1], -yc[:, 0]
    a_point = np.zeros((len(y), 3, cols))
    a_point[:, :, :3] = skew
    a_point[:, :, 3:6] = np.eye(3)
    if with_scale:
        a_point[:, :, 6] = yc
    r_point = (y - c).reshape(-1)
    sw = np.sqrt(wn)
    lam = np.sqrt(point_weight)
    a_point = (a_point * (lam * sw)[:, None, None]).reshape(-1, cols)
    a = np.concatenate([a_plane * sw[:, None], a_point])
    b = -np.concatenate([r_plane * sw, r_point * np.repeat(lam * sw, 3)])
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    rot = Rotation.from_rotvec(x[:3]).as_matrix()
    scale = float(np.exp(x[6])) if with_scale else 1.0
    # y' = s R (y − ȳ) + ȳ + τ
    return Similarity(scale, rot, centre + x[3:6] - scale * (rot @ centre))


# --------------------------------------------------------------------------- automatic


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
    mv = np.asarray(model_vertices, dtype=np.float64)
    mf = np.asarray(model_faces, dtype=np.int64)
    if mv.ndim != 2 or mv.shape[1] != 3:
        raise InvalidInputError(f"model_vertices must be (N, 3), got {mv.shape}")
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
        inits, n_tried = _search_hypotheses(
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
                point_to_plane=True, with_scale=False, tolerance=1e-3,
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
            point_to_plane=True, scale_bounds=scale_bounds, tolerance=1e-4,
        )
        if basis is None:
            sc = score_of(r.transform, mv[fine_ids], w[fine_ids])
        else:
            r, coefficients = _refine_with_shape(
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


def _refine_with_shape(
    points: np.ndarray,
    basis: np.ndarray,
    tree: ClosestPoints,
    icp: IcpResult,
    *,
    weights: np.ndarray,
    normals: np.ndarray,
    trim: float,
    rounds: int,
    noise_mm: float,
) -> tuple[IcpResult, np.ndarray]:
    """Jointly refine a rigid pose and a few shape modes so the pose is that of the person.

    A mean face aligned to somebody else's face settles where the differences balance, which
    can be a few degrees of pitch away from where that person's own model instance sits. Each
    Gauss-Newton iteration linearises the point-to-plane residuals of the trimmed matches in
    the rotation, translation and mode coefficients ``c`` together (standard-normal prior on
    ``c``: the modes are σ-scaled) and minimises
    ``Σ w (n·(T(x + B c) − y))² / noise² + ‖c‖²``. The pose stays rigid: both frames are in mm
    and a free scale would trade off against the modes (mode 0 is mostly size).
    """
    k = basis.shape[2]
    coeff = np.zeros(k)
    t0 = icp.transform
    centre = t0.apply(points).mean(0)
    transform = Similarity(1.0, t0.rotation, centre - t0.rotation @ points.mean(0))
    cos_max = np.cos(np.deg2rad(60.0))
    rms, inlier_fraction, it = np.inf, 0.0, 0
    for it in range(1, 10 * rounds + 1):  # noqa: B007 - `it` is reported
        shaped = points + basis @ coeff
        y = transform.apply(shaped)
        surface, normal, on_boundary, distance = tree.surface_query(y)
        valid = ~on_boundary
        valid &= np.einsum("ij,ij->i", transform.apply_vectors(normals), normal) >= cos_max
        if valid.sum() < 6 + k:
            break
        cut = np.quantile(distance[valid], trim)
        inl = valid & (distance <= cut)
        inlier_fraction = float(inl.mean())
        rms = float(np.sqrt(np.average(distance[inl] ** 2, weights=weights[inl])))
        n = normal[inl]
        yi = y[inl]
        ybar = yi.mean(0)
        a_pose = np.concatenate([np.cross(yi - ybar, n), n], axis=1)  # (P, 6)
        rb = np.einsum("ij,pjk->pik", transform.rotation, basis[inl])  # d y / d c
        a_shape = np.einsum("pi,pik->pk", n, rb)  # (P, K)
        r = np.einsum("pi,pi->p", n, yi - surface[inl])
        sw = np.sqrt(weights[inl] / weights[inl].mean()) / noise_mm
        a = np.concatenate([a_pose, a_shape], axis=1) * sw[:, None]
        lhs = a.T @ a
        rhs = -(a.T @ (r * sw))
        lhs[6:, 6:] += np.eye(k)
        rhs[6:] -= coeff
        step = np.linalg.solve(lhs + 1e-9 * np.eye(6 + k), rhs)
        rot = Rotation.from_rotvec(step[:3]).as_matrix()
        delta = Similarity(1.0, rot, ybar + step[3:6] - rot @ ybar)
        transform = delta.compose(transform)
        coeff = coeff + step[6:]
        # Converged: the pose moves points by well under a micrometre per step.
        if np.linalg.norm(step[:3]) < 5e-6 and np.linalg.norm(step[3:6]) < 5e-4:
            break
    return IcpResult(transform, rms, inlier_fraction, it), coeff


def _principal_axes(points: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) columns = principal axes, largest variance first, right-handed."""
    w = np.ones(len(points)) if weights is None else weights
    c = np.average(points, axis=0, weights=w)
    cov = ((points - c) * w[:, None]).T @ (points - c) / w.sum()
    _, vecs = np.linalg.eigh(cov)
    axes = vecs[:, ::-1]
    if np.linalg.det(axes) < 0:
        axes[:, 2] *= -1
    return axes


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A rotation taking unit vector ``a`` onto unit vector ``b``."""
    rot, _ = Rotation.align_vectors(b[None], a[None])
    return rot.as_matrix()


def _fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit vectors."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5**0.5) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _rotation_grid(forward: np.ndarray, n_dirs: int, n_rolls: int) -> np.ndarray:
    """(n_dirs · n_rolls, 3, 3) rotations taking ``forward`` to directions over the sphere,
    each with ``n_rolls`` rolls about that direction: a cover of SO(3) at roughly
    ``sqrt(4π/n_dirs)`` and ``360°/n_rolls`` resolution.
    """
    dirs = _fibonacci_sphere(n_dirs)
    rolls = Rotation.from_rotvec(
        np.outer(np.arange(n_rolls) * 2 * np.pi / n_rolls, forward)
    ).as_matrix()
    bases = np.stack([_rotation_between(forward, d) for d in dirs])  # n_dirs small rotations
    return np.einsum("dij,rjk->drik", bases, rolls).reshape(-1, 3, 3)


class _DistanceField:
    """Truncated unsigned distance to the scan's vertices on a voxel grid (coarse search)."""

    def __init__(self, points: np.ndarray, *, voxel: float, pad: float, max_cells: int = 200):
        from scipy.ndimage import distance_transform_edt

        lo = points.min(0) - pad
        hi = points.max(0) + pad
        voxel = max(voxel, float((hi - lo).max()) / max_cells)
        shape = np.ceil((hi - lo) / voxel).astype(int) + 1
        occupied = np.ones(shape, dtype=bool)
        cells = np.floor((points - lo) / voxel).astype(int)
        occupied[cells[:, 0], cells[:, 1], cells[:, 2]] = False
        self.field = distance_transform_edt(occupied, sampling=voxel).astype(np.float32)
        self.lo, self.voxel, self.shape = lo, voxel, shape

    def lookup(self, points: np.ndarray, far: float) -> np.ndarray:
        cells = ((points - self.lo.astype(points.dtype)) / self.voxel).astype(np.int32)
        cells[points < self.lo.astype(points.dtype)] = -1  # truncation rounds -0.5 up to 0
        inside = np.all((cells >= 0) & (cells < self.shape), axis=-1)
        flat = (cells[..., 0] * self.shape[1] + cells[..., 1]) * self.shape[2] + cells[..., 2]
        d = self.field.reshape(-1)[np.where(inside, flat, 0)]
        return np.where(inside, d, far)


def _search_hypotheses(
    m_pts: np.ndarray,
    m_normals: np.ndarray,
    m_w: np.ndarray,
    scan: Scan,
    *,
    keep: int,
    n_dirs: int = 60,
    n_rolls: int = 12,
    step_mm: float = 15.0,
    truncation_mm: float = 10.0,
) -> tuple[list[Similarity], int]:
    """Coarse global search: unit-scale model → scan poses, best ``keep`` first.

    Rotations cover SO(3) (``n_dirs`` forward directions × ``n_rolls`` rolls, ~26° × 30°, well
    inside the capture range of point-to-plane ICP). For each, the model region is put
    against the front-most slab of the scan along its forward direction (the front-most
    points, a robust percentile, coincide along it; across it the region's centroid goes to the
    centroid of the scan points in a slab as deep as the region) and a grid of translations
    around that is scored by the truncated
    distance of ``m_pts`` to the scan, looked up in a voxel distance field, all vectorised.

    Returns
    -------
    hypotheses : list of Similarity
    n_tried : int
        Rotations × translations scored.
    """
    m_dir = np.average(m_normals, axis=0, weights=m_w)
    if np.linalg.norm(m_dir) < 1e-6:
        m_dir = _principal_axes(m_pts)[:, 2]
    m_dir = m_dir / np.linalg.norm(m_dir)
    m_centre = m_pts.mean(0)
    rots = _rotation_grid(m_dir, n_dirs, n_rolls)
    s_pts = scan.vertices
    if len(s_pts) > 20000:
        s_pts = s_pts[np.random.default_rng(0).choice(len(s_pts), 20000, replace=False)]
    field = _DistanceField(s_pts, voxel=4.0, pad=50.0)

    hm = (m_pts - m_centre) @ m_dir
    m_front = float(np.percentile(hm, 99.5))
    depth = m_front - float(np.percentile(hm, 0.5))
    fwd = rots @ m_dir  # (R, 3) forward direction of each hypothesis in the scan frame
    few = s_pts[:: max(1, len(s_pts) // 4000)]
    hs = fwd @ few.T  # (R, S)
    top = np.percentile(hs, 99.5, axis=1)
    slab = (hs >= (top - depth)[:, None]).astype(np.float64)
    centre = (slab @ few) / slab.sum(1, keepdims=True)
    centre += ((top - m_front) - np.einsum("ri,ri->r", centre, fwd))[:, None] * fwd
    # Translation offsets: a grid across and along the forward direction of each rotation.
    lateral = np.arange(-2, 3) * step_mm
    depthwise = np.arange(-1, 2) * step_mm * 0.5
    gu, gv, gw = np.meshgrid(lateral, lateral, depthwise, indexing="ij")
    offsets_local = np.stack([gu.ravel(), gv.ravel(), gw.ravel()], axis=1)  # (T, 3)
    # Local frame per rotation: two axes across forward and forward itself.
    ref = np.where(np.abs(fwd[:, [0]]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = np.cross(fwd, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(fwd, e1)
    frames = np.stack([e1, e2, fwd], axis=1)  # (R, 3, 3) rows
    offsets = np.einsum("tk,rki->rti", offsets_local, frames)  # (R, T, 3)
    rotated = np.einsum("rij,pj->rpi", rots, m_pts - m_centre).astype(np.float32)
    scores = np.empty((len(rots), len(offsets_local)))
    for lo in range(0, len(rots), 64):  # chunks bound memory to ~64·T·P points
        hi = min(lo + 64, len(rots))
        shift = (centre[lo:hi, None] + offsets[lo:hi]).astype(np.float32)
        pts = rotated[lo:hi, None] + shift[:, :, None]
        d = np.minimum(field.lookup(pts, truncation_mm), truncation_mm)
        scores[lo:hi] = np.mean(d.astype(np.float64) ** 2, axis=2)
    best_t = np.argmin(scores, axis=1)
    best = scores[np.arange(len(rots)), best_t]
    order = np.argsort(best)
    chosen: list[Similarity] = []
    chosen_rots: list[np.ndarray] = []
    for r in order:
        rot = rots[r]
        # Skip near-duplicates (within ~20°) so the kept hypotheses are diverse.
        if any(np.trace(rot.T @ c) > 1 + 2 * np.cos(np.deg2rad(20)) for c in chosen_rots):
            continue
        pos = centre[r] + offsets[r, best_t[r]]
        chosen.append(Similarity(1.0, rot, pos - rot @ m_centre))
        chosen_rots.append(rot)
        if len(chosen) == keep:
            break
    return chosen, int(scores.size)
