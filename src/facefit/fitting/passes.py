"""One pass of personalisation: outer iterations over all scans of one person.

:class:`PassFitter` holds what a pass keeps fixed (the fitted mesh, its detail operator and
data mask, the priors and bounds, the scan-to-model sampling box) and runs the outer
iterations of :func:`facefit.fitting.personalize.personalize`: each one refreshes every
scan's correspondences (model-to-scan point-to-plane rows, the scan-to-model pull folded
into the same rows, landmark point pairs) and takes the joint Gauss–Newton step of
:mod:`facefit.fitting.joint` in the coefficients and every pose; with offsets, ``U*``
(:func:`facefit.fitting.joint.normal_offset_step`) first. ``options`` are the
:class:`facefit.fitting.personalize_options.PersonalizeOptions` of the run. The scans'
correspondences, independent of each other, are found in worker processes forked once per
pass (:class:`facefit._parallel.ForkedPool`).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from facefit._parallel import ForkedPool, fork_map
from facefit.errors import FittingError
from facefit.fitting.correspondences import (
    Correspondences,
    CoverageSamples,
    annealed,
    candidate_mask,
    coverage_faces,
    find_correspondences,
    find_coverage_targets,
    fold_point_pairs,
    inner_lip_vertices,
    mean_vertex_area,
)
from facefit.fitting.energies import charbonnier_weights, detail_operator
from facefit.fitting.joint import (
    JointPriors,
    ScanData,
    joint_energy,
    joint_step,
    normal_offset_step,
)
from facefit.fitting.priors import (
    exclusive_pairs,
    exclusive_pins,
    expression_bounds,
    expression_precision,
    expression_sparsity,
)
from facefit.fitting.solver import CoefficientBounds, Jacobians
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.scan import Scan
from facefit.geometry.subdivision import repeated_midpoint_subdivision
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel

if TYPE_CHECKING:
    from facefit.fitting.personalize_options import PersonalizeOptions
    from facefit.video.scan_landmarks import ScanLandmarks

log = logging.getLogger(__name__)

ProgressCallback = Callable[[str, int, int], None]


#: Margin (mm) around the model's covered region within which scan points are sampled for
#: the scan-to-model term: room for the fit to grow where the model falls short.
COVERAGE_MARGIN_MM = 15.0


@dataclasses.dataclass
class ScanState:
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
    auto_landmarks: ScanLandmarks | None = None  # detected, for a scan without landmarks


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


def _landmark_targets(state: ScanState, n: int, weight: float):
    """Landmark pairs as per-vertex ``(weights (n,), model-frame targets (n, 3))``."""
    weights = np.zeros(n)
    targets = np.zeros((n, 3))
    if weight > 0 and state.landmarks is not None:
        weights[state.landmark_ids] = weight * state.landmark_weights
        targets[state.landmark_ids] = state.pose.inverse().apply(state.landmarks)
    return weights, targets


#: Scale (mm) of the Cauchy weights on automatic landmark pairs: MediaPipe's points are
#: 2.8 mm (median) and 6 mm (p90) from where they belong on the exact bench, now and then 15.
AUTO_LANDMARK_SCALE_MM = 5.0


def _auto_landmark_targets(state: ScanState, instance: np.ndarray, weight: float):
    """Automatic landmark pairs as per-vertex ``(weights (n,), model-frame targets (n, 3))``:
    each pair pulls its model point (on a triangle, folded onto the corners by
    :func:`fold_point_pairs`) towards the detected scan point, robustly."""
    marks = state.auto_landmarks
    if weight <= 0 or marks is None:
        return np.zeros(len(instance)), np.zeros((len(instance), 3))
    model_points = np.einsum("lc,lcd->ld", marks.barycentric, instance[marks.triangles])
    residuals = state.pose.inverse().apply(marks.points) - model_points
    robust = 1.0 / (1.0 + np.einsum("ij,ij->i", residuals, residuals)
                    / AUTO_LANDMARK_SCALE_MM ** 2)
    return fold_point_pairs(instance, marks.triangles, marks.barycentric,
                            weight * marks.weights * robust, residuals)


def coefficient_bounds(model: FaceModel, options: PersonalizeOptions, *, resolution: float = 1.0
                       ) -> CoefficientBounds:
    """Coefficient priors and bounds; ``resolution`` (fitted / source vertex count) scales
    the priors with the data term, which sums over vertices, so a subdivided pass weighs
    data against priors as the coarse one does."""
    id_prior = model.identity_prior
    id_precision = np.where(np.isfinite(id_prior.sigma),
                            options.identity_prior_weight / id_prior.sigma**2, 0.0)
    ex_precision = expression_precision(model, options.expression_prior_weight)
    lower, upper = expression_bounds(model, options.frozen_expressions)
    return CoefficientBounds(resolution * (id_precision + 1e-9), resolution * ex_precision,
                             id_prior.lower, id_prior.upper, lower, upper)


class PassFitter:
    """One pass of outer iterations over all scans (thin: holds the pass's fixed data)."""

    def __init__(self, model: FaceModel, states: list[ScanState], options: PersonalizeOptions,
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
        self.bounds = coefficient_bounds(self.source, options, resolution=resolution)
        self.sparsity = resolution * expression_sparsity(self.source,
                                                         options.expression_sparsity)
        self.pairs = exclusive_pairs(self.source.expression_names)
        self.directions: np.ndarray | None = None
        self.fixed_identity = False
        #: Cauchy-weigh the plane pairs (``options.robust_scale``): while the identity is
        #: free, so that what the model cannot express does not bend it; pass 2, whose
        #: ``U*`` is to take exactly that detail, switches it off.
        self.robust = True
        #: Worker processes for the scans' correspondences (None: ``$FACEFIT_JOBS``, else
        #: one per core; see :class:`facefit._parallel.ForkedPool`).
        self.jobs: int | None = None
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

    def scan_data(self, state: ScanState, samples: CoverageSamples, identity: np.ndarray,
                  offsets: np.ndarray | None, *, max_distance: float,
                  landmark_weight: float, auto_landmark_weight: float = 0.0,
                  robust_scale: float | None = None,
                  candidates: np.ndarray | None = None) -> ScanData:
        """Correspondences of one scan at the current point, as the joint step's data
        (model vertices ``candidates``, ``(N,)`` bool, default the pass's)."""
        o = self.options
        m = self.instance(identity, state.expression, offsets)
        normals = vertex_normals(m, self.model.faces)
        corr = find_correspondences(
            m, normals, state.pose, state.index,
            candidates=self.candidates if candidates is None else candidates,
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
                # signed even for a point cloud (whose normals face away from its centre):
                # compared up to sign, the neck's points below a cloud's chin pulled the
                # model's chin down by 5+ mm (dperson021_0 as .xyz: vertex p95 7.2 mm;
                # signed 1.7 mm, as the mesh)
                unsigned_normals=False)
            plane_weights, plane_normals, plane_points = _merge_planes(
                plane_weights, plane_normals, plane_points, cover.weights, cover.normals,
                cover.targets)
        point_weights = np.where(plane, 0.0, corr.weights)
        point_weights, point_targets = _merge_targets(
            point_weights, corr.targets, *_landmark_targets(state, len(m), landmark_weight))
        point_weights, point_targets = _merge_targets(
            point_weights, point_targets,
            *_auto_landmark_targets(state, m, auto_landmark_weight))
        return ScanData(
            instance=m, jacobians=self.jacobians(identity, state.expression),
            point_weights=o.data_weight * point_weights, point_targets=point_targets,
            plane_weights=o.data_weight * plane_weights, plane_normals=plane_normals,
            plane_points=plane_points, centre=self.pivot)

    def run(self, identity: np.ndarray, offsets: np.ndarray | None, *, iterations: int,
            landmark_schedule: Callable[[int], float], label: str,
            auto_landmark_schedule: Callable[[int], float] | None = None):
        """Outer iterations; with ``offsets`` (``(N,)`` along :attr:`directions`) also ``U*``.

        Returns ``(identity, offsets)``.
        """
        # drawn for the poses at the start of the run (a re-aligned scan gets new samples)
        coverage = [CoverageSamples.from_scan(s.scan, s.pose, self.coverage_box)
                    for s in self.states]
        # the scans' correspondences are independent: workers forked now (inheriting the
        # pass, its scans and their indices) find them for one scan each at a time
        pool = ForkedPool(functools.partial(self._scan_task, coverage), self.jobs,
                          tasks=len(self.states))
        with pool:
            return self._run(pool, identity, offsets, iterations=iterations,
                             landmark_schedule=landmark_schedule, label=label,
                             auto_landmark_schedule=auto_landmark_schedule)

    def _scan_task(self, coverage: list[CoverageSamples], task: tuple
                   ) -> tuple[ScanData, Correspondences]:
        """One scan's :meth:`scan_data` for ``task`` = ``(k, identity, offsets, pose,
        expression, keywords)``; without Jacobians (the caller has them), with the
        correspondences (its ``state.last``)."""
        k, identity, offsets, pose, expression, keywords = task
        state = dataclasses.replace(self.states[k], pose=pose, expression=expression)
        data = self.scan_data(state, coverage[k], identity, self._offsets(offsets), **keywords)
        data.jacobians = None
        return data, state.last

    def _run(self, pool: ForkedPool, identity: np.ndarray, offsets: np.ndarray | None, *,
             iterations: int, landmark_schedule: Callable[[int], float], label: str,
             auto_landmark_schedule: Callable[[int], float] | None = None):
        """The outer iterations of :meth:`run`, the scans' correspondences from ``pool``."""
        o = self.options
        for it in range(iterations):
            max_distance = annealed(*o.max_distance, it, iterations)
            keywords = {"max_distance": max_distance, "landmark_weight": landmark_schedule(it),
                        "auto_landmark_weight": auto_landmark_schedule(it)
                        if auto_landmark_schedule else 0.0,
                        "robust_scale": annealed(*o.robust_scale, it, iterations)
                        if self.robust else None}
            found = pool.map([(k, identity, offsets, state.pose, state.expression, keywords)
                              for k, state in enumerate(self.states)])
            data = []
            for state, (scan_data, correspondences) in zip(self.states, found, strict=True):
                state.last = correspondences
                scan_data.jacobians = self.jacobians(identity, state.expression)
                data.append(scan_data)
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

    def residual_fields(self, identity: np.ndarray, offsets: np.ndarray, scans: list[int], *,
                        landmark_weight: float, max_distance: float,
                        updates: int = 1) -> np.ndarray:
        """For the states ``scans`` (indices), what the fit still misses: ``(K, N)`` offsets
        (mm) along :attr:`directions` that would fit each scan alone on top of the current
        fit (``offsets``, ``(N,)``, included), under a smooth (quadratic Laplacian) prior.

        Correspondences within ``max_distance`` (mm; never below the pass's final
        threshold), with the pass's normal and border checks, found ``updates`` times:
        each time on the fit plus the field so far, as an ICP does (a surface several mm
        away is not reached in one step, whose closest points are not yet its own). The
        inner lips (:func:`facefit.fitting.correspondences.inner_lip_vertices`) have data
        here, masked as they are in the fit: ICT's open mouths with landmarks 0.38 / 0.50 /
        0.43 → 0.35 / 0.48 / 0.41 mm RMS (person011_0 / _1 / _2).
        """
        o = self.options
        n = self.model.n_vertices
        candidates = self.candidates.copy()
        candidates[inner_lip_vertices(self.model)] = True
        # the Charbonnier weight at zero detail: the quadratic, smoothest limit
        omega = 0.5 * o.regularizer_weight * charbonnier_weights(np.zeros((n, 3)),
                                                                 o.charbonnier_epsilon)

        def field(k: int) -> np.ndarray:
            state = dataclasses.replace(self.states[k])  # its `last` stays the pass's
            samples = CoverageSamples.from_scan(state.scan, state.pose, self.coverage_box)
            found = np.zeros(n)
            for _ in range(updates):
                data = self.scan_data(state, samples, identity, self._offsets(offsets + found),
                                      max_distance=max(max_distance, o.max_distance[1]),
                                      landmark_weight=landmark_weight, candidates=candidates)
                found = normal_offset_step([data], self.operator, self.directions, found,
                                           regularizer_weights=omega,
                                           offset_weight=o.offset_weight)
            return found

        return np.stack(fork_map(field, scans, jobs=self.jobs))

    def _offsets(self, offsets: np.ndarray | None) -> np.ndarray | None:
        """``U*`` ``(N, 3)`` from the scalar offsets along :attr:`directions`."""
        return None if offsets is None else offsets[:, None] * self.directions


def refined_identity(model: FaceModel, states: list[ScanState], identity: np.ndarray,
                     opts: PersonalizeOptions, *, progress: ProgressCallback | None = None,
                     jobs: int | None = None) -> tuple[np.ndarray, list[dict]]:
    """The identity after pass 1, refined jointly with a smooth ``U*`` that is then dropped
    (``opts.refinement_*``; see :class:`facefit.fitting.personalize_options.PersonalizeOptions`).

    Parameters
    ----------
    model : FaceModel
        The coarse model pass 1 fitted.
    states : list of ScanState
        Pass 1's scans; their expressions and poses are refined in place.
    identity : (n_id,)
        Pass 1's ``θ``.

    Returns
    -------
    identity : (n_id,)
    history : list of dict
        One record per iteration, labelled ``"refinement"``.
    """
    refiner = PassFitter(model, states, dataclasses.replace(
        opts, regularizer_weight=opts.refinement_regularizer,
        offset_weight=opts.refinement_offset_weight), progress)
    refiner.jobs = jobs
    refiner.directions = vertex_normals(model.instance(identity, model.expression_vector()),
                                        model.faces)
    weight = opts.landmark_weight * opts.refinement_landmark_weight
    identity, _ = refiner.run(identity, np.zeros(model.n_vertices),
                              iterations=opts.refinement_iterations,
                              landmark_schedule=lambda it: weight, label="refinement")
    return identity, refiner.history
