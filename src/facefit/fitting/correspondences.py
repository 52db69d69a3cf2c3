"""Model-to-scan correspondences with the hygiene real scans need.

For every model vertex the scan is queried (in the scan's frame, through the current pose)
for the paper's two candidates, the closest scan vertex ``t`` and the projection ``p`` onto
the plane of the closest triangle; the nearer one becomes the vertex's target. A pair is
dropped when the closest point lies on a scan border (the model runs past a hole or the cut
edge of the scan), when the normals disagree by more than ``max_angle_deg``, when the
distance exceeds a robust threshold (a multiple of the median, annealed by the caller), or
when the model vertex is masked (eye and mouth cavities, ...).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from facefit.geometry.closest import ClosestPoints, paper_distance
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel


def candidate_mask(model: FaceModel, exclude_regions: Sequence[str]) -> np.ndarray:
    """``(N,)`` bool: model vertices allowed to have data (not in ``exclude_regions``)."""
    mask = np.ones(model.n_vertices, dtype=bool)
    for name in exclude_regions:
        if name in model.regions:
            mask[model.regions[name]] = False
    return mask


@dataclasses.dataclass
class Correspondences:
    """Targets for the model vertices of one instance.

    Attributes
    ----------
    targets : (N, 3)
        Target points in the model frame (mm).
    scan_targets : (N, 3)
        The same targets in the scan frame (mm), for the pose step.
    weights : (N,)
        1 for accepted pairs, 0 for rejected ones.
    distance : (N,)
        Paper distance ``sqrt(min(‖m−t‖², ‖m−p‖²))`` in model-frame mm (``inf`` for
        vertices that are not candidates, which are not queried).
    use_plane : (N,) bool
        Which branch of the paper's minimum won.
    threshold : float
        The robust distance threshold used (model-frame mm).
    """

    targets: np.ndarray
    scan_targets: np.ndarray
    weights: np.ndarray
    distance: np.ndarray
    use_plane: np.ndarray
    threshold: float

    @property
    def n_accepted(self) -> int:
        return int(np.count_nonzero(self.weights))


def find_correspondences(points: np.ndarray, normals: np.ndarray, pose: Similarity,
                         index: ClosestPoints, *, candidates: np.ndarray,
                         max_distance: float, median_factor: float = 3.0,
                         max_angle_deg: float = 60.0,
                         reject_boundary: bool = True,
                         unsigned_normals: bool = False) -> Correspondences:
    """Closest-point targets for model ``points`` under ``pose``.

    Parameters
    ----------
    points, normals : (N, 3)
        Model instance vertices and unit vertex normals, model frame (mm).
    pose : Similarity
        Maps the model frame into the scan frame (mm).
    index : ClosestPoints
        The scan's query structure, in the scan frame (mm).
    candidates : (N,) bool
        Model vertices allowed to have a target (masked regions are False).
    max_distance : float
        Distance threshold (model-frame mm), annealed by the caller.
    median_factor : float
        While the fit is still far off, the threshold grows to ``median_factor`` times the
        median candidate distance, so a poor start does not reject every pair.
    max_angle_deg : float
        Largest accepted angle between model and scan normals.
    reject_boundary : bool
        Drop pairs whose closest scan point lies on a border or hole edge.
    unsigned_normals : bool
        Compare normals up to sign (point clouds whose normal orientation is unknown).
    """
    n = len(points)
    ids = np.flatnonzero(candidates)  # masked vertices are never queried
    query = pose.apply(points[ids])
    result = index.query(query)
    sqdist, plane = paper_distance(query, result)
    scan_targets = np.zeros((n, 3))
    scan_targets[ids] = np.where(plane[:, None], result.plane_point, result.vertex_point)
    targets = np.zeros((n, 3))
    targets[ids] = pose.inverse().apply(scan_targets[ids])
    distance = np.full(n, np.inf)
    distance[ids] = np.sqrt(sqdist) / pose.scale
    use_plane = np.zeros(n, dtype=bool)
    use_plane[ids] = plane

    scan_normals = result.normal @ pose.rotation  # rotate into the model frame (Rᵀ n)
    cosine = np.einsum("ij,ij->i", normals[ids], scan_normals)
    if unsigned_normals:
        cosine = np.abs(cosine)
    good = np.isfinite(distance[ids]) & (cosine >= np.cos(np.radians(max_angle_deg)))
    if reject_boundary:
        good &= ~result.on_boundary
    ok = np.zeros(n, dtype=bool)
    ok[ids] = good
    threshold = float(max_distance)
    if np.any(ok):
        threshold = max(threshold, median_factor * float(np.median(distance[ok])))
    ok &= distance <= threshold
    return Correspondences(targets, scan_targets, ok.astype(np.float64), distance, use_plane,
                           threshold)
