"""Monocular video tracking: head pose and expression per frame from 2D face landmarks.

Camera
    A pinhole camera at the origin looking along −Z, +X right, +Y up (OpenGL's and
    glTF's convention), principal point at the image centre, square pixels, focal length
    ``f`` in pixels (:class:`PinholeCamera`; from ``focal``, else from the horizontal field
    of view ``fov_deg``, default :data:`DEFAULT_FOV_DEG`). A model point ``X`` (mm) is seen
    at ``P = R X + t`` (camera frame, mm), pixel ``u = c_x + f P_x / (−P_z)``,
    ``v = c_y − f P_y / (−P_z)`` (``v`` down, as in images). ``R = I`` is a face looking
    into the camera.

Fit per frame
    The model's identity stays fixed (a personalised model's fitted identity; the model's
    true size fixes the depth); the unknowns are the rotation, the translation and the
    expression weights ``ψ`` in their bounds. The energy is the robust (Huber, by IRLS)
    sum of squared reprojection errors in pixels of the model points that correspond to
    the detector's landmarks (see :mod:`facefit.video.correspondence`; silhouette points
    down-weighted), plus the expression priors of :mod:`facefit.fitting.priors` (L1
    sparsity, frozen units, exclusive pairs, a weak ridge), plus temporal terms pulling
    ``ψ`` and the pose towards the previous frame. Each Gauss–Newton step is an exact
    bounded quadratic solve (:func:`facefit.fitting.bounded_qp.solve_bounded_quadratic`).
    Frames are warm-started from the previous one; the first frame, a frame after a loss
    and a frame whose warm start does not fit (error beyond ``redetect_px`` of the face's
    size) start afresh from the detector's 3D points (a Procrustes alignment). The
    detector itself re-detects the face whenever its tracking confidence drops (see
    :class:`facefit.video.detector.FaceLandmarker`).

Identity
    ``identity="auto"`` keeps a personalised (or identity-fitted) model's identity and, for
    a generic linear model such as ``"default"``, first estimates one identity for the
    person from evenly spaced key frames (jointly with their poses and expressions), then
    keeps it fixed for the whole video; ``"fixed"`` and ``"video"`` force either.

Frames without a face
    are reported (``lost``), and their coefficients interpolated between the nearest
    fitted frames (held before the first and after the last), flagged ``interpolated``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from os import PathLike

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from facefit._options import KeywordOptions
from facefit._runtime import with_fitting_runtime
from facefit.errors import FacefitError, InvalidInputError
from facefit.fitting.priors import (
    DEFAULT_FROZEN_EXPRESSIONS,
)
from facefit.fitting.reprojection import (
    DEFAULT_FOV_DEG,
    FrameState,
    LandmarkFitter,
    PinholeCamera,
    estimate_identity,
    key_frames,
)
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel
from facefit.video.correspondence import landmark_correspondence

log = logging.getLogger(__name__)


#: The report's per-frame status values.
FITTED, LOST = "fitted", "lost"

IDENTITY_MODES = ("auto", "fixed", "video")


@dataclasses.dataclass(frozen=True)
class VideoOptions(KeywordOptions):
    """Options of :func:`track_video`.

    Attributes
    ----------
    focal : float
        Focal length in pixels; 0 (default): from ``fov_deg``.
    fov_deg : float
        Horizontal field of view in degrees when ``focal`` is 0.
    iterations : int
        Gauss–Newton iterations per warm-started frame.
    initial_iterations : int
        Iterations of a frame that starts afresh.
    huber_px : float
        Reprojection error (px) beyond which a landmark's pull grows linearly, not
        quadratically.
    expression_sparsity : float
        L1 weight on blendshape weights, in px² per landmark (times the number of
        landmarks): a unit is used only when it lowers the squared error by that much.
    expression_prior_weight : float
        Ridge ``‖ψ‖²`` weight, in px² per landmark.
    temporal_weight : float
        Weight of ``‖ψ_t − ψ_{t−1}‖²`` in px² per landmark.
    pose_temporal_weight : float
        Weight of the rotation (per radian²·10⁻⁴) and translation (per mm²) change from
        the previous frame, in px² per landmark.
    frozen_expressions : tuple of str
        Units held at 0 (fnmatch patterns); by default gaze (``eyeLook*``), as in scan
        fitting. Pass ``()`` to let the fit move the eyes' units too.
    identity : str
        ``"auto"``, ``"fixed"`` or ``"video"`` (see the module).
    identity_frames : int
        Key frames used to estimate the identity.
    identity_prior_weight : float
        Weight of the identity's N(0, 1) prior, in px² per landmark and key frame.
    calibrate_landmarks : bool
        Also estimate, from the key frames, a small fixed 3D offset per landmark: where
        this person's detector points sit on the face differs by a few millimetres from
        the correspondence (the mesh and the identity are not changed).
    landmark_offset_weight : float
        Ridge weight of those offsets, in px² per mm² and key frame.
    redetect_px : float
        A warm-started fit whose mean reprojection error exceeds this fraction of the
        face's size (its landmarks' bounding-box diagonal) is redone from a fresh start.
    min_detection_confidence, min_tracking_confidence : float
        MediaPipe's thresholds (see :class:`facefit.video.detector.FaceLandmarker`).
    """

    focal: float = 0.0
    fov_deg: float = DEFAULT_FOV_DEG
    iterations: int = 3
    initial_iterations: int = 12
    huber_px: float = 3.0
    expression_sparsity: float = 0.05
    expression_prior_weight: float = 0.002
    temporal_weight: float = 0.5
    pose_temporal_weight: float = 0.0005
    frozen_expressions: tuple[str, ...] = DEFAULT_FROZEN_EXPRESSIONS
    identity: str = "auto"
    identity_frames: int = 20
    identity_prior_weight: float = 0.01
    calibrate_landmarks: bool = True
    landmark_offset_weight: float = 0.5
    redetect_px: float = 0.03
    min_detection_confidence: float = 0.5
    min_tracking_confidence: float = 0.5

    def __post_init__(self):
        super().__post_init__()
        if self.identity not in IDENTITY_MODES:
            raise InvalidInputError(f"option identity must be one of {', '.join(IDENTITY_MODES)}"
                                    f", got {self.identity!r}")
        if not 1.0 <= self.fov_deg <= 170.0:
            raise InvalidInputError(f"option fov_deg must be between 1 and 170 degrees, got "
                                    f"{self.fov_deg:g}")
        for name in ("min_detection_confidence", "min_tracking_confidence"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InvalidInputError(f"option {name} must be in [0, 1], got "
                                        f"{getattr(self, name):g}")
        if not isinstance(self.frozen_expressions, tuple) or not all(
                isinstance(p, str) for p in self.frozen_expressions):
            raise InvalidInputError("option frozen_expressions must be a tuple of names or "
                                    "fnmatch patterns")


@dataclasses.dataclass
class VideoTrackingResult:
    """What :func:`track_video` returns.

    Attributes
    ----------
    frames : list of dict
        Per frame: ``frame`` (index), ``time`` (s), ``status`` (``fitted``/``lost``),
        ``reprojection_px`` (mean error over the landmarks; ``None`` when lost),
        ``reprojection_median_px``, ``reprojection_p90_px``, ``detection_confidence`` (the
        detector's score where it ran, else ``None``), ``detector`` (``detection``,
        ``tracking`` or ``None``), ``redetected`` (the warm start failed and the frame
        was fitted afresh), ``interpolated``.
    times : (T,) float64
    rotvecs, translations : (T, 3) float64
        Pose, model mm → camera mm (see the module's camera).
    expressions : (T, n_ex) float64
    expression_names : list of str
    identity : (n_id,) float64
        The identity used (estimated or the model's).
    identity_source : str
        ``"model"`` or ``"video"``.
    camera : PinholeCamera
    correspondence : str
        ``"mediapipe-468"`` or ``"ibug68"``.
    video : dict
        Path, size, frame rate, kind.
    timings : dict
        Seconds: ``decode``, ``detector``, ``identity``, ``fit``, ``total``.
    warnings : list of str
    """

    frames: list[dict]
    times: np.ndarray
    rotvecs: np.ndarray
    translations: np.ndarray
    expressions: np.ndarray
    expression_names: list[str]
    identity: np.ndarray
    identity_source: str
    camera: PinholeCamera
    correspondence: str
    video: dict
    timings: dict
    warnings: list[str] = dataclasses.field(default_factory=list)

    @property
    def fitted(self) -> np.ndarray:
        """``(T,)`` bool: frames with a face (not interpolated)."""
        return np.array([f["status"] == FITTED for f in self.frames])

    def poses(self) -> list[Similarity]:
        """Per frame the pose as a :class:`Similarity` (scale 1)."""
        mats = Rotation.from_rotvec(self.rotvecs).as_matrix()
        return [Similarity(1.0, m, t) for m, t in zip(mats, self.translations, strict=True)]


def _uses_fitted_identity(model: FaceModel) -> bool:
    meta = model.metadata
    return bool(meta.get("personalized_from") or meta.get("identity_fit_of")
                or np.any(model.identity != 0))


def _interpolate(times: np.ndarray, known: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Values at every time: linear between the known frames, held beyond them."""
    idx = np.flatnonzero(known)
    return np.stack([np.interp(times, times[idx], values[idx, j])
                     for j in range(values.shape[1])], axis=1) if values.shape[1] else values


def _interpolate_rotations(times: np.ndarray, known: np.ndarray, rotvecs: np.ndarray
                           ) -> np.ndarray:
    idx = np.flatnonzero(known)
    if len(idx) == 1:
        return np.repeat(rotvecs[idx], len(times), axis=0)
    slerp = Slerp(times[idx], Rotation.from_rotvec(rotvecs[idx]))
    return slerp(np.clip(times, times[idx[0]], times[idx[-1]])).as_rotvec()


@with_fitting_runtime
def track_video(model: FaceModel | str | PathLike, video: str | PathLike, *,
                fps: float | None = None,
                progress: Callable[[str, int, int], None] | None = None,
                **options) -> VideoTrackingResult:
    """Track head pose and expression through a video with a fixed identity.

    Parameters
    ----------
    model : FaceModel or str or path
        Typically a personalised model (``personalized.npz``); ``"default"`` or any model
        derived from it uses all 468 MediaPipe points, another model its ``ibug68``
        landmarks.
    video : str or path
        A video file (MP4, MOV, AVI, MKV ...; PyAV) or a folder of images.
    fps : float, optional
        Frame rate of an image folder (default 30), or one replacing the video's timing.
    progress : callable, optional
        ``progress(stage, done, total)`` with stages ``"landmarks"`` and ``"fitting"``.
    **options
        Fields of :class:`VideoOptions`.

    Returns
    -------
    VideoTrackingResult

    Raises
    ------
    FacefitError
        Missing ``[video]`` extra, unreadable or empty video, no face in any frame, a model
        without landmarks to match.
    """
    from facefit.models import load_model
    from facefit.video.detector import FaceLandmarker
    from facefit.video.source import open_video

    t_start = time.perf_counter()
    opts = VideoOptions.from_kwargs(**options)
    source = open_video(video, fps=fps)
    if not isinstance(model, FaceModel):
        model = load_model(model)
    corr = landmark_correspondence(model)
    camera = (PinholeCamera(source.width, source.height, opts.focal) if opts.focal > 0
              else PinholeCamera.from_fov(source.width, source.height, opts.fov_deg))
    fitter = LandmarkFitter(model, corr, camera, opts)
    mode = opts.identity
    if mode == "auto":
        mode = "fixed" if _uses_fitted_identity(model) else "video"
    if mode == "video" and not model.has_constant_jacobians:
        log.info("identity estimation needs a linear model; keeping %s's identity", model.name)
        mode = "fixed"
    total = source.n_frames or 0

    # pass 1: decode and detect (landmarks only are kept)
    times, observed, detected, scores, kinds = [], {}, {}, {}, {}
    t_decode = 0.0
    timer = time.perf_counter()
    with FaceLandmarker(min_detection_confidence=opts.min_detection_confidence,
                        min_tracking_confidence=opts.min_tracking_confidence) as landmarker:
        for k, t, rgb in source.frames():
            t_decode += time.perf_counter() - timer
            times.append(t)
            d = landmarker(rgb)
            if d is not None:
                observed[k] = d.points[corr.detector_ids, :2]
                detected[k] = d.points[corr.detector_ids]
                scores[k] = d.score
                kinds[k] = "detection" if d.score is not None else "tracking"
            if progress:
                progress("landmarks", k + 1, max(total, k + 1))
            timer = time.perf_counter()
        detector_seconds = landmarker.seconds
    n_frames = len(times)
    where = source.path
    if n_frames == 0:
        raise FacefitError(f"{where}: the video holds no frames")
    if not observed:
        raise FacefitError(f"{where}: no face found in any of its {n_frames} frame(s)")

    # identity
    t0 = time.perf_counter()
    fitted_ids = sorted(observed)
    if mode == "video" or opts.calibrate_landmarks:
        keys = key_frames(fitted_ids, opts.identity_frames)
        estimate_identity(fitter, observed, detected, keys, identity=mode == "video")
    t_identity = time.perf_counter() - t0

    # pass 2: fit every frame with a face
    t0 = time.perf_counter()
    rotvecs, translations, expressions, errors, redetected = fit_frames(
        fitter, observed, detected, n_frames,
        progress=(lambda done: progress("fitting", done, n_frames)) if progress else None)
    records: list[dict] = []
    warnings: list[str] = []
    for k in range(n_frames):
        record = {"frame": k, "time": round(float(times[k]), 6)}
        if k not in observed:
            record.update(status=LOST, reprojection_px=None, reprojection_median_px=None,
                          reprojection_p90_px=None, detection_confidence=None, detector=None,
                          redetected=False, interpolated=True)
        else:
            err = errors[k]
            record.update(status=FITTED, reprojection_px=round(float(err.mean()), 4),
                          reprojection_median_px=round(float(np.median(err)), 4),
                          reprojection_p90_px=round(float(np.percentile(err, 90)), 4),
                          detection_confidence=(None if scores[k] is None
                                                else round(scores[k], 4)),
                          detector=kinds[k], redetected=bool(redetected[k]),
                          interpolated=False)
        records.append(record)
    t_fit = time.perf_counter() - t0

    times_arr = np.asarray(times, dtype=np.float64)
    known = np.array([k in observed for k in range(n_frames)])
    lost = np.flatnonzero(~known).tolist()
    if lost:
        expressions = _interpolate(times_arr, known, expressions)
        translations = _interpolate(times_arr, known, translations)
        rotvecs = _interpolate_rotations(times_arr, known, rotvecs)
        message = (f"{where}: no face in {len(lost)} of {n_frames} frames "
                   f"({_ranges(lost)}); their coefficients are interpolated")
        log.warning("%s", message)
        warnings.append(message)
    return VideoTrackingResult(
        records, times_arr, rotvecs, translations, expressions, list(model.expression_names),
        fitter.identity.copy(), "video" if mode == "video" else "model", camera, corr.source,
        {"path": str(source.path), "width": source.width, "height": source.height,
         "fps": source.fps, "frames": n_frames, "kind": source.kind},
        {"decode": t_decode, "detector": detector_seconds, "identity": t_identity,
         "fit": t_fit, "total": time.perf_counter() - t_start}, warnings)


def fit_frames(fitter: LandmarkFitter, observed: dict[int, np.ndarray],
               detected: dict[int, np.ndarray], n_frames: int, *,
               progress: Callable[[int], None] | None = None):
    """Fit every frame that has landmarks, in order, each warm-started from the previous.

    Parameters
    ----------
    fitter : LandmarkFitter
    observed : dict of frame -> (L, 2)
        Landmark pixels.
    detected : dict of frame -> (L, 3)
        The detector's 3D points (pixels and relative depth), for fresh starts.
    n_frames : int

    Returns
    -------
    rotvecs, translations : (T, 3)
    expressions : (T, n_ex)
        Zero on frames without landmarks.
    errors : dict of frame -> (L,) reprojection errors in pixels
    redetected : (T,) bool
        Frames whose warm start did not fit and that were fitted afresh.
    """
    opts = fitter.options
    weights = fitter.corr.weights
    rotvecs = np.zeros((n_frames, 3))
    translations = np.zeros((n_frames, 3))
    expressions = np.zeros((n_frames, fitter.model.n_expression))
    redetected = np.zeros(n_frames, bool)
    errors: dict[int, np.ndarray] = {}
    previous: FrameState | None = None
    for k in range(n_frames):
        if k not in observed:
            previous = None  # a new take after the gap: start afresh
            continue
        obs = observed[k]
        face_size = float(np.linalg.norm(np.ptp(obs, axis=0)))
        if previous is None:
            state, err = fitter.fit(obs, fitter.initial_state(detected[k]), None,
                                    opts.initial_iterations)
        else:
            state, err = fitter.fit(obs, previous, previous, opts.iterations)
            if float(np.average(err, weights=weights)) > opts.redetect_px * face_size:
                # the warm start does not fit (a jump, or the landmarks went astray)
                fresh, fresh_err = fitter.fit(obs, fitter.initial_state(detected[k]), None,
                                              opts.initial_iterations)
                if fresh_err.mean() < err.mean():
                    state, err = fresh, fresh_err
                redetected[k] = True
        rotvecs[k], translations[k] = state.rotvec, state.translation
        expressions[k] = fitter.full_expression(state.psi)
        errors[k] = err
        previous = state
        if progress:
            progress(k + 1)
    return rotvecs, translations, expressions, errors, redetected


def _ranges(ids: list[int], limit: int = 5) -> str:
    """``"3-7, 12"`` for a sorted list of frame numbers."""
    runs, start = [], ids[0]
    for a, b in zip(ids, [*ids[1:], None], strict=True):
        if b != a + 1:
            runs.append(f"{start}" if start == a else f"{start}-{a}")
            start = b
    more = f" and {len(runs) - limit} more" if len(runs) > limit else ""
    return "frames " + ", ".join(runs[:limit]) + more


# ------------------------------------------------------------- head angles (outputs)
def head_angles(rotvecs: np.ndarray) -> np.ndarray:
    """``(T, 3)`` yaw, pitch, roll (radians) of poses ``rotvecs (T, 3)``: ``R = R_y(yaw)
    R_x(pitch) R_z(roll)`` in the camera frame (yaw about +Y up, pitch about +X, roll
    about +Z towards the viewer)."""
    return Rotation.from_rotvec(rotvecs).as_euler("YXZ")

