"""Tracking: expression and pose per frame with a fixed (personalised) identity.

For each frame the model's identity and mean (``S + U*`` for a personalised model) stay
fixed; the unknowns are the similarity pose and the expression ``ψ``, which enters every
supported model linearly once the identity is fixed, so each outer iteration is an exact
bounded least-squares solve in ``ψ`` (``n_ex`` unknowns) followed by an exact similarity
step. Frames are warm-started from the previous one; a frame whose warm start does not fit
(another take, a jump in pose) is re-initialised from its landmarks or automatically.

The Laplacian regulariser of personalisation is not used here: the expression basis is
smooth by construction, and the prior, the bounds and the optional temporal term keep ``ψ``
well posed; leaving it out makes a frame cost a few small dense solves.
"""

from __future__ import annotations

import csv
import dataclasses
import glob
import logging
import time
from collections.abc import Callable, Sequence
from os import PathLike
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.spatial.transform import Rotation

from facefit._options import KeywordOptions
from facefit._threads import single_threaded_blas
from facefit.errors import FacefitError, FittingError, InvalidInputError
from facefit.fitting.correspondences import candidate_mask, find_correspondences
from facefit.fitting.initialization import automatic_pose, landmark_pose
from facefit.fitting.metrics import distance_summary, fit_to_scan_distances
from facefit.fitting.personalize import DEFAULT_EXCLUDED_REGIONS
from facefit.fitting.solver import solve_bounded_quadratic
from facefit.geometry.alignment import (
    landmark_rows,
    read_landmarks,
)
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.scan import Scan, load_scan
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

#: A frame counts as fitted when the median model-to-frame distance is at most this (mm)
#: and this fraction of the face's data vertices found the frame; faces fit at 0.3–0.5 mm.
MAX_MEDIAN_MM = 3.0
MIN_ACCEPTED = 0.3

SCAN_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf", ".xyz")


@dataclasses.dataclass(frozen=True)
class TrackOptions(KeywordOptions):
    """Options of :func:`track`.

    Attributes
    ----------
    iterations : int
        Outer iterations per frame after a warm start.
    initial_iterations : int
        Outer iterations for a frame that starts from a fresh alignment.
    temporal_weight : float
        Weight of ``‖ψ_t − ψ_{t−1}‖²`` per coefficient, relative to one model vertex's data
        term (0: frames are independent apart from the warm start).
    expression_prior_weight : float
        Weight of ``‖ψ‖²`` (and of ``(ψ_j/σ_j)²`` where the model gives a σ).
    max_vertices : int
        Model vertices used for the data term (an even subset of the unmasked face).
    max_distance : tuple of float
        Correspondence distance threshold (mm) at the first and last iteration of a frame.
    max_angle_deg : float
        Largest accepted angle between model and scan normals.
    warm_start_max_median : float
        A warm start whose median distance (mm) exceeds this is replaced by a fresh
        alignment.
    exclude_regions : tuple of str
        Model regions without data.
    """

    iterations: int = 4
    initial_iterations: int = 15
    temporal_weight: float = 0.0
    expression_prior_weight: float = 1.0
    max_vertices: int = 4000
    max_distance: tuple[float, float] = (20.0, 6.0)
    max_angle_deg: float = 60.0
    warm_start_max_median: float = 2.0
    exclude_regions: tuple[str, ...] = DEFAULT_EXCLUDED_REGIONS



@dataclasses.dataclass
class FrameFit:
    """The fit of one frame.

    Attributes
    ----------
    name : str
        Frame name (file stem).
    scan : Scan
    pose : Similarity
        Model frame → frame (mm).
    expression : (n_ex,)
    vertices : (N, 3)
        The fitted mesh in the model frame (mm).
    metrics : dict
        ``fit_to_scan``: distance statistics (mm) over the face vertices that carry the
        data term; ``reinitialised``: whether the frame was aligned afresh instead of
        warm-started; ``seconds``: time for the frame, loading included.
    """

    name: str
    scan: Scan
    pose: Similarity
    expression: np.ndarray
    vertices: np.ndarray
    metrics: dict

    def vertices_in_scan_units(self) -> np.ndarray:
        """The fitted mesh ``(N, 3)`` in the frame's own frame and file units."""
        return self.pose.apply(self.vertices) / self.scan.to_mm


@dataclasses.dataclass
class TrackingResult:
    """What :func:`track` returns: one :class:`FrameFit` per frame, in order."""

    frames: list[FrameFit]
    expression_names: list[str]
    faces: np.ndarray
    options: TrackOptions
    seconds: float

    @property
    def expressions(self) -> np.ndarray:
        """``(T, n_ex)`` expression weights."""
        return np.stack([f.expression for f in self.frames])


