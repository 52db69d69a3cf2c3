"""Pose and expression of one scan or frame with the identity fixed.

:class:`FrameFitter` holds what does not change from frame to frame (the identity part of
the instance, the expression Jacobian, the priors, an even subset of the face vertices that
carries the data) and fits a frame by joint point-to-plane Gauss–Newton in the rigid pose
and the expression weights, under the bounds and the semantic priors of
:mod:`facefit.fitting.priors`. Tracking uses it for every frame; the automatic alignment
uses it to judge its candidate poses (:func:`best_start`), since a real fit tells a face
from the same face upside down far better than the search's own score.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp

from facefit.fitting.bounded_qp import solve_bounded_quadratic
from facefit.fitting.correspondences import annealed, candidate_mask, find_correspondences
from facefit.fitting.priors import (
    exclusive_pairs,
    exclusive_pins,
    expression_bounds,
    expression_precision,
    expression_sparsity,
)
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity, increment_plane_rows, similarity_increment
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class FrameSettings:
    """What :class:`FrameFitter` needs of the tracking options.

    Attributes
    ----------
    max_vertices : int
        Model vertices carrying the data term (an even subset of the unmasked face).
    max_distance : (float, float)
        Correspondence threshold (mm) at the first and the last iteration of a fit.
    max_angle_deg : float
        Largest accepted angle between model and scan normals.
    exclude_regions : tuple of str
        Model regions without data.
    expression_prior_weight : float
        Weight of the Gaussian prior on ψ (see :func:`expression_precision`).
    expression_sparsity : float
        ``ℓ`` of the L1 prior, per data vertex of the subset.
    frozen_expressions : tuple of str
        Units held at 0 (fnmatch patterns).
    temporal_weight : float
        Weight of ``‖ψ − ψ_previous‖²``.
    fit_scale : bool
        Estimate a scale besides the rigid pose.
    """

    max_vertices: int = 4000
    max_distance: tuple[float, float] = (20.0, 6.0)
    max_angle_deg: float = 60.0
    exclude_regions: tuple[str, ...] = ()
    expression_prior_weight: float = 1.0
    expression_sparsity: float = 1.0
    frozen_expressions: tuple[str, ...] = ()
    temporal_weight: float = 0.0
    fit_scale: bool = False


@dataclasses.dataclass
class FrameResult:
    """Outcome of :meth:`FrameFitter.fit`.

    Attributes
    ----------
    pose : Similarity
        Model frame → frame (mm).
    expression : (n_ex,)
    median : float
        Median distance (mm) of the accepted pairs at the last iteration; ``inf`` when the
        start does not overlap the frame.
    accepted : float
        Fraction of the data subset with an accepted pair.
    """

    pose: Similarity
    expression: np.ndarray
    median: float
    accepted: float

    @property
    def score(self) -> float:
        """Lower is better (ranks starts): the median distance (mm) over the matched
        fraction of the face.

        Divided by the fraction, not by its square (:attr:`doubt`): what one camera sees
        of a face matches half of it, and the square preferred a pose turned 35–42° that
        slid the face over the scan (1.6–1.7 mm on 60–65 %) to the right one (0.7–1.0 mm
        on 38–50 %).
        """
        return self.median / max(self.accepted, 1e-6)

    @property
    def doubt(self) -> float:
        """How far from a close match of the whole face (mm): the median distance over
        the square of the matched fraction. A fit that matches little of the face is
        doubtful however well it ranks (see
        :data:`facefit.fitting.initialization.DOUBTFUL_START_SCORE`)."""
        return self.median / max(self.accepted, 1e-6) ** 2


def data_subset(model: FaceModel, candidates: np.ndarray, max_vertices: int) -> np.ndarray:
    """An even subset ``(S,)`` of the unmasked face vertices for the data term."""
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


class FrameFitter:
    """Fixed data of fitting frames with one identity: instance part, Jacobian, priors.

    Only an even subset of the face vertices carries data; their normals come from the
    one-ring triangles through a precomputed sparse incidence matrix, so a step never
    touches the rest of the mesh.
    """

    def __init__(self, model: FaceModel, settings: FrameSettings):
        self.model = model
        self.settings = settings
        self._sparser: dict[int, FrameFitter] = {}
        neutral = model.expression_vector()
        self.jacobian = np.ascontiguousarray(
            model.expression_jacobian(model.identity, neutral))  # (N, 3, n_ex)
        self._rows = self.jacobian.reshape(-1, self.jacobian.shape[2])  # (3 N, n_ex) view
        # ψ enters linearly for a fixed identity: m(ψ) = base + J ψ, exactly
        self.base = model.instance(model.identity, neutral) - self.jacobian @ neutral
        self.candidates = candidate_mask(model, settings.exclude_regions)
        self.subset = data_subset(model, self.candidates, settings.max_vertices)
        self.sub_base = self.base[self.subset]
        self.sub_jacobian = self.jacobian[self.subset]
        self.sub_candidates = np.ones(len(self.subset), dtype=bool)
        self.precision = expression_precision(model, settings.expression_prior_weight)
        self.sparsity = expression_sparsity(model, settings.expression_sparsity)
        self.lower, self.upper = expression_bounds(model, settings.frozen_expressions)
        self.pairs = exclusive_pairs(model.expression_names)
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
        # the same arrays laid out for matrix-vector products: (3 S, n_ex) rows of the
        # subset's coordinates, and the ring per coordinate (3, R) with (3 R, n_ex) rows
        self._sub_rows = self.sub_jacobian.reshape(-1, self.sub_jacobian.shape[2])  # a view
        self._ring_base_t = np.ascontiguousarray(self.ring_base.T)
        self._ring_rows_t = np.ascontiguousarray(
            self.ring_jacobian.transpose(1, 0, 2)).reshape(-1, self.ring_jacobian.shape[2])
        self._corners = [np.ascontiguousarray(self.ring_faces[:, c]) for c in range(3)]

    def sparser(self, max_vertices: int) -> FrameFitter:
        """The same fitter on a sparser data subset (cheap screening of many starts)."""
        if max_vertices >= len(self.subset):
            return self
        if max_vertices not in self._sparser:
            self._sparser[max_vertices] = FrameFitter(
                self.model, dataclasses.replace(self.settings, max_vertices=max_vertices))
        return self._sparser[max_vertices]

    def instance(self, psi: np.ndarray) -> np.ndarray:
        """The instance ``(N, 3)`` (model frame, mm) for expression weights ``psi``."""
        return self.base + (self._rows @ psi).reshape(-1, 3)

    def subset_points(self, psi: np.ndarray) -> np.ndarray:
        """The data subset's vertices ``(S, 3)`` (model frame, mm) for expression ``psi``."""
        return self.sub_base + (self._sub_rows @ psi).reshape(-1, 3)

    def subset_normals(self, psi: np.ndarray) -> np.ndarray:
        """Area-weighted unit normals ``(S, 3)`` of the data subset for expression ``psi``."""
        x, y, z = self._ring_base_t + (self._ring_rows_t @ psi).reshape(3, -1)
        i, j, k = self._corners
        ax, ay, az = x[j] - x[i], y[j] - y[i], z[j] - z[i]
        bx, by, bz = x[k] - x[i], y[k] - y[i], z[k] - z[i]
        # the face cross products (F, 3), per coordinate, summed onto the subset
        cross = np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])
        n = self.incidence @ cross.T
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    @staticmethod
    def _rigid_move(step: np.ndarray, offset: np.ndarray) -> float:
        """An upper bound (mm) of how far a step's motion moves the matched points
        ``offset`` ``(M, 3)`` (from the centre of the motion): the rotation ``step[:3]``
        at the farthest of them, the translation ``step[3:6]`` and a scale change."""
        reach = float(np.sqrt(np.einsum("ij,ij->i", offset, offset).max()))
        move = np.linalg.norm(step[:3]) * reach + np.linalg.norm(step[3:6])
        return float(move + (abs(step[6]) * reach if len(step) == 7 else 0.0))

    def fit(self, index: ClosestPoints, scan: Scan, pose: Similarity, psi: np.ndarray,
            previous: np.ndarray | None, iterations: int, *,
            settle_mm: float = 0.0) -> FrameResult:
        """Joint Gauss–Newton on (pose increment, ψ), point-to-plane, bounded ψ.

        Each iteration linearises ``P(m(ψ))`` around the current pose with a small motion
        ``U(y) = (1 + σ) R(ω)(y − c) + c + τ`` about the centroid ``c`` of the matched
        points (``σ = 0`` unless ``fit_scale``) and solves for ``(ω, τ, [σ,] ψ)`` at once;
        alternating ψ and pose steps converge far more slowly along a moving face. Of an
        exclusive pair active on both sides after a step, the weaker is pinned to 0 for the
        following steps.

        The correspondence threshold is annealed over ``iterations``. With ``settle_mm`` > 0
        (a warm start), a step whose motion moves no matched point by ``settle_mm`` or more
        (an upper bound, mm) skips the rest of the schedule: one last iteration at the
        final threshold follows. ψ is solved afresh, exactly, in every iteration; what
        takes iterations is the pose and its correspondences. A fit that starts where it
        belongs takes two iterations, one that has to catch up up to ``iterations``.
        """
        s = self.settings
        k = self.sub_jacobian.shape[2]
        q = 7 if s.fit_scale else 6
        median, accepted = np.inf, 0.0
        prior = np.r_[np.full(q, 1e-6), self.precision]
        linear = np.r_[np.zeros(q), 0.5 * self.sparsity]
        lower = np.r_[np.full(q, -np.inf), self.lower]
        upper = np.r_[np.full(q, np.inf), self.upper]
        psi = np.clip(psi, self.lower, self.upper)
        stage = 0  # of the threshold schedule: one per iteration unless the fit settles
        for _ in range(iterations):
            normals = self.subset_normals(psi)
            points = self.subset_points(psi)
            max_distance = annealed(*s.max_distance, stage, iterations)
            corr = find_correspondences(points, normals, pose, index,
                                        candidates=self.sub_candidates,
                                        max_distance=max_distance,
                                        max_angle_deg=s.max_angle_deg,
                                        unsigned_normals=scan.is_point_cloud)
            ok = corr.weights > 0
            if corr.n_accepted < 20:  # this start does not overlap the frame
                return FrameResult(pose, psi, np.inf, 0.0)
            median = float(np.median(corr.distance[ok]))
            accepted = corr.n_accepted / len(self.subset)
            rotation, scale = pose.rotation, pose.scale
            moved = pose.apply(points[ok])
            n = corr.normals[ok] @ rotation.T      # scan normals, scan frame
            centre = moved.mean(axis=0)
            offset = moved - centre
            # ψ's columns nᵀ s R J = s (Rᵀ n)ᵀ J, with Rᵀ n the model-frame normals
            columns = [increment_plane_rows(offset, n, with_scale=s.fit_scale),
                       scale * np.einsum("id,idk->ik", corr.normals, self.sub_jacobian)[ok]]
            rows = np.concatenate(columns, axis=1)
            rhs = np.einsum("ij,ij->i", n, corr.scan_targets[ok]
                            - (scale * self.sub_base[ok] @ rotation.T + pose.translation))
            hessian = rows.T @ rows
            gradient = rows.T @ rhs - linear
            hessian[np.diag_indices_from(hessian)] += prior
            if previous is not None and s.temporal_weight > 0:
                hessian[q + np.arange(k), q + np.arange(k)] += s.temporal_weight
                gradient[q:] += s.temporal_weight * previous
            pinned = exclusive_pins(psi[None], self.pairs)[0]
            step_upper = upper.copy()
            step_upper[q:][pinned] = 0.0
            step_upper = np.maximum(step_upper, lower)
            # the units at a bound now are the solver's first guess (the same solution,
            # in fewer dense solves: from one frame to the next few units change sides)
            free = np.zeros(q, dtype=bool)
            guess = (np.r_[free, psi <= lower[q:]], np.r_[free, psi >= step_upper[q:]])
            step = solve_bounded_quadratic(hessian, gradient, lower, step_upper, active=guess)
            settled = settle_mm > 0 and stage < iterations - 1 and \
                self._rigid_move(step[:q], offset) < settle_mm
            psi = step[q:]
            # the increment acts in the frame's coordinates, about the matched points
            pose = similarity_increment(step[:q], centre).compose(pose)
            if stage == iterations - 1:
                break
            stage = iterations - 1 if settled else stage + 1
        return FrameResult(pose, psi, median, accepted)


