"""Personalisation: the paper's two-pass fit of one person over K scans.

``personalize(model, scans)`` finds one identity ``θ``, one expression ``ψ_k`` and one
rigid pose per scan, and per-vertex offsets ``U*`` (along the normals) shared by all scans,
minimising

    E = λ Σ_k E_d(M_k) + γ Σ_k Φ(L U*) + priors,   M_k = M(θ, ψ_k) + U*

in two passes: (1) over ``θ, ψ_1..ψ_K`` and the poses with ``U* = 0``; (2) over
``ψ_1..ψ_K``, ``U*`` and the poses with the pass-1 ``θ`` (``pass2_identity`` frees it), on
a subdivided model so ``U*`` can hold detail finer than the model mesh. Each outer
iteration refreshes the correspondences (model to scan as point-to-plane rows, plus the
scan-to-model pull that closes gaps the model has, such as parted lips, and the landmark
anchor) and takes the exact joint Gauss–Newton step of :mod:`facefit.fitting.joint` in the
coefficients and every pose; pass 2 first solves ``U*`` on the same correspondences
(:func:`facefit.fitting.joint.normal_offset_step`). The semantic priors are those of
:mod:`facefit.fitting.priors`; the plausibility checks those of :mod:`facefit.fitting.checks`.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Sequence
from os import PathLike
from pathlib import Path

import numpy as np

from facefit._options import KeywordOptions
from facefit._threads import single_threaded_blas
from facefit.errors import FittingError, InvalidInputError
from facefit.fitting.checks import (
    check_face_overlap,
    check_face_shape,
    check_landmarks_on_scan,
    check_scan_size,
    fit_warnings,
)
from facefit.fitting.correspondences import (
    DEFAULT_EXCLUDED_REGIONS,
    Correspondences,
    CoverageSamples,
    candidate_mask,
    coverage_faces,
    find_correspondences,
    find_coverage_targets,
    mean_vertex_area,
)
from facefit.fitting.energies import charbonnier_weights, detail_operator
from facefit.fitting.frame_fit import FrameFitter, FrameSettings, best_start
from facefit.fitting.initialization import automatic_poses, landmark_pose
from facefit.fitting.joint import (
    JointPriors,
    ScanData,
    joint_energy,
    joint_step,
    normal_offset_step,
)
from facefit.fitting.metrics import (
    distance_summary,
    fit_to_scan_distances,
    scan_to_fit_distances,
)
from facefit.fitting.priors import (
    DEFAULT_FROZEN_EXPRESSIONS,
    exclusive_pairs,
    exclusive_pins,
    expression_precision,
    expression_sparsity,
    frozen_mask,
)
from facefit.fitting.solver import CoefficientBounds, Jacobians
from facefit.geometry.alignment import (
    landmark_rows,
    read_landmarks,
)
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.scan import Scan, load_scan, vertex_normals
from facefit.geometry.subdivision import repeated_midpoint_subdivision
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str, int, int], None]

#: How far the fit may move a scan's pose scale from its initial alignment (a factor).
SCALE_FREEDOM = 1.25

#: Iterations of the pose-and-expression fit that judges each automatic-alignment candidate.
START_ITERATIONS = 10

#: A scan whose pass-1 median distance exceeds this multiple of the others' is re-aligned.
STRAGGLER_FACTOR = 1.4

#: Margin (mm) around the model's covered region within which scan points are sampled for
#: the scan-to-model term: room for the fit to grow where the model falls short.
COVERAGE_MARGIN_MM = 15.0

@dataclasses.dataclass(frozen=True)
class PersonalizeOptions(KeywordOptions):
    """Options of :func:`personalize`; every default works on the bench data untuned.

    Attributes
    ----------
    pass1_iterations, pass2_iterations : int
        Outer iterations (correspondences + IRLS refresh) of each pass.
    unanchored_iterations : int
        Pass-1 iterations, instead of ``pass1_iterations``, when a scan has no landmarks:
        without an anchor the face settles into place more slowly (measured on the exact
        bench without landmarks: vertex error 0.80 / 0.63 / 0.60 mm after 10 / 20 / 30
        iterations; with landmarks 10 already gives what 30 does).
    subdivide : int
        Midpoint-subdivision levels applied to the model before pass 2, so ``U*`` can hold
        detail finer than the model mesh. The personalised model has the finer mesh.
    data_weight : float
        λ, per mm² of squared distance and per model vertex.
    regularizer_weight : float
        γ, the weight of the Charbonnier Laplacian detail term.
    charbonnier_epsilon : float
        ε of ``Φ(x) = sqrt(‖x‖² + ε²)`` in mm of detail deviation: below it the penalty is
        quadratic (smooth), above it grows linearly (creases and wrinkles stay sharp).
    identity_prior_weight, expression_prior_weight : float
        Weights of ``Σ (θ_i/σ_i)²`` and of ``Σ ψ_j²`` (plus ``(ψ_j/σ_j)²`` where the model
        gives a σ for expressions).
    offset_weight : float
        μ, the weight of ``‖U*‖²``: keeps ``U*`` at zero where no scan asks for it.
    coverage_weight : float
        Weight of the scan-to-model term, per unit of scan area relative to the model-to-scan
        term: scan points pull their closest point on the model's face and mouth interior,
        which closes the model's parted lips on closed-mouth scans and keeps the fit from
        falling short of the scan. 0 switches it off.
    landmark_weight : float
        Weight of each landmark pair, relative to one model vertex's data term, at the start
        of pass 1; it decays to ``landmark_floor`` times that by the end of pass 1 and
        stays there through pass 2 (landmarks guide, geometry decides, but a weak anchor
        keeps the features where the annotation puts them). Jaw-contour landmarks count
        :data:`CONTOUR_LANDMARK_WEIGHT` as much.
    landmark_floor : float
        See ``landmark_weight``.
    max_distance : tuple of float
        Correspondence distance threshold (mm) at the first and the last iteration of each
        pass, interpolated geometrically; pairs farther apart are outliers (hair,
        shoulders, other objects).
    median_factor : float
        The threshold never falls below this multiple of the median distance, so a poor
        start does not reject every pair.
    max_angle_deg : float
        Pairs whose normals disagree by more are dropped.
    exclude_regions : tuple of str
        Model regions without data correspondences.
    expression_sparsity : float
        ``ℓ`` of the L1 prior ``ℓ Σ_j ψ_kj`` on blendshape weights, per model vertex of the
        data term: a unit is used only where it explains enough of a scan, so a neutral
        face is not "explained" by a dozen small activations (:mod:`facefit.fitting.priors`).
    frozen_expressions : tuple of str
        Expression units held at 0 (fnmatch patterns); by default gaze, which moves no skin
        a scan shows.
    fit_scale : bool
        Estimate a scale per scan besides the rigid pose. Off by default: scans and model
        are in millimetres, the identity carries the person's size, and a free scale would
        trade with it (1 % of scale is 1 mm at the chin).
    pass2_identity : bool
        Let pass 2 refine ``θ`` together with ``U*``. Off by default: wherever ``U*`` can
        stand in for an identity mode along the normals, the identity prior then shrinks
        ``θ`` and ``U*`` takes over, which keeps the surface but slides the face along it
        (features leave their true places); with ``θ`` from pass 1, ``U*`` holds only the
        detail the model cannot express.
    robust_scale : (float, float)
        Scale (mm) of the Cauchy weights ``1 / (1 + (d/c)²)`` on the plane pairs of pass 1,
        annealed from the first to the second value: a person's bumps and dents are detail
        for ``U*``, not evidence for the identity.
    """

    pass1_iterations: int = 10
    unanchored_iterations: int = 25
    pass2_iterations: int = 6
    subdivide: int = 1
    data_weight: float = 1.0
    regularizer_weight: float = 0.5
    charbonnier_epsilon: float = 0.05
    identity_prior_weight: float = 1.0
    expression_prior_weight: float = 1.0
    offset_weight: float = 1e-3
    coverage_weight: float = 1.0
    landmark_weight: float = 20.0
    landmark_floor: float = 0.05
    max_distance: tuple[float, float] = (30.0, 3.0)
    median_factor: float = 3.0
    max_angle_deg: float = 60.0
    exclude_regions: tuple[str, ...] = DEFAULT_EXCLUDED_REGIONS
    expression_sparsity: float = 1.0
    frozen_expressions: tuple[str, ...] = DEFAULT_FROZEN_EXPRESSIONS
    fit_scale: bool = False
    pass2_identity: bool = False
    robust_scale: tuple[float, float] = (3.0, 0.5)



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
        return (pose or self.pose).apply(vertices) / self.scan.to_mm


@dataclasses.dataclass
class PersonalizationResult:
    """What :func:`personalize` returns.

    Attributes
    ----------
    model : FaceModel
        The personalised model: mean ``S + U*``, same bases, identity ``θ`` stored as its
        default identity. Save it with ``result.model.save(path)``.
    identity_model : FaceModel
        The pass-1 identity fit without ``U*`` (the generic model with ``θ₁`` as default).
    identity : (n_id,)
        ``θ`` of pass 2.
    expressions : (K, n_ex)
    poses : list of Similarity
        Model frame → scan frame, one per scan.
    offsets : (N', 3)
        ``U*`` (mm).
    fits : list of ScanFit
    timings : dict
        Seconds per stage.
    options : PersonalizeOptions
    history : list of dict
        One record per outer iteration (pass, threshold, median distances, energy).
    warnings : list of str
        Every scan's warnings (see :attr:`ScanFit.warnings`).
    neutral : int or None
        Index of the scan held at ``ψ = 0`` (the designated neutral), if any.
    """

    model: FaceModel
    identity_model: FaceModel
    identity: np.ndarray
    expressions: np.ndarray
    poses: list[Similarity]
    offsets: np.ndarray
    fits: list[ScanFit]
    timings: dict
    options: PersonalizeOptions
    history: list[dict] = dataclasses.field(default_factory=list)
    warnings: list[str] = dataclasses.field(default_factory=list)
    neutral: int | None = None


@dataclasses.dataclass
class _ScanState:
    """Per-scan working state during the fit."""

    name: str
    scan: Scan
    index: ClosestPoints
    pose: Similarity
    landmarks: np.ndarray | None        # (L, 3) scan frame mm
    landmark_ids: np.ndarray | None     # (L,) model vertex ids
    landmark_weights: np.ndarray | None  # (L,) relative weights
    expression: np.ndarray
    scale_bounds: tuple[float, float] = (0.0, np.inf)
    neutral: bool = False               # a designated neutral: ψ = 0
    last: Correspondences | None = None


def _as_scan(scan: Scan | str | PathLike, units: str) -> Scan:
    return scan if isinstance(scan, Scan) else load_scan(scan, units=units)


def _scan_name(scan: Scan, position: int) -> str:
    return scan.path.stem if scan.path is not None else f"scan{position:02d}"


def _scan_landmarks(scan: Scan, landmarks) -> np.ndarray:
    """Scan landmarks ``(L, 3)`` in mm, in file row order (68 or 51 rows), from a file or
    an array in the scan's units."""
    if isinstance(landmarks, (str, PathLike)):
        return read_landmarks(landmarks) * scan.to_mm
    return np.asarray(landmarks, dtype=np.float64) * scan.to_mm


def _automatic_start(model: FaceModel, scan: Scan, index: ClosestPoints, name: str,
                     options: PersonalizeOptions) -> Similarity:
    """Pose of a scan without landmarks: the alignment's candidates, judged by a fit of the
    model's pose and expression to the scan (:func:`best_start`)."""
    starts = automatic_poses(model, scan, index, name, with_scale=options.fit_scale)
    fitter = FrameFitter(model, FrameSettings(
        exclude_regions=options.exclude_regions, frozen_expressions=options.frozen_expressions,
        expression_sparsity=options.expression_sparsity, fit_scale=options.fit_scale))
    return best_start(fitter, index, scan, starts, iterations=START_ITERATIONS).pose


def _full_landmarks(model: FaceModel, landmarks, k: int, state: _ScanState
                    ) -> np.ndarray | None:
    """Scan ``k``'s given landmarks as ``(68, 3)`` mm, scan frame, NaN where undefined."""
    if landmarks is None or landmarks[k] is None:
        return None
    points = _scan_landmarks(state.scan, landmarks[k])
    full = np.full((68, 3), np.nan)
    full[landmark_rows(len(points))] = points
    return full


def _landmark_residuals(model: FaceModel, fit: ScanFit) -> dict:
    """Distances (mm) between the given landmarks and the fitted model's own, per row."""
    ids = model.landmarks["ibug68"]
    fitted = fit.pose.apply(fit.personalized_vertices[np.maximum(ids, 0)])
    residual = np.linalg.norm(fitted - fit.landmarks, axis=1)
    residual[ids < 0] = np.nan
    defined = np.isfinite(residual)
    inner = defined & (np.arange(68) >= 17)
    return {"median": float(np.median(residual[defined])),
            "inner51_median": float(np.median(residual[inner])) if inner.any() else None,
            "max": float(np.max(residual[defined])),
            "per_landmark": [None if not np.isfinite(r) else round(float(r), 3)
                             for r in residual]}


def _landmark_source(landmarks, scan: Scan, name: str) -> str:
    """How to name a scan's landmarks in a message: their file, else after the scan."""
    if isinstance(landmarks, (str, PathLike)):
        return str(landmarks)
    return f"landmarks of {scan.path or name}"


def _neutral_index(neutral, scans: list[Scan], names: list[str]) -> int | None:
    """The index of the designated neutral scan (see :func:`personalize`), or ``None``."""
    if neutral is None:
        return None
    if isinstance(neutral, (int, np.integer)) and not isinstance(neutral, bool):
        if not 0 <= neutral < len(scans):
            raise InvalidInputError(f"neutral scan index {neutral} is out of range for "
                                    f"{len(scans)} scans")
        return int(neutral)
    if neutral == "auto":
        matches = [k for k, n in enumerate(names) if "neutral" in n.lower()]
        return matches[0] if len(matches) == 1 else None
    wanted = Path(neutral)
    for k, scan in enumerate(scans):
        if scan.path is not None and Path(scan.path).resolve() == wanted.resolve():
            return k
    matches = [k for k, n in enumerate(names) if n in (str(neutral), wanted.stem)]
    if len(matches) == 1:
        return matches[0]
    raise InvalidInputError(f"--neutral {neutral}: not one of the given scans "
                            f"({', '.join(names)})")


#: Relative weight of the 17 jaw-contour landmarks: annotators place them on the visible
#: outline, which slides over the jaw with the view; the inner 51 are surface features.
CONTOUR_LANDMARK_WEIGHT = 0.25


def _landmark_pairs(model: FaceModel, points: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The defined scan landmarks ``(L', 3)``, their model vertex ids ``(L',)`` and their
    relative weights ``(L',)``."""
    if "ibug68" not in model.landmarks:
        raise InvalidInputError(f"landmarks were given but model {model.name!r} has no "
                                f"'ibug68' landmark set")
    rows = landmark_rows(len(points))
    ids = model.landmarks["ibug68"][rows]
    defined = (ids >= 0) & np.all(np.isfinite(points), axis=1)  # inactive .pp points are NaN
    weights = np.where(rows < 17, CONTOUR_LANDMARK_WEIGHT, 1.0)
    return points[defined], ids[defined], weights[defined]


def _merge_targets(weights: np.ndarray, targets: np.ndarray, extra_weights: np.ndarray,
                   extra_targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fold a second set of per-vertex point targets in: weights add, targets average.

    ``Σ w_a‖m − a‖² + w_b‖m − b‖²`` is ``(w_a + w_b)‖m − c‖²`` plus a constant, with ``c``
    the weighted mean, so the data term keeps one target per vertex.
    """
    total = weights + extra_weights
    has = total > 0
    merged = targets.copy()
    merged[has] = ((weights[has, None] * targets[has] + extra_weights[has, None]
                    * extra_targets[has]) / total[has, None])
    return total, merged


def _merge_planes(weights: np.ndarray, normals: np.ndarray, points: np.ndarray,
                  extra_weights: np.ndarray, extra_normals: np.ndarray,
                  extra_points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fold a second set of per-vertex plane pairs in, keeping one plane row per vertex.

    A vertex that has a plane already keeps its normal ``n``: the extra pair becomes
    ``w_b (nᵀ m − nᵀ b)²`` (its pull measured along the same normal), and the two rows are
    one, ``(w_a + w_b)(nᵀ m − e)²`` with ``e`` the weighted mean offset, plus a constant.
    A vertex without one takes the extra pair's normal.
    """
    has = weights > 0
    normals = np.where(has[:, None], normals, extra_normals)
    total = weights + extra_weights
    offset = np.einsum("ij,ij->i", normals, points)
    extra_offset = np.einsum("ij,ij->i", normals, extra_points)
    both = total > 0
    merged = offset.copy()
    merged[both] = (weights[both] * offset[both] + extra_weights[both] * extra_offset[both]
                    ) / total[both]
    # a point on each plane: move the old one along the normal to the merged offset
    points = points + (merged - offset)[:, None] * normals
    points = np.where(has[:, None], points, extra_points)
    return total, normals, points


def _landmark_targets(state: _ScanState, n: int, weight: float):
    """Landmark pairs as per-vertex ``(weights (n,), model-frame targets (n, 3))``."""
    weights = np.zeros(n)
    targets = np.zeros((n, 3))
    if weight > 0 and state.landmarks is not None:
        weights[state.landmark_ids] = weight * state.landmark_weights
        targets[state.landmark_ids] = state.pose.inverse().apply(state.landmarks)
    return weights, targets


def _bounds(model: FaceModel, options: PersonalizeOptions, *, resolution: float = 1.0
            ) -> CoefficientBounds:
    """Coefficient priors and bounds; ``resolution`` (fitted / source vertex count) scales
    the priors with the data term, which sums over vertices, so a subdivided pass weighs
    data against priors as the coarse one does."""
    id_prior, ex_prior = model.identity_prior, model.expression_prior
    id_precision = np.where(np.isfinite(id_prior.sigma),
                            options.identity_prior_weight / id_prior.sigma**2, 0.0)
    ex_precision = expression_precision(model, options.expression_prior_weight)
    upper = ex_prior.upper.copy()
    lower = ex_prior.lower.copy()
    frozen = frozen_mask(model.expression_names, options.frozen_expressions)
    lower[frozen] = upper[frozen] = 0.0
    return CoefficientBounds(resolution * (id_precision + 1e-9), resolution * ex_precision,
                             id_prior.lower, id_prior.upper, lower, upper)


def _geometric(start: float, stop: float, step: int, steps: int) -> float:
    if steps <= 1:
        return stop
    return float(start * (stop / start) ** (step / (steps - 1)))


class _Fitter:
    """One pass of outer iterations over all scans (thin: holds the pass's fixed data)."""

    def __init__(self, model: FaceModel, states: list[_ScanState], options: PersonalizeOptions,
                 progress: ProgressCallback | None, *, subdivide: int = 0):
        # The pass fits ``model`` subdivided; Jacobians and instances are formed on the
        # coarse mesh and lifted (exact for midpoint subdivision, and far cheaper).
        self.source = model
        self.lift = None
        if subdivide:
            model = model.subdivided(subdivide)
            self.lift, faces = repeated_midpoint_subdivision(
                self.source.faces, self.source.n_vertices, subdivide)
            if not np.array_equal(faces, model.faces):
                raise RuntimeError("subdivision operator and subdivided model disagree")
        self.model = model
        self.states = states
        self.options = options
        self.progress = progress
        self.operator = detail_operator(model.mean, model.faces)
        self.candidates = candidate_mask(model, options.exclude_regions)
        self.coverage_faces = coverage_faces(model, self.candidates)
        self.vertex_area = mean_vertex_area(model.mean, self.coverage_faces)
        covered = model.mean[np.unique(self.coverage_faces)]
        self.coverage_box = (covered.min(axis=0) - COVERAGE_MARGIN_MM,
                             covered.max(axis=0) + COVERAGE_MARGIN_MM)
        self.coverage_index = ClosestPoints(model.mean, self.coverage_faces)
        # pivot of the pose steps: the centre of the model's data region
        self.pivot = model.mean[self.candidates].mean(axis=0)
        resolution = model.n_vertices / self.source.n_vertices
        self.bounds = _bounds(self.source, options, resolution=resolution)
        self.sparsity = resolution * expression_sparsity(self.source,
                                                         options.expression_sparsity)
        self.pairs = exclusive_pairs(self.source.expression_names)
        self.directions: np.ndarray | None = None
        self.fixed_identity = False
        self.history: list[dict] = []
        self._constant_jacobians: Jacobians | None = None

    def jacobians(self, identity, expression) -> Jacobians:
        """Jacobians at the given coefficients; computed once when the model is linear."""
        if self._constant_jacobians is not None:
            return self._constant_jacobians
        result = Jacobians(self.source.identity_jacobian(identity, expression),
                           self.source.expression_jacobian(identity, expression), self.lift)
        if self.model.has_constant_jacobians:
            self._constant_jacobians = result
        return result

    def _priors(self, it: int, identity: np.ndarray, expressions: np.ndarray) -> JointPriors:
        """Priors of one step: pinned neutral scans, exclusive pairs, multilinear blocks.

        A designated neutral keeps ``ψ = 0``. Of an exclusive pair active on both sides, the
        weaker unit is pinned to 0 (:func:`exclusive_pins`). A multilinear instance is
        bilinear in ``(θ, ψ)``: a joint Gauss–Newton step overshoots, but with one block
        fixed the instance is exactly linear in the other, so each half-step is an exact
        minimisation; steps alternate between pinning ``ψ`` and ``θ``.
        """
        n_id = len(identity)
        stacked = np.concatenate([identity, expressions.ravel()])
        pinned = np.full(stacked.size, np.nan)
        pins = exclusive_pins(expressions, self.pairs)
        for k, state in enumerate(self.states):
            if state.neutral:
                pins[k] = True
        pinned[n_id:] = np.where(pins.ravel(), 0.0, np.nan)
        if self.fixed_identity:
            pinned[:n_id] = identity
        if not self.model.has_constant_jacobians:
            if it % 2 == 0:
                pinned[n_id:] = stacked[n_id:]   # identity step: expressions pinned
            else:
                pinned[:n_id] = stacked[:n_id]   # expression step: identity pinned
        bounds = dataclasses.replace(self.bounds, pinned=pinned)
        scale_bounds = [s.scale_bounds for s in self.states]
        return JointPriors(bounds, self.sparsity, with_scale=self.options.fit_scale,
                           scale_bounds=scale_bounds)

    def instance(self, identity, expression, offsets):
        m = self.source.instance(identity, expression)
        if self.lift is not None:
            m = self.lift @ m
        return m if offsets is None else m + offsets

    def scan_data(self, state: _ScanState, samples: CoverageSamples, identity: np.ndarray,
                  offsets: np.ndarray | None, *, max_distance: float,
                  landmark_weight: float, robust_scale: float | None = None) -> ScanData:
        """Correspondences of one scan at the current point, as the joint step's data."""
        o = self.options
        m = self.instance(identity, state.expression, offsets)
        normals = vertex_normals(m, self.model.faces)
        corr = find_correspondences(
            m, normals, state.pose, state.index, candidates=self.candidates,
            max_distance=max_distance, median_factor=o.median_factor,
            max_angle_deg=o.max_angle_deg, unsigned_normals=state.scan.is_point_cloud)
        state.last = corr
        if corr.n_accepted < 0.02 * self.candidates.sum() + 10:
            raise FittingError(
                f"{state.scan.path or state.name}: only {corr.n_accepted} model vertices "
                f"found the scan within {corr.threshold:.1f} mm; the scan does not look like "
                f"a face that overlaps the model (check its units and pose)")
        # the paper's plane branch is a distance to the scan surface: a point-to-plane row
        plane = corr.use_plane & np.any(corr.normals != 0, axis=1)
        robust = 1.0
        if robust_scale is not None:
            # Cauchy IRLS weights: detail the model cannot express (a person's bumps and
            # dents, hair, noise) must not bend the coefficients; U* takes it in pass 2
            robust = 1.0 / (1.0 + (np.where(np.isfinite(corr.distance), corr.distance, 0.0)
                                   / robust_scale) ** 2)
        plane_weights = np.where(plane, corr.weights * robust, 0.0)
        plane_normals = np.where(plane[:, None], corr.normals, 0.0)
        plane_points = corr.targets
        if o.coverage_weight > 0:
            cover = find_coverage_targets(
                self.coverage_index.moved(m), state.pose, samples,
                weight=o.coverage_weight * samples.area / self.vertex_area,
                max_distance=corr.threshold, max_angle_deg=o.max_angle_deg,
                unsigned_normals=state.scan.is_point_cloud)
            plane_weights, plane_normals, plane_points = _merge_planes(
                plane_weights, plane_normals, plane_points, cover.weights, cover.normals,
                cover.targets)
        point_weights = np.where(plane, 0.0, corr.weights)
        point_weights, point_targets = _merge_targets(
            point_weights, corr.targets, *_landmark_targets(state, len(m), landmark_weight))
        return ScanData(
            instance=m, jacobians=self.jacobians(identity, state.expression),
            point_weights=o.data_weight * point_weights, point_targets=point_targets,
            plane_weights=o.data_weight * plane_weights, plane_normals=plane_normals,
            plane_points=plane_points, centre=self.pivot)

    def run(self, identity: np.ndarray, offsets: np.ndarray | None, *, iterations: int,
            landmark_schedule: Callable[[int], float], label: str):
        """Outer iterations; with ``offsets`` (``(N,)`` along :attr:`directions`) also ``U*``.

        Returns ``(identity, offsets)``.
        """
        o = self.options
        # drawn for the poses at the start of the run (a re-aligned scan gets new samples)
        coverage = [CoverageSamples.from_scan(s.scan, s.pose, self.coverage_box)
                    for s in self.states]
        for it in range(iterations):
            max_distance = _geometric(*o.max_distance, it, iterations)
            lm_weight = landmark_schedule(it)
            robust = None if offsets is not None else _geometric(
                *o.robust_scale, it, iterations)
            data = [self.scan_data(state, samples, identity, self._offsets(offsets),
                                   max_distance=max_distance, landmark_weight=lm_weight,
                                   robust_scale=robust)
                    for state, samples in zip(self.states, coverage, strict=True)]
            if offsets is not None:
                # U* first, on the same correspondences; the joint step then sees it
                # IRLS weights of Φ(L U*), once per scan as in the paper's Σ_k
                detail = self.operator @ self._offsets(offsets)
                omega = len(data) * 0.5 * o.regularizer_weight * charbonnier_weights(
                    detail, o.charbonnier_epsilon)
                new = normal_offset_step(data, self.operator, self.directions, offsets,
                                         regularizer_weights=omega,
                                         offset_weight=o.offset_weight)
                change = (new - offsets)[:, None] * self.directions
                for d in data:
                    d.instance = d.instance + change
                offsets = new
            current = np.stack([s.expression for s in self.states])
            priors = self._priors(it, identity, current)
            energy = joint_energy(data, priors, identity, current)
            step = joint_step(data, priors, identity, current, [s.pose for s in self.states])
            if not (np.all(np.isfinite(step.identity)) and np.all(np.isfinite(
                    step.expressions)) and all(np.all(np.isfinite(m.matrix))
                                               for m in step.motions)):
                # only degenerate input gets here (e.g. scans of coincident points)
                raise FittingError(
                    f"{', '.join(str(s.scan.path or s.name) for s in self.states)}: the fit "
                    f"diverged ({label}, iteration {it + 1}); the scans do not constrain the "
                    f"model — check that they are faces in the given units")
            identity = step.identity
            for state, psi, motion in zip(self.states, step.expressions, step.motions,
                                          strict=True):
                state.expression = psi
                state.pose = state.pose.compose(motion)
            record = {
                "pass": label, "iteration": it + 1, "threshold_mm": max_distance,
                "energy": energy,
                "median_distance_mm": [float(np.median(s.last.distance[s.last.weights > 0]))
                                       for s in self.states],
                "accepted": [s.last.n_accepted for s in self.states],
            }
            self.history.append(record)
            log.debug("%s iteration %d: median %s mm", label, it + 1,
                      ", ".join(f"{d:.3f}" for d in record["median_distance_mm"]))
            if self.progress:
                self.progress(label, it + 1, iterations)
        return identity, offsets

    def _offsets(self, offsets: np.ndarray | None) -> np.ndarray | None:
        """``U*`` ``(N, 3)`` from the scalar offsets along :attr:`directions`."""
        return None if offsets is None else offsets[:, None] * self.directions


def _realign_stragglers(model: FaceModel, states: list[_ScanState], identity: np.ndarray,
                        candidates: np.ndarray, options: PersonalizeOptions) -> bool:
    """Re-align, with the person's fitted head, scans that fit far worse than the others.

    One person's scans should all fit about equally well after pass 1; a scan whose median
    distance is more than ``STRAGGLER_FACTOR`` times the others' was most likely aligned to
    the wrong part of the head. Its automatic alignment is repeated against the fitted
    identity, which resembles the scan far more than the mean did, and kept when it fits
    better. Scans with landmarks are never re-aligned. Returns whether any pose changed.
    """
    # over all unmasked vertices, matched or not: a misaligned scan leaves many unmatched
    medians = np.array([np.median(s.last.distance[candidates]) for s in states])  # finite
    log.debug("pass-1 medians over all unmasked vertices: %s", np.round(medians, 2))
    if len(states) < 2:
        return False
    typical = float(np.median(medians))
    person = model.with_mean(model.mean, identity=identity)
    changed = False
    for state, median in zip(states, medians, strict=True):
        if state.landmarks is not None or median <= STRAGGLER_FACTOR * typical:
            continue
        pose = _automatic_start(person, state.scan, state.index, state.name, options)
        m = person.instance()
        corr = find_correspondences(m, vertex_normals(m, model.faces), pose, state.index,
                                    candidates=candidates,
                                    max_distance=5.0)
        new_median = float(np.median(corr.distance[corr.weights > 0]))
        log.info("%s: fit %.2f mm vs %.2f mm typical; re-aligned to the fitted head: %.2f mm",
                 state.name, median, typical, new_median)
        if new_median < median:
            state.pose = pose
            state.expression = model.expression_vector()
            state.scale_bounds = (pose.scale / SCALE_FREEDOM, pose.scale * SCALE_FREEDOM)
            changed = True
    return changed


def _check_overlap(model: FaceModel, fitter: _Fitter) -> None:
    """Raise when, after pass 1, a scan covers too little of the model's face."""
    face = _face_candidates(model, fitter.candidates)
    for state in fitter.states:
        covered = float(np.mean(state.last.weights[face] > 0))
        median = float(np.median(state.last.distance[state.last.weights > 0]))
        log.debug("%s: pass 1 covers %.0f%% of the face at a median of %.2f mm", state.name,
                  100 * covered, median)
        check_face_overlap(str(state.scan.path or state.name), state.scan.units, covered,
                           median)


def _face_candidates(model: FaceModel, candidates: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: unmasked vertices of the model's face region (all when it has none)."""
    face = np.zeros(model.n_vertices, dtype=bool)
    face[model.regions.get("face", np.arange(model.n_vertices))] = True
    return face & candidates


@single_threaded_blas
def personalize(model: FaceModel | str | PathLike, scans: Sequence[Scan | str | PathLike],
                landmarks: Sequence | None = None, *, units: str = "auto",
                neutral: int | str | PathLike | None = "auto",
                progress: ProgressCallback | None = None, **options) -> PersonalizationResult:
    """Personalise ``model`` to K scans of one person (two-pass fit).

    Parameters
    ----------
    model : FaceModel or str or path
        The statistical model, or anything :func:`facefit.load_model` accepts.
    scans : sequence of Scan or path
        K ≥ 1 scans of one person in any expressions, poses and units.
    landmarks : sequence, optional
        Per scan: ``None``, a landmark file (``.txt``/``.npy``/``.pp``) or an ``(L, 3)``
        array in that scan's frame and units (68 iBUG or the inner 51 rows). Scans without
        landmarks are aligned automatically.
    units : {"auto", "mm", "cm", "m"}
        Units of scan files given as paths.
    neutral : "auto", int, str, path or None
        The scan that shows the person's neutral face, whose expression weights are then
        held at 0 (capture protocols always include one, and it anchors what "no
        expression" means for every other scan): its index, its file (or name), ``"auto"``
        for the scan whose name contains "neutral" (none when no name does, or when several
        do), or ``None``.
    progress : callable, optional
        ``progress(stage, done, total)`` after every outer iteration.
    **options
        Fields of :class:`PersonalizeOptions`.

    Returns
    -------
    PersonalizationResult
    """
    from facefit.models import load_model

    opts = PersonalizeOptions.from_kwargs(**options)
    if not isinstance(model, FaceModel):
        model = load_model(model)
    scans = list(scans)
    if not scans:
        raise InvalidInputError("personalize needs at least one scan, got none")
    if landmarks is not None and len(landmarks) != len(scans):
        raise InvalidInputError(f"got {len(landmarks)} landmark entries for {len(scans)} scans; "
                                f"give one per scan (None where a scan has none)")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    loaded = [_as_scan(s, units) for s in scans]
    timings["load"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    names = [_scan_name(scan, k) for k, scan in enumerate(loaded)]
    neutral_index = _neutral_index(neutral, loaded, names)
    indices = [ClosestPoints.from_scan(scan) for scan in loaded]
    lm_points: list = [None] * len(loaded)
    lm_ids: list = [None] * len(loaded)
    lm_weights: list = [None] * len(loaded)
    poses: list = [None] * len(loaded)
    for k, scan in enumerate(loaded):
        check_scan_size(scan, model, str(scan.path or names[k]))
    for k, scan in enumerate(loaded):
        if progress:
            progress("align", k, len(loaded))
        if landmarks is not None and landmarks[k] is not None:
            points = _scan_landmarks(scan, landmarks[k])
            check_landmarks_on_scan(points, indices[k], _landmark_source(landmarks[k], scan,
                                                                         names[k]))
            lm_points[k], lm_ids[k], lm_weights[k] = _landmark_pairs(model, points)
            poses[k] = landmark_pose(model, points, with_scale=opts.fit_scale)
        else:
            poses[k] = _automatic_start(model, scan, indices[k], names[k], opts)

    # the fit may correct the initial scale, not shrink the model onto a patch of the scan
    states = [_ScanState(names[k], loaded[k], indices[k], poses[k], lm_points[k], lm_ids[k],
                         lm_weights[k], model.expression_vector(),
                         scale_bounds=(poses[k].scale / SCALE_FREEDOM,
                                       poses[k].scale * SCALE_FREEDOM),
                         neutral=k == neutral_index)
              for k in range(len(loaded))]
    timings["align"] = time.perf_counter() - t0

    # Pass 1: identity and expressions on the generic model.
    t0 = time.perf_counter()
    fitter = _Fitter(model, states, opts, progress)
    anchored = all(s.landmarks is not None for s in states)
    n1 = opts.pass1_iterations if anchored else opts.unanchored_iterations

    def landmark_schedule(it: int) -> float:
        return opts.landmark_weight * max(opts.landmark_floor, 1.0 - it / max(n1 - 1, 1))

    identity, _ = fitter.run(model.identity_vector(), None, iterations=n1,
                             landmark_schedule=landmark_schedule, label="pass 1")
    if _realign_stragglers(model, states, identity, fitter.candidates, opts):
        identity, _ = fitter.run(identity, None, iterations=n1,
                                 landmark_schedule=landmark_schedule,
                                 label="pass 1 (realigned)")
    _check_overlap(model, fitter)
    check_face_shape(model, identity, ", ".join(str(s.scan.path or s.name) for s in states))
    identity_1 = identity.copy()
    generic = [(s.pose, s.expression.copy(), model.instance(identity, s.expression))
               for s in states]
    timings["pass1"] = time.perf_counter() - t0

    # Pass 2: jointly with the shared offsets U*, on the (subdivided) model.
    t0 = time.perf_counter()
    fitter2 = _Fitter(model, states, opts, progress, subdivide=opts.subdivide)
    fine = fitter2.model
    resolution = fine.n_vertices / model.n_vertices
    fitter2.fixed_identity = not opts.pass2_identity
    # U* along the normals of the person's fitted neutral (see normal_offset_step)
    fitter2.directions = vertex_normals(fitter2.instance(identity, model.expression_vector(),
                                                         None), fine.faces)
    identity, normal_offsets = fitter2.run(identity, np.zeros(fine.n_vertices),
                                           iterations=opts.pass2_iterations,
                                           landmark_schedule=lambda it: resolution
                                           * opts.landmark_weight * opts.landmark_floor,
                                           label="pass 2")
    offsets = fitter2._offsets(normal_offsets)
    timings["pass2"] = time.perf_counter() - t0

    personalized = fine.with_mean(fine.mean + offsets, identity=identity, metadata={
        "name": f"{model.name}-personalized", "personalized_from": model.name,
        "scans": [s.name for s in states]})
    identity_model = model.with_mean(model.mean, identity=identity_1, metadata={
        "name": f"{model.name}-identity", "identity_fit_of": model.name,
        "scans": [s.name for s in states]})

    t0 = time.perf_counter()
    fits = []
    warnings: list[str] = []
    face = _face_candidates(model, fitter.candidates)
    for k, (state, (g_pose, g_expr, g_vertices)) in enumerate(zip(states, generic,
                                                                    strict=True)):
        if progress:
            progress("metrics", k, len(states))
        p_vertices = fine.instance(identity, state.expression) + offsets
        fit = ScanFit(state.name, state.scan, state.pose, state.expression.copy(), g_pose,
                      g_expr, g_vertices, p_vertices,
                      landmarks=_full_landmarks(model, landmarks, k, state))
        fit.generic_errors = fit_to_scan_distances(state.index, g_pose.apply(g_vertices),
                                                   fitter.candidates)
        fit.personalized_errors = fit_to_scan_distances(
            state.index, state.pose.apply(p_vertices), fitter2.candidates)
        # like for like: the model's own vertices that both fits put on the scan
        common = (np.isfinite(fit.generic_errors)
                  & np.isfinite(fit.personalized_errors[: model.n_vertices]))
        for label, pose, vertices, faces, errors in (
                ("generic", g_pose, g_vertices, model.faces, fit.generic_errors),
                ("personalized", state.pose, p_vertices, fine.faces,
                 fit.personalized_errors)):
            fit.metrics[label] = {
                "fit_to_scan": distance_summary(errors[: model.n_vertices][common]),
                "scan_to_fit": distance_summary(scan_to_fit_distances(
                    state.scan, pose.apply(vertices), faces)),
            }
        coverage = float(np.mean(np.isfinite(fit.personalized_errors[: model.n_vertices])
                                 [face]))
        fit.metrics["coverage"] = coverage
        landmark_median = None
        if fit.landmarks is not None and "ibug68" in model.landmarks:
            fit.metrics["landmarks"] = _landmark_residuals(model, fit)
            landmark_median = fit.metrics["landmarks"]["median"]
        fit.warnings = fit_warnings(str(state.scan.path or state.name),
                                    fit.metrics["personalized"]["fit_to_scan"]["median"],
                                    coverage, landmark_median)
        for message in fit.warnings:
            log.warning("%s", message)
        warnings.extend(fit.warnings)
        fits.append(fit)
    timings["metrics"] = time.perf_counter() - t0
    return PersonalizationResult(
        model=personalized, identity_model=identity_model, identity=identity,
        expressions=np.stack([s.expression for s in states]),
        poses=[s.pose for s in states], offsets=offsets, fits=fits, timings=timings,
        options=opts, history=fitter.history + fitter2.history, warnings=warnings,
        neutral=neutral_index)