def expand_frames(items: Sequence[str | PathLike]) -> list[Path]:
    """Frame files from files, folders (their scan files) and glob patterns, in name order.

    Raises
    ------
    FacefitError
        When an item matches nothing.
    """
    paths: list[Path] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.suffix.lower() in SCAN_SUFFIXES)
            if not found:
                raise FacefitError(f"{path}: folder holds no scan files "
                                   f"({', '.join(SCAN_SUFFIXES)})")
            paths.extend(found)
        elif path.exists():
            paths.append(path)
        else:
            matches = sorted(Path(p) for p in glob.glob(str(item)))
            if not matches:
                raise FacefitError(f"{item}: no such file, folder or matching pattern")
            paths.extend(matches)
    return paths


def _data_subset(model: FaceModel, candidates: np.ndarray, max_vertices: int) -> np.ndarray:
    """An even subset of the unmasked face vertices for the data term."""
    pool = candidates.copy()
    if "face" in model.regions:
        face = np.zeros_like(pool)
        face[model.regions["face"]] = True
        if np.count_nonzero(pool & face) >= 100:
            pool &= face
    ids = np.flatnonzero(pool)
    if len(ids) > max_vertices:
        ids = ids[np.linspace(0, len(ids) - 1, max_vertices).round().astype(np.int64)]
    return ids


class _FrameTracker:
    """Fixed data of a tracking run: the identity part, the expression Jacobian, priors.

    Only an even subset of the face vertices carries data; their normals come from the
    one-ring triangles through a precomputed sparse incidence matrix, so a step never
    touches the rest of the mesh.
    """

    def __init__(self, model: FaceModel, options: TrackOptions):
        self.model = model
        self.options = options
        neutral = model.expression_vector()
        self.jacobian = model.expression_jacobian(model.identity, neutral)  # (N, 3, n_ex)
        # ψ enters linearly for a fixed identity: m(ψ) = base + J ψ, exactly
        self.base = model.instance(model.identity, neutral) - self.jacobian @ neutral
        self.candidates = candidate_mask(model, options.exclude_regions)
        self.subset = _data_subset(model, self.candidates, options.max_vertices)
        self.sub_base = self.base[self.subset]
        self.sub_jacobian = self.jacobian[self.subset]
        self.sub_candidates = np.ones(len(self.subset), dtype=bool)
        prior = model.expression_prior
        self.precision = options.expression_prior_weight * 1e-2 * (
            1.0 + np.where(np.isfinite(prior.sigma), 1.0 / prior.sigma**2, 0.0))
        self.lower, self.upper = prior.lower, prior.upper
        # triangles around the subset, in local vertex numbering, and their incidence
        member = np.zeros(model.n_vertices, dtype=bool)
        member[self.subset] = True
        ring = model.faces[member[model.faces].any(axis=1)]
        ring_vertices, local = np.unique(ring, return_inverse=True)
        self.ring_faces = local.reshape(-1, 3)
        self.ring_base = self.base[ring_vertices]
        self.ring_jacobian = self.jacobian[ring_vertices]
        position = np.full(model.n_vertices, -1)
        position[self.subset] = np.arange(len(self.subset))
        rows = position[ring].ravel()
        cols = np.repeat(np.arange(len(ring)), 3)
        keep = rows >= 0
        self.incidence = sp.csr_matrix((np.ones(int(keep.sum())), (rows[keep], cols[keep])),
                                       shape=(len(self.subset), len(ring)))

    def instance(self, psi: np.ndarray) -> np.ndarray:
        return self.base + self.jacobian @ psi

    def subset_normals(self, psi: np.ndarray) -> np.ndarray:
        """Area-weighted unit normals ``(S, 3)`` of the data subset for expression ``psi``."""
        v = self.ring_base + self.ring_jacobian @ psi
        f = self.ring_faces
        cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        n = self.incidence @ cross
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def fit(self, index: ClosestPoints, scan: Scan, pose: Similarity, psi: np.ndarray,
            previous: np.ndarray | None, iterations: int):
        """Joint Gauss–Newton on (pose increment, ψ), point-to-plane, bounded ψ.

        Each iteration linearises ``P(m(ψ))`` around the current pose with a small
        similarity ``U(y) = (1 + σ) R(ω)(y − c) + c + τ`` about the centroid ``c`` of the
        matched points and solves for ``(ω, τ, σ, ψ)`` at once; alternating ψ and pose
        steps converge far more slowly along a moving face.

        Returns ``(pose, psi, median distance (mm), accepted fraction of the data subset)``;
        the median is ``inf`` when this start does not overlap the frame.
        """
        o = self.options
        k = self.sub_jacobian.shape[2]
        median, accepted = np.inf, 0.0
        prior = np.r_[np.full(7, 1e-6), self.precision]
        lower = np.r_[np.full(7, -np.inf), self.lower]
        upper = np.r_[np.full(7, np.inf), self.upper]
        for it in range(iterations):
            normals = self.subset_normals(psi)
            points = self.sub_base + self.sub_jacobian @ psi
            max_distance = o.max_distance[0] * (o.max_distance[1] / o.max_distance[0]) ** (
                it / max(iterations - 1, 1))
            corr = find_correspondences(points, normals, pose, index,
                                        candidates=self.sub_candidates,
                                        max_distance=max_distance,
                                        max_angle_deg=o.max_angle_deg,
                                        unsigned_normals=scan.is_point_cloud)
            ok = corr.weights > 0
            if corr.n_accepted < 20:  # this start does not overlap the frame
                return pose, psi, np.inf, 0.0
            median = float(np.median(corr.distance[ok]))
            accepted = corr.n_accepted / len(self.subset)
            rotation, scale = pose.rotation, pose.scale
            moved = pose.apply(points[ok])
            n = normals[ok] @ rotation.T
            centre = moved.mean(axis=0)
            offset = moved - centre
            rows = np.concatenate([
                np.cross(offset, n), n, np.einsum("ij,ij->i", n, offset)[:, None],
                scale * np.einsum("ic,cd,idk->ik", n, rotation, self.sub_jacobian[ok])], axis=1)
            rhs = np.einsum("ij,ij->i", n, corr.scan_targets[ok]
                            - (scale * self.sub_base[ok] @ rotation.T + pose.translation))
            hessian = rows.T @ rows
            gradient = rows.T @ rhs
            hessian[np.diag_indices_from(hessian)] += prior
            if previous is not None and o.temporal_weight > 0:
                hessian[7 + np.arange(k), 7 + np.arange(k)] += o.temporal_weight
                gradient[7:] += o.temporal_weight * previous
            step = solve_bounded_quadratic(hessian, gradient, lower, upper)
            psi = step[7:]
            spin = Rotation.from_rotvec(step[:3]).as_matrix()
            grow = float(np.exp(step[6]))  # = 1 + σ to first order, never negative
            pose = Similarity(grow, spin, centre + step[3:6] - grow * spin @ centre).compose(pose)
        return pose, psi, median, accepted


