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

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from os import PathLike

import numpy as np

from facefit._options import KeywordOptions
from facefit._runtime import with_fitting_runtime
from facefit.errors import FittingError, InvalidInputError
from facefit.fitting.correspondences import DEFAULT_EXCLUDED_REGIONS
from facefit.fitting.frame_detail import FrameDetail, detail_vertices
from facefit.fitting.frame_fit import (
    EXPRESSION_STARTS,
    FrameFitter,
    FrameResult,
    FrameSettings,
    best_start,
)
from facefit.fitting.initialization import judged_start, landmark_pose
from facefit.fitting.inputs import (
    ScanInput,
    expand_frames,
    in_scan_units,
    read_scan_input,
)
from facefit.fitting.metrics import distance_summary, fit_to_scan_distances
from facefit.fitting.priors import DEFAULT_FROZEN_EXPRESSIONS
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

#: A frame counts as fitted when the median model-to-frame distance is at most this (mm)
#: and this fraction of the face's data vertices found the frame. Measured: frames of the
#: person fit at 0.05–0.3 mm, other people with the default model at 0.7–1.1 mm; a 100 mm
#: sphere at 2.5 mm, a 180 mm box at 4 mm.
MAX_MEDIAN_MM = 2.0
MIN_ACCEPTED = 0.3

#: A fit beyond these is kept but flagged (warning, ``warnings`` in the report): a frame of
#: the person fits at 0.05–0.3 mm on 80–90 % of the face subset; a wrong orientation or
#: another person at 1.2 mm or more.
PLAUSIBLE_MEDIAN_MM = 0.8
PLAUSIBLE_ACCEPTED = 0.6

#: Cloud points per face vertex whose normals and rims the second thread computes ahead
#: (from the last fitted pose). The closest alone leaves 100–300 points an iteration for
#: the fit to compute, the two closest 10–70; but the second thread, which also reads
#: the next frame and measures the last fit, is then the slower one (20k-point clouds:
#: 17.6 frames/s with one, 15.8 with two, 12.1 with three).
HINT_NEIGHBOURS = 1

#: Correspondence updates of a frame's detail (:meth:`FrameDetail.offsets`); see
#: :data:`facefit.fitting.frame_detail.DETAIL_SMOOTHNESS` for what one and two give.
DETAIL_UPDATES = 2

