"""Initial poses of scans and frames: from landmarks, or found automatically."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from facefit.fitting.correspondences import find_correspondences
from facefit.fitting.frame_fit import FrameFitter, FrameResult, FrameSettings, best_start
from facefit.geometry.alignment import align_automatically, align_from_landmarks
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)


#: Model regions the automatic alignment matches: the whole head but the cut neck and the
#: cavities. Matching the face alone lets an open mouth or a raised brow pull the face
#: onto the wrong part of a head scan (measured on the bench scans).
ALIGNMENT_REGIONS = ("face", "ears", "scalp")


#: Regions of the second search a doubtful first one gets: a scan seen from one side has
#: no ears or scalp for the whole head to match (:data:`DOUBTFUL_START_SCORE`).
FACE_REGIONS = ("face",)


def alignment_weights(model: FaceModel, regions: tuple[str, ...] = ALIGNMENT_REGIONS
                      ) -> np.ndarray:
    """``(N,)`` weight 1 on the model's ``regions`` (on every vertex when it names none)."""
    weights = np.zeros(model.n_vertices)
    for name in regions:
        weights[model.regions.get(name, [])] = 1.0
    return weights if weights.any() else np.ones(model.n_vertices)


def landmark_pose(model: FaceModel, landmarks: np.ndarray, *, with_scale: bool = True
                  ) -> Similarity:
    """Model → scan similarity from scan landmarks ``(L, 3)`` (mm); rigid without
    ``with_scale`` (both in mm: the person's size is the identity's business)."""
    return align_from_landmarks(landmarks, model.instance(), model.landmarks["ibug68"],
                                with_scale=with_scale).inverse()


#: Wider than align_automatically's defaults: twice the hypotheses from the global search,
#: twice as many refined with scale, and a looser trim (the model's head is not the
#: person's). On the 18 bench scans with the default model this took the poses within
#: 10 mm of the landmark poses from 14 to 17, for 1.8× the time (about 2.8 s a scan).
AUTOMATIC_SEARCH = {"n_hypotheses": 16, "keep_best": 4, "fine_trim": 0.8}


def automatic_poses(model: FaceModel, scan: Scan, index: ClosestPoints, name: str, *,
                    with_scale: bool = True,
                    regions: tuple[str, ...] = ALIGNMENT_REGIONS) -> list[Similarity]:
    """Candidate model → scan similarities without landmarks, best first.

    The global search's best few hypotheses after refinement: its own score (a truncated
    distance of the model's mean head, over its ``regions``) can prefer a wrong
    orientation of a face that is nearly symmetric under it (upside down, with the chin on
    the brow), so a caller that can judge by a real fit tries each. Rigid without
    ``with_scale``.
    """
    bounds = {} if with_scale else {"scale_bounds": (1.0, 1.0)}
    result = align_automatically(scan, model.instance(), model.faces,
                                 model_weights=alignment_weights(model, regions),
                                 index=index, **AUTOMATIC_SEARCH, **bounds)
    log.info("%s: automatic alignment (score %.2f mm²)", name, result.score)
    poses = [pose.inverse() for _, pose in result.refined] or [result.transform.inverse()]
    # A head and the same head upside down (turned about its forward axis) fill nearly the
    # same volume, so the search's distance score confuses them; offer both of each, turned
    # about the centre of the region the search placed.
    centre = np.average(model.mean, axis=0, weights=alignment_weights(model))
    turn = Similarity(1.0, np.diag([-1.0, -1.0, 1.0]), centre - np.diag([-1.0, -1.0, 1.0])
                      @ centre)
    return distinct_poses(poses + [pose.compose(turn) for pose in poses])


def distinct_poses(poses: list[Similarity], *, degrees: float = 10.0, mm: float = 10.0
                   ) -> list[Similarity]:
    """``poses`` without near-duplicates (rotation within ``degrees`` and translation
    within ``mm`` of an earlier one), order kept."""
    kept: list[Similarity] = []
    cosine = np.cos(np.radians(degrees))
    for pose in poses:
        if not any(0.5 * (np.trace(pose.rotation @ k.rotation.T) - 1.0) > cosine
                   and np.linalg.norm(pose.translation - k.translation) < mm for k in kept):
            kept.append(pose)
    return kept


def automatic_pose(model: FaceModel, scan: Scan, index: ClosestPoints, name: str, *,
                   with_scale: bool = True) -> Similarity:
    """The best model → scan similarity of :func:`automatic_poses`."""
    return automatic_poses(model, scan, index, name, with_scale=with_scale)[0]


#: Iterations of the pose-and-expression fit that judges each automatic-alignment candidate.
START_ITERATIONS = 10

#: A scan whose pass-1 median distance exceeds this multiple of the others' is re-aligned.
STRAGGLER_FACTOR = 1.4


#: A judged start whose :attr:`FrameResult.doubt` (mm) exceeds this is doubtful, and the
#: search is repeated matching the face alone. Measured with the default model: right
#: poses 1.1–2.4 on 30 bench scans, 1.5–3.0 on scans seen by one camera ahead; wrong ones
#: 3.6–4.6 (one-camera scans, whose missing ears and scalp the whole head's search cannot
#: match). Right poses of what a camera 50° to the side sees score 2.6–4.1 (half the face
#: matched): doubtful, and the face's own search finds better ones for some of them.
DOUBTFUL_START_SCORE = 3.0