#: Iterations and data vertices of the short fit every candidate start gets first.
SCREEN_ITERATIONS = 6
SCREEN_VERTICES = 800
#: Candidates fitted to the end after the screening.
FINALISTS = 3


#: Expression starts (unit: weight) tried from the best pose of a fresh start besides the
#: neutral one: started closed, a fit of an open-mouth scan can settle with the lips rolled
#: in and the chin's skin on the scan's lower lip (ICT person011_0's open scan tracked with
#: its personalised model: median 0.30 mm, lips 17 mm from MediaPipe's; started at jawOpen
#: 0.3 or 0.6: 0.10 mm, lips 4.4 mm; the closed-mouth held-out scans keep their fits).
EXPRESSION_STARTS = ({"jawOpen": 0.3},)
#: An expression start replaces the neutral one's fit only when its score is below this
#: fraction of it: 0.31 on that open scan; 0.98 on ICT person011_0's held-out test0, whose
#: fit from the open start is worse against the truth (RMS 0.73 → 0.77 mm).
EXPRESSION_START_MARGIN = 0.8


def best_start(fitter: FrameFitter, index: ClosestPoints, scan: Scan,
               starts: Sequence[Similarity], *, iterations: int,
               expression_starts: Sequence[dict] = ()) -> FrameResult:
    """Fit from every candidate start and keep the best (:attr:`FrameResult.score`).

    Every start gets a short fit on a sparse subset of the face (:data:`SCREEN_VERTICES`
    vertices, :data:`SCREEN_ITERATIONS` iterations); the best :data:`FINALISTS` are then
    fitted with ``fitter`` for ``iterations``. Each of ``expression_starts`` (weights by
    unit name; names the model lacks are ignored) is then fitted from the best one's start
    too, and replaces it when it scores clearly better (:data:`EXPRESSION_START_MARGIN`).
    Raises nothing: a start that does not overlap the frame scores ``inf``.
    """
    neutral = fitter.model.expression_vector()
    screener = fitter.sparser(SCREEN_VERTICES)
    results = [screener.fit(index, scan, start, neutral, None, SCREEN_ITERATIONS)
               for start in starts]
    log.debug("candidate starts: scores %s", np.round([r.score for r in results], 3))
    order = [i for i in np.argsort([r.score for r in results])[:FINALISTS]
             if np.isfinite(results[i].median)] or [0]
    begins = [results[i].pose if np.isfinite(results[i].median) else starts[i]
              for i in order]
    finals = [fitter.fit(index, scan, begin, results[i].expression, None, iterations)
              for begin, i in zip(begins, order, strict=True)]
    pick = int(np.argmin([r.score for r in finals]))
    best, begin = finals[pick], begins[pick]
    names = set(fitter.model.expression_names)
    for weights in expression_starts:
        known = {n: w for n, w in weights.items() if n in names}
        if not known:
            continue
        psi = fitter.model.expression_vector(known)
        other = fitter.fit(index, scan, begin, psi, None, iterations)
        # only a clearly better fit: scores within a few % are the same fit, and the
        # closed start's is then the one to keep
        if other.score < EXPRESSION_START_MARGIN * best.score:
            best = other
    return best