@dataclasses.dataclass(frozen=True)
class TrackOptions(KeywordOptions):
    """Options of :func:`track`.

    Attributes
    ----------
    iterations : int
        Most outer iterations per frame after a warm start.
    settle_mm : float
        A warm-started fit whose pose step moves no matched point by this much (mm) takes
        one last iteration at the final correspondence threshold and stops (0: always
        ``iterations``). Frames of a still or slowly moving face then take two iterations,
        faster motion up to ``iterations``.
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
        A warm start whose median distance (mm) exceeds this (or that matches under 60 % of
        the face) is followed by a fresh alignment, and the better of the two is kept: the
        person's frames fit at 0.05–0.3 mm, while a warm start from a very different pose
        can settle on a wrong but smooth fit at 1–2 mm.
    exclude_regions : tuple of str
        Model regions without data.
    expression_sparsity : float
        ``ℓ`` of the L1 prior ``ℓ Σ_j ψ_j`` on blendshape weights, per data vertex: a unit
        is used only where it explains enough of the frame (see
        :mod:`facefit.fitting.priors`). Measured on the exact bench's held-out scans: 1, 3
        and 10 give weight errors of 0.016–0.035, 0.012–0.032 and 0.007–0.018 with 0–3,
        0–2 and 0–1 false activations, at 0.42, 0.43 and 0.45 mm of vertex error.
    frozen_expressions : tuple of str
        Units held at 0 (fnmatch patterns); by default gaze, which moves no skin.
    fit_scale : bool
        Estimate a scale besides the rigid pose (frames in unknown units); by default the
        pose is rigid in millimetres and the model's identity carries the size.
    detail : bool or None
        Give each frame's mesh the smooth offsets along its normals that take it onto the
        frame (:mod:`facefit.fitting.frame_detail`): what the expression weights cannot
        form. The weights, the pose and the plausibility checks are those of the model's
        fit alone; off, the mesh is that fit (what a rig driven by the weights shows).
        ``None`` (default): for frames that are triangle meshes (scans), not for point
        clouds, which are tracked at video rate (20k-point clouds: 29 frames/s without,
        14 with, as the detail costs 30–65 ms a frame).
    """

    iterations: int = 4
    settle_mm: float = 0.5
    initial_iterations: int = 15
    temporal_weight: float = 0.0
    expression_prior_weight: float = 1.0
    max_vertices: int = 4000
    max_distance: tuple[float, float] = (20.0, 6.0)
    max_angle_deg: float = 60.0
    warm_start_max_median: float = 0.8
    exclude_regions: tuple[str, ...] = DEFAULT_EXCLUDED_REGIONS
    expression_sparsity: float = 3.0
    frozen_expressions: tuple[str, ...] = DEFAULT_FROZEN_EXPRESSIONS
    fit_scale: bool = False
    detail: bool | None = None

    def frame_settings(self) -> FrameSettings:
        return FrameSettings(
            max_vertices=self.max_vertices, max_distance=self.max_distance,
            max_angle_deg=self.max_angle_deg, exclude_regions=self.exclude_regions,
            expression_prior_weight=self.expression_prior_weight,
            expression_sparsity=self.expression_sparsity,
            frozen_expressions=self.frozen_expressions,
            temporal_weight=self.temporal_weight, fit_scale=self.fit_scale)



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
        The tracked mesh in the model frame (mm): the model's fit plus ``detail``.
    metrics : dict
        ``fit_to_scan``: distance statistics (mm) of ``vertices`` over the face vertices
        that carry the data term; ``model_fit_to_scan``: the same for the model's fit
        alone (present with detail); ``reinitialised``: whether the frame was aligned
        afresh instead of warm-started; ``seconds``: wall time the frame took in the
        tracking loop (its reading, its detail and these distances are computed beside
        the previous and the next fit, in a second thread; waiting for them is included).
    warnings : list of str
        Why the fit looks implausible, if it does (it is kept all the same).
    detail : (N,) float32, optional
        The offsets (mm) along the normals of the model's fit that ``vertices`` adds to
        it (:class:`facefit.fitting.frame_detail.FrameDetail`); None without detail.
    """

    name: str
    scan: Scan
    pose: Similarity
    expression: np.ndarray
    vertices: np.ndarray
    metrics: dict
    warnings: list[str] = dataclasses.field(default_factory=list)
    detail: np.ndarray | None = None

    def vertices_in_scan_units(self) -> np.ndarray:
        """The fitted mesh ``(N, 3)`` in the frame's own frame and file units."""
        return in_scan_units(self.scan, self.pose, self.vertices)


@dataclasses.dataclass
class TrackingResult:
    """What :func:`track` returns: one :class:`FrameFit` per frame, in order.

    ``warnings`` collects every frame's; ``candidates`` ``(N,)`` bool marks the model
    vertices that may carry data (not in a masked region).
    """

    frames: list[FrameFit]
    expression_names: list[str]
    faces: np.ndarray
    options: TrackOptions
    seconds: float
    warnings: list[str] = dataclasses.field(default_factory=list)
    candidates: np.ndarray | None = None

    @property
    def expressions(self) -> np.ndarray:
        """``(T, n_ex)`` expression weights."""
        return np.stack([f.expression for f in self.frames])