def judged_start(fitter: FrameFitter, item, *, iterations: int = START_ITERATIONS,
                 expression_starts=(), extra_starts: Sequence[Similarity] = ()
                 ) -> FrameResult:
    """The fit of ``fitter``'s pose and expression from the best automatic-alignment
    candidate of a scan without landmarks (``item``: anything with the ``scan``, its
    ``index`` and a ``name``), judged by :func:`facefit.fitting.frame_fit.best_start`.

    A doubtful best (:data:`DOUBTFUL_START_SCORE`) is searched again matching only the
    model's face (:data:`FACE_REGIONS`), and the better of the two fits is kept. Rigid
    unless ``fitter.settings.fit_scale``. ``extra_starts`` (model → scan poses) compete
    with the search's candidates.
    """
    model, with_scale = fitter.model, fitter.settings.fit_scale
    best = None
    for regions in (ALIGNMENT_REGIONS, FACE_REGIONS):
        if best is not None:
            if best.doubt <= DOUBTFUL_START_SCORE:
                break
            log.info("%s: the alignment's best fit scores %.2f (doubtful above %.1f); "
                     "searching again with the face alone", item.name, best.doubt,
                     DOUBTFUL_START_SCORE)
        starts = automatic_poses(model, item.scan, item.index, item.name,
                                 with_scale=with_scale, regions=regions) + list(extra_starts)
        result = best_start(fitter, item.index, item.scan, starts, iterations=iterations,
                            expression_starts=expression_starts)
        if best is None or result.score < best.score:
            best = result
    return best


def doubtful_alignment_warning(where: str, result: FrameResult) -> str | None:
    """The warning for a scan whose judged automatic alignment stayed doubtful
    (:data:`DOUBTFUL_START_SCORE`), or None."""
    if result.doubt <= DOUBTFUL_START_SCORE:
        return None
    return (f"{where}: doubtful automatic alignment (its best fit scores {result.doubt:.1f}; "
            f"right poses score under {DOUBTFUL_START_SCORE:g}: {result.median:.2f} mm median "
            f"on {result.accepted:.0%} of the face); check this fit, or give the scan "
            f"landmarks")


def judged_automatic_pose(model: FaceModel, item, settings: FrameSettings, *,
                          extra_starts: Sequence[Similarity] = ()) -> Similarity:
    """Pose of a scan without landmarks: :func:`judged_start` with ``model`` and
    ``settings``."""
    return judged_start(FrameFitter(model, settings), item, extra_starts=extra_starts).pose


def realign_stragglers(model: FaceModel, states: list, identity: np.ndarray,
                       candidates: np.ndarray, settings: FrameSettings, *,
                       scale_freedom: float) -> bool:
    """Re-align, with the person's fitted head, scans that fit far worse than the others.

    One person's scans should all fit about equally well after pass 1; a scan whose median
    distance is more than ``STRAGGLER_FACTOR`` times the others' was most likely aligned to
    the wrong part of the head. Its automatic alignment is repeated against the fitted
    identity, which resembles the scan far more than the mean did, with the other scans'
    poses as further starts, each moved by the difference of the two scans' centroids (one
    capture session shows the head alike: of the exact bench's scans as one camera 50° to
    the left sees them, the open one's own search turned the face by 35°, and the identity
    it bent slid the other scans' fits by 4 mm; so re-aligned, vertex error medians went
    from 4.4–38 mm to 0.8–0.9), and kept when it fits better. Scans with landmarks are never
    re-aligned. ``states``: the pass's :class:`facefit.fitting.passes.ScanState` s (their
    poses, expressions and scale bounds are updated). Returns whether any pose changed.
    """
    # over all unmasked vertices, matched or not: a misaligned scan leaves many unmatched
    medians = np.array([np.median(s.last.distance[candidates]) for s in states])  # finite
    log.debug("pass-1 medians over all unmasked vertices: %s", np.round(medians, 2))
    if len(states) < 2:
        return False
    typical = float(np.median(medians))
    person = model.with_mean(model.mean, identity=identity)
    changed = False
    stragglers = medians > STRAGGLER_FACTOR * typical
    others = [s for s, bad in zip(states, stragglers, strict=True) if not bad]
    for state, median, bad in zip(states, medians, stragglers, strict=True):
        if state.landmarks is not None or not bad:
            continue
        # each other scan's pose, moved by the difference of the two scans' centroids
        centre = state.scan.vertices.mean(axis=0)
        starts = [Similarity(o.pose.scale, o.pose.rotation, o.pose.translation + centre
                             - o.scan.vertices.mean(axis=0)) for o in others]
        pose = judged_automatic_pose(person, state, settings, extra_starts=starts)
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
            state.scale_bounds = (pose.scale / scale_freedom, pose.scale * scale_freedom)
            changed = True
    return changed
