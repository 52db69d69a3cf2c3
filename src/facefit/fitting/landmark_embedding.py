"""Where a person's landmark annotations sit on their personalised model.

A model's ``ibug68`` set names one vertex per landmark, and a fit pulls that vertex towards
the annotated point. Annotators (and detectors) follow conventions of their own, though:
on the ICT bench, for one, the eyebrow points lie about 8 mm above the default model's
brow vertices. The fit cannot close such a gap without bending the face, and should not
(the landmark term decays for that reason), so the personalised model would otherwise
keep a landmark 8 mm from where this person's annotations put it, and every later fit
with the same annotator's landmarks would pull the wrong vertex.

:func:`annotated_landmark_ids` moves a landmark to the vertex of the fitted model that is
closest to its annotations over all scans, but only where that vertex is clearly closer
than the model's own (:data:`MIN_LANDMARK_SHIFT_MM`): annotation noise alone never moves
one. :func:`with_annotated_landmarks` gives a model with the moved set.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence

import numpy as np

from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

__all__ = ["MIN_LANDMARK_SHIFT_MM", "LandmarkEmbedding", "annotated_landmark_ids",
           "with_annotated_landmarks"]

#: A landmark moves only to a vertex whose RMS distance to the annotations is this much
#: (mm) below its own vertex's. On the exact bench, whose annotations are the model's own
#: vertices plus 1 mm of noise per axis, no landmark gains as much (0 of 68 on each of
#: dperson021_0 and _1); on the ICT bench, whose annotators place brows, nostrils and eye
#: corners otherwise, 21 to 23 do.
MIN_LANDMARK_SHIFT_MM = 1.0


@dataclasses.dataclass
class LandmarkEmbedding:
    """The outcome of :func:`annotated_landmark_ids`.

    Attributes
    ----------
    ids : (L,) int
        Vertex id of each landmark (``-1`` where undefined and never annotated).
    moved : (L,) bool
        Landmarks that left the model's vertex.
    model_mm, annotated_mm : (L,) float
        RMS distance (mm) over the scans from the annotations to the model's vertex and to
        the chosen one; NaN where no scan annotates the landmark (``model_mm`` also where
        the model leaves it undefined).
    """

    ids: np.ndarray
    moved: np.ndarray
    model_mm: np.ndarray
    annotated_mm: np.ndarray

    def summary(self) -> dict:
        """JSON-ready: how many moved and, by row (0-based, the landmark file's order), each
        moved landmark's distances (mm)."""
        rows = np.flatnonzero(self.moved)
        return {"moved": int(rows.size), "min_shift_mm": MIN_LANDMARK_SHIFT_MM,
                "landmarks": {str(int(i)): {
                    "model_mm": None if np.isnan(self.model_mm[i])
                    else round(float(self.model_mm[i]), 2),
                    "annotated_mm": round(float(self.annotated_mm[i]), 2)} for i in rows}}


def annotated_landmark_ids(fitted: np.ndarray, annotations: np.ndarray, ids: np.ndarray, *,
                           min_shift_mm: float = MIN_LANDMARK_SHIFT_MM) -> LandmarkEmbedding:
    """Landmark vertex ids that follow the annotations of the fitted scans.

    Parameters
    ----------
    fitted : (K, N, 3)
        Every scan's fitted model vertices, in that scan's frame (mm).
    annotations : (K, L, 3)
        The annotated landmarks in the same frames (mm); NaN rows where a scan does not
        annotate a landmark.
    ids : (L,) int
        The model's vertex id of each landmark, ``-1`` where undefined.
    min_shift_mm : float, keyword-only
        See :data:`MIN_LANDMARK_SHIFT_MM`. An undefined landmark takes its closest vertex.

    Returns
    -------
    LandmarkEmbedding

    Raises
    ------
    ValueError
        When the shapes disagree.
    """
    fitted = np.asarray(fitted, dtype=np.float64)
    annotations = np.asarray(annotations, dtype=np.float64)
    ids = np.asarray(ids, dtype=np.int64)
    if (fitted.ndim != 3 or fitted.shape[2] != 3 or annotations.shape
            != (len(fitted), len(ids), 3)):
        raise ValueError(f"expected fitted (K, N, 3), annotations (K, L, 3) and ids (L,), got "
                         f"{fitted.shape}, {annotations.shape} and {ids.shape}")
    seen = np.all(np.isfinite(annotations), axis=2)                          # (K, L)
    points = np.where(seen[..., None], annotations, 0.0)
    count = seen.sum(axis=0)                                                 # (L,)
    # Σ_k seen_kl ‖f_kv − a_kl‖², expanded so no (K, L, N, 3) array is formed
    squared = (seen.T.astype(np.float64) @ np.einsum("kvd,kvd->kv", fitted, fitted)
               - 2.0 * np.tensordot(points, fitted, axes=([0, 2], [0, 2]))
               + np.einsum("kld,kld->l", points, points)[:, None])           # (L, N)
    rms = np.sqrt(np.maximum(squared, 0.0) / np.maximum(count, 1)[:, None])
    rows = np.arange(len(ids))
    best = np.argmin(rms, axis=1)
    annotated_mm = np.where(count > 0, rms[rows, best], np.nan)
    model_mm = np.where((count > 0) & (ids >= 0), rms[rows, np.maximum(ids, 0)], np.nan)
    moved = (count > 0) & ((ids < 0) | (model_mm - annotated_mm > min_shift_mm))
    return LandmarkEmbedding(np.where(moved, best, ids), moved, model_mm, annotated_mm)


def with_annotated_landmarks(model: FaceModel, fitted: Sequence[np.ndarray],
                             annotations: Sequence[np.ndarray | None], *,
                             landmark_set: str = "ibug68"
                             ) -> tuple[FaceModel, LandmarkEmbedding | None]:
    """``model`` with ``landmark_set`` moved to where the scans' annotations sit.

    Parameters
    ----------
    model : FaceModel
        The fitted model (e.g. the personalised one), whose vertices ``fitted`` holds.
    fitted : sequence of (N, 3)
        Each scan's fitted vertices in that scan's frame (mm).
    annotations : sequence of (L, 3) or None
        Each scan's landmarks in the set's order (NaN rows where undefined), same frames;
        ``None`` for a scan without any.

    Returns
    -------
    model : FaceModel
        A copy with the moved set; ``model`` itself when no scan has landmarks or the model
        has no such set.
    embedding : LandmarkEmbedding or None
        ``None`` in the same cases.
    """
    ids = model.landmarks.get(landmark_set)
    if ids is None or all(a is None for a in annotations):
        return model, None
    blank = np.full((len(ids), 3), np.nan)
    embedding = annotated_landmark_ids(
        np.stack(fitted), np.stack([blank if a is None else a for a in annotations]), ids)
    if not embedding.moved.any():
        return model, embedding
    gain = embedding.model_mm - embedding.annotated_mm          # NaN: was undefined
    ranked = embedding.moved & np.isfinite(gain)
    worst = int(np.argmax(np.where(ranked, gain, -np.inf)) if ranked.any()
                else np.argmax(embedding.moved))
    log.info("%s: %d of %d '%s' landmarks moved to the vertices the annotations mark "
             "(row %d the most: %s mm from its annotations before, %.1f now)", model.name,
             int(embedding.moved.sum()), len(ids), landmark_set, worst,
             f"{embedding.model_mm[worst]:.1f}", embedding.annotated_mm[worst])
    return model.with_mean(model.mean, landmarks={landmark_set: embedding.ids}), embedding