@with_fitting_runtime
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
    fitter = FrameFitter(model, opts.frame_settings())
    t_start = time.perf_counter()
    detail: FrameDetail | None = None   # factorised for the first frame that wants it
    warnings: list[str] = []
    pose: Similarity | None = None
    psi = model.expression_vector()
    # A second thread reads and indexes frame k + 1 while frame k is fitted (the file
    # parsing, KD-tree and neighbour searches release the GIL), with the normals and rims
    # of the cloud points where frame k's warm start puts the face, and then measures
    # frame k's fit: only the fits themselves run one after the other. When that thread is
    # still busy with frame k + 1 once frame k is fitted, this one measures frame k itself
    # instead of waiting.
    finished: list[FrameFit | Future] = []
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="facefit-frames") as helper:
        ahead = helper.submit(_prepare_frame, model, sources, landmarks, 0, units, None)
        for k in range(len(sources)):
            t0 = time.perf_counter()
            frame = ahead.result()
            if k + 1 < len(sources):
                hint = None if pose is None else pose.apply(fitter.subset_points(psi))
                ahead = helper.submit(_prepare_frame, model, sources, landmarks, k + 1, units,
                                      hint)
            fit = _track_frame(frame, model, fitter, opts, pose, psi)
            fit.metrics["seconds"] = time.perf_counter() - t0
            pose, psi = fit.pose, fit.expression
            warnings.extend(fit.warnings)
            frame_detail = None
            if _wants_detail(opts.detail, frame.scan):
                if detail is None:
                    # every unmasked face vertex and the inner lips, not the fit's
                    # even subset: ICT's held-out scans 0.39-0.63 -> 0.36-0.60 mm RMS
                    # (test0 of person011_0/_1/_2; person011_2's 0.49 -> 0.38), for
                    # about twice the detail's time a frame
                    detail = FrameDetail(model.mean, model.faces,
                                         detail_vertices(model, fitter.candidates),
                                         max_angle_deg=opts.max_angle_deg)
                frame_detail = detail
            if k + 1 < len(sources) and not ahead.done():
                finished.append(_measure_frame(fit, frame.index, fitter, frame_detail))
            else:
                finished.append(helper.submit(_measure_frame, fit, frame.index, fitter,
                                              frame_detail))
            if progress:
                progress("tracking", k + 1, len(sources))
        fits = [done.result() if isinstance(done, Future) else done for done in finished]
    return TrackingResult(fits, list(model.expression_names), model.faces, opts,
                          time.perf_counter() - t_start, warnings, fitter.candidates)


def _prepare_frame(model: FaceModel, sources: Sequence, landmarks, k: int, units: str,
                   hint: np.ndarray | None) -> ScanInput:
    """Frame ``k`` read (unless given as a Scan), checked and indexed with its landmarks;
    for a point cloud, the normals and rims of the :data:`HINT_NEIGHBOURS` points closest
    to each of ``hint`` ``(S, 3)`` (where the face is expected, scan frame, mm) computed
    ahead (the fit computes any others it needs: same values)."""
    frame = read_scan_input(sources[k], None if landmarks is None else landmarks[k], model,
                            units=units, position=k, prefix="frame", digits=5)
    cloud = frame.scan.own_neighbourhoods() if frame.scan.is_point_cloud else None
    if hint is not None and cloud is not None and np.all(np.isfinite(hint)):
        cloud.ensure(cloud.tree.query(hint, k=min(HINT_NEIGHBOURS, len(cloud)))[1])
    return frame