def _landmarks_for(landmarks, k: int):
    if landmarks is None:
        return None
    item = landmarks[k]
    if item is None:
        return None
    return read_landmarks(item) if isinstance(item, (str, PathLike)) else np.asarray(item, float)


@single_threaded_blas
def track(model: FaceModel | str | PathLike, frames: Sequence[Scan | str | PathLike], *,
          landmarks: Sequence | None = None, units: str = "auto",
          progress: Callable[[str, int, int], None] | None = None,
          **options) -> TrackingResult:
    """Track expression and pose over frames with a fixed identity.

    Parameters
    ----------
    model : FaceModel or str or path
        Typically a personalised model (``personalized.npz``); any model works, e.g.
        ``identity.npz`` for comparison.
    frames : sequence of Scan, paths, folders or glob patterns
        Meshes or point clouds, tracked in the given (name-sorted for folders/globs) order.
    landmarks : sequence, optional
        Per frame ``None``, a landmark file or an ``(L, 3)`` array (frame units); a frame
        with landmarks is initialised from them instead of the previous frame.
    units : {"auto", "mm", "cm", "m"}
        Units of frame files.
    progress : callable, optional
        ``progress("tracking", done, total)`` after every frame.
    **options
        Fields of :class:`TrackOptions`.

    Returns
    -------
    TrackingResult
    """
    from facefit.models import load_model

    opts = TrackOptions.from_kwargs(**options)
    if not isinstance(model, FaceModel):
        model = load_model(model)
    frames = list(frames)
    sources = frames if any(isinstance(f, Scan) for f in frames) else expand_frames(frames)
    if not sources:
        raise InvalidInputError("track needs at least one frame, got none")
    if landmarks is not None and len(landmarks) != len(sources):
        raise InvalidInputError(f"got {len(landmarks)} landmark entries for {len(sources)} "
                                f"frames; give one per frame")
    tracker = _FrameTracker(model, opts)
    t_start = time.perf_counter()
    fits: list[FrameFit] = []
    pose: Similarity | None = None
    psi = model.expression_vector()
    for k, source in enumerate(sources):
        t0 = time.perf_counter()
        scan = source if isinstance(source, Scan) else load_scan(source, units=units)
        name = scan.path.stem if scan.path is not None else f"frame{k:05d}"
        index = ClosestPoints.from_scan(scan)
        previous = psi if fits else None
        reinitialised = False
        median = np.inf
        frame_landmarks = _landmarks_for(landmarks, k)
        accepted = 0.0
        if pose is not None and frame_landmarks is None:
            pose_w, psi_w, median, accepted = tracker.fit(index, scan, pose, psi, previous,
                                                          opts.iterations)
        # a warm start must fit well on most of the face, else the frame starts afresh
        if (pose is None or frame_landmarks is not None or median > opts.warm_start_max_median
                or accepted < 0.5):
            reinitialised = True
            start = _initial_frame_pose(model, scan, frame_landmarks, index)
            # a fresh start is a new take: no temporal pull towards the previous frame
            pose_w, psi_w, median, accepted = tracker.fit(
                index, scan, start, model.expression_vector(), None,
                opts.initial_iterations)
        if not (median <= MAX_MEDIAN_MM and accepted >= MIN_ACCEPTED):
            raise FittingError(
                f"{scan.path or name}: the model does not fit this frame (median distance "
                f"{median:.2f} mm, {accepted:.0%} of the face matched; need ≤ {MAX_MEDIAN_MM} "
                f"mm and ≥ {MIN_ACCEPTED:.0%}); is it a face, in the given units?")
        pose, psi = pose_w, psi_w
        vertices = tracker.instance(psi)
        # on the data subset: the summary of what was fitted, at a quarter of the queries
        errors = fit_to_scan_distances(index, pose.apply(vertices[tracker.subset]),
                                       tracker.sub_candidates)
        fits.append(FrameFit(name, scan, pose, psi.copy(), vertices, {
            "fit_to_scan": distance_summary(errors), "reinitialised": reinitialised,
            "seconds": time.perf_counter() - t0}))
        log.debug("%s: median %.3f mm (%s)", name, median,
                  "re-initialised" if reinitialised else "warm start")
        if progress:
            progress("tracking", k + 1, len(sources))
    return TrackingResult(fits, list(model.expression_names), model.faces, opts,
                          time.perf_counter() - t_start)


