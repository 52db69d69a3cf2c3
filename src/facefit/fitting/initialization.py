"""Initial poses of scans and frames: from landmarks, or found automatically."""

from __future__ import annotations

import logging

import numpy as np

from facefit.geometry.alignment import align_automatically, align_from_landmarks
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)


#: Model regions the automatic alignment matches: the whole head but the cut neck and the
#: cavities. Matching the face alone lets an open mouth or a raised brow pull the face
#: onto the wrong part of a head scan (measured on the bench scans).
ALIGNMENT_REGIONS = ("face", "ears", "scalp")


def alignment_weights(model: FaceModel) -> np.ndarray:
    weights = np.zeros(model.n_vertices)
    for name in ALIGNMENT_REGIONS:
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
                    with_scale: bool = True) -> list[Similarity]:
    """Candidate model → scan similarities without landmarks, best first.

    The global search's best few hypotheses after refinement: its own score (a truncated
    distance of the model's mean head) can prefer a wrong orientation of a face that is
    nearly symmetric under it (upside down, with the chin on the brow), so a caller that
    can judge by a real fit tries each. Rigid without ``with_scale``.
    """
    bounds = {} if with_scale else {"scale_bounds": (1.0, 1.0)}
    result = align_automatically(scan, model.instance(), model.faces,
                                 model_weights=alignment_weights(model), index=index,
                                 **AUTOMATIC_SEARCH, **bounds)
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