def _track_frame(frame: ScanInput, model: FaceModel, fitter: FrameFitter, opts: TrackOptions,
                 pose: Similarity | None, psi: np.ndarray) -> FrameFit:
    """Fit a frame from the previous ``pose`` and ``psi`` (``pose`` None: the first frame).
    The :class:`FrameFit` has its pose, expression, warnings and ``reinitialised``;
    :func:`_measure_frame` adds the mesh and the distances."""
    scan, index, name, where = frame.scan, frame.index, frame.name, frame.where
    frame_landmarks = frame.landmarks
    result = None
    if pose is not None and frame_landmarks is None:
        result = fitter.fit(index, scan, pose, psi, psi, opts.iterations,
                            settle_mm=opts.settle_mm)
    # a warm start must fit well on most of the face, else the frame starts afresh
    reinitialised = result is None or not _plausible(result, opts.warm_start_max_median)
    if reinitialised:
        # a fresh start is a new take: no temporal pull towards the previous frame
        fresh = _fresh_start(model, frame, fitter, opts)
        if result is None or fresh.score < result.score:
            result = fresh
    if not (result.median <= MAX_MEDIAN_MM and result.accepted >= MIN_ACCEPTED):
        raise FittingError(
            f"{where}: the model does not fit this frame (median distance "
            f"{result.median:.2f} mm, {result.accepted:.0%} of the face matched; need ≤ "
            f"{MAX_MEDIAN_MM} mm and ≥ {MIN_ACCEPTED:.0%}); is it a face, in the given "
            f"units?")
    frame_warnings = []
    if not _plausible(result, PLAUSIBLE_MEDIAN_MM):
        frame_warnings.append(
            f"{where}: implausible fit (median distance {result.median:.2f} mm, "
            f"{result.accepted:.0%} of the face matched; a good fit is under "
            f"{PLAUSIBLE_MEDIAN_MM} mm on ≥ {PLAUSIBLE_ACCEPTED:.0%}); check the frame")
        for message in frame_warnings:
            log.warning("%s", message)
    log.debug("%s: median %.3f mm (%s)", name, result.median,
              "re-initialised" if reinitialised else "warm start")
    return FrameFit(name, scan, result.pose, result.expression.copy(), None,
                    {"reinitialised": reinitialised}, frame_warnings)


def _measure_frame(fit: FrameFit, index: ClosestPoints, fitter: FrameFitter,
                   detail: FrameDetail | None) -> FrameFit:
    """``fit`` with its mesh (with ``detail``, unless None) and the distances of the mesh
    and of the model's fit alone (first in its metrics)."""
    def summary(vertices: np.ndarray) -> dict:
        # on the data subset: the summary of what was fitted, at a quarter of the queries
        return distance_summary(fit_to_scan_distances(
            index, fit.pose.apply(vertices[fitter.subset]), fitter.sub_candidates))

    fit.vertices = fitter.instance(fit.expression)
    measured = {}
    if detail is not None:
        measured["model_fit_to_scan"] = summary(fit.vertices)
        offsets, normals = detail.offsets(fit.vertices, fit.pose, index,
                                          iterations=DETAIL_UPDATES)
        fit.vertices = fit.vertices + offsets[:, None] * normals
        fit.detail = offsets.astype(np.float32)
    fit.metrics = {"fit_to_scan": summary(fit.vertices), **measured, **fit.metrics}
    return fit


def _wants_detail(detail: bool | None, scan: Scan) -> bool:
    """Whether a frame's mesh gets its detail (:attr:`TrackOptions.detail`)."""
    return detail if detail is not None else not scan.is_point_cloud


def _plausible(result, max_median: float) -> bool:
    return result.median <= max_median and result.accepted >= PLAUSIBLE_ACCEPTED


def _fresh_start(model: FaceModel, frame: ScanInput, fitter: FrameFitter, opts: TrackOptions
                 ) -> FrameResult:
    """A frame's fit from scratch: from its landmarks, else from the automatic alignment's
    candidates (:func:`facefit.fitting.initialization.judged_start`)."""
    if frame.landmarks is None:
        return judged_start(fitter, frame, iterations=opts.initial_iterations,
                            expression_starts=EXPRESSION_STARTS)
    # read_scan_input checked the model has ibug68
    starts = [landmark_pose(model, frame.landmarks, with_scale=opts.fit_scale)]
    return best_start(fitter, frame.index, frame.scan, starts,
                      iterations=opts.initial_iterations, expression_starts=EXPRESSION_STARTS)