def _initial_frame_pose(model: FaceModel, scan: Scan, landmarks,
                        index: ClosestPoints) -> Similarity:
    if landmarks is not None:
        if "ibug68" not in model.landmarks:
            raise InvalidInputError(f"landmarks given but model {model.name!r} has no 'ibug68'")
        landmark_rows(len(landmarks))
        return landmark_pose(model, landmarks * scan.to_mm)
    return automatic_pose(model, scan, index, str(scan.path or "frame"))


POSE_COLUMNS = ("scale", "rotvec_x", "rotvec_y", "rotvec_z",
                "translation_x", "translation_y", "translation_z")


def write_coefficients_csv(result: TrackingResult, path: str | PathLike) -> None:
    """``coefficients.csv``: frame name, pose, then one column per expression name.

    The pose maps model millimetres into the frame in the frame's own units:
    ``x_frame = scale · R(rotvec) · x_model + translation`` (rotation vector in radians).
    """
    from facefit._atomic import atomic_path

    with atomic_path(path) as tmp, open(tmp, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["frame", *POSE_COLUMNS, *result.expression_names])
        for fit in result.frames:
            to_units = 1.0 / fit.scan.to_mm
            pose = fit.pose
            writer.writerow([fit.name, f"{pose.scale * to_units:.9g}",
                             *(f"{v:.9g}" for v in pose.rotvec),
                             *(f"{v * to_units:.9g}" for v in pose.translation),
                             *(f"{v:.6f}" for v in fit.expression)])


def write_tracking(result: TrackingResult, out_dir: str | PathLike) -> Path:
    """Write ``OUT/coefficients.csv`` and ``OUT/fits/<frame stem>.ply`` atomically.

    Each fitted mesh is in its frame's own frame and units, to overlay on the frame.
    """
    from facefit._atomic import atomic_path
    from facefit.fitting.outputs import check_output_folder, unique_stems, write_mesh
    from facefit.fitting.report import write_tracking_report

    out_dir = check_output_folder(out_dir, marker="coefficients.csv")
    with atomic_path(out_dir) as tmp:
        (tmp / "fits").mkdir(parents=True)
        write_coefficients_csv(result, tmp / "coefficients.csv")
        for fit, stem in zip(result.frames, unique_stems(result.frames), strict=True):
            write_mesh(tmp / "fits" / f"{stem}.ply", fit.vertices_in_scan_units(), result.faces)
        write_tracking_report(result, tmp)  # report.json, report.html (+ plotly.min.js)
    return out_dir
