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


def automatic_pose(model: FaceModel, scan: Scan, index: ClosestPoints, name: str, *,
                   with_scale: bool = True) -> Similarity:
    """Model → scan similarity without landmarks (pass 1 then refines it); rigid without
    ``with_scale``."""
    bounds = {} if with_scale else {"scale_bounds": (1.0, 1.0)}
    result = align_automatically(scan, model.instance(), model.faces,
                                 model_weights=alignment_weights(model), index=index,
                                 **AUTOMATIC_SEARCH, **bounds)
    log.info("%s: automatic alignment (score %.2f mm²)", name, result.score)
    return result.transform.inverse()
