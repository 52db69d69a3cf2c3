"""Per-frame surface detail: what a tracked frame shows beyond the model's expressions.

Tracking fits a frame's pose and expression weights, which are what drives a rig. The
personalised model still cannot form every expression of a person exactly: it learnt the
person's own shapes only for the expressions of the training scans, and a held-out
expression of a person made by another model (ICT-FaceKit's bench) stays 0.64–0.73 mm RMS
from the scan. The mesh written for each frame therefore carries that residual as a smooth
offset along the fitted mesh's normals, the kind of field personalisation gives ``U*``: one
scalar per vertex along its normal, so the detail cannot slide a feature along the surface
and each vertex keeps the model's correspondence.

``min_s Σ_{i∈D} (s_i − r_i)² + ω ‖L s‖² + μ ‖s‖²`` over the offsets ``s`` ``(N,)``, with
``r_i`` the distance along vertex ``i``'s normal to its target on the frame, ``D`` the
data vertices (:func:`detail_vertices`: the face and the inner lips) and ``L`` the row-normalised
cotangent Laplacian; the rest of the mesh follows them smoothly. A data vertex without an
accepted pair (over a hole, past the frame's border, an outlier) is held at its last
offset (the model's position at first) instead of dropped, so the matrix does not depend
on the frame: it is factorised once per model, and a frame costs its correspondences (on
the data vertices) and one solve per update.

Measured through ``facefit track`` (ICT person011_0, the model personalised with
landmarks, its two held-out scans): RMS at the noise-free truth 0.732 / 0.641 mm without
detail, 0.37 / 0.31 with it; the identity-only model 1.11 / 0.97 → 0.74 / 0.61. The exact
bench's held-out scans (dperson021_0): vertex error against the truth 0.355 / 0.336 mm
median without, 0.358 / 0.337 with (the detail moves vertices along the normals only).
Cost on the 17k-vertex personalised model: 30–65 ms a frame (a 20k-point cloud, a 90k-vertex
scan). Every face vertex as data (12.9k) gave 0.339 / 0.288 mm on those scans, at 100–150 ms;
:func:`facefit.fitting.tracking.track` uses every unmasked face vertex (8.1k on the
personalised default model) since its own expression shapes are formed on its fine mesh:
person011_0 / _1 / _2 test0 0.395 / 0.627 / 0.491 mm with the 4,000, 0.360 / 0.606 / 0.482
with every one, for about twice the time; and the inner lips
(:data:`facefit.fitting.correspondences.INNER_LIP_MM`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from facefit.fitting.correctives import RESIDUAL_MAX_DISTANCE_MM
from facefit.fitting.correspondences import find_correspondences, inner_lip_vertices
from facefit.fitting.energies import detail_operator
from facefit.fitting.frame_fit import data_subset
from facefit.fitting.solver import factor_spd
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel

__all__ = ["DETAIL_SMOOTHNESS", "FrameDetail", "detail_vertices"]

#: ``ω`` of ``ω ‖L s‖²`` against a data weight of 1 per data vertex (``L`` the
#: row-normalised cotangent Laplacian). Measured on ICT person011_0's held-out scans (the
#: model personalised with the correctives' earlier ridge, 0.1) with the tracking fit's
#: 4,000 data vertices: two updates at ω = 1 give 0.385 / 0.314 mm RMS
#: (one update at ω = 2: 0.421 / 0.332; an extra solve per update that frees the
#: unmatched vertices: 0.377 / 0.312, not worth its 4 ms).
DETAIL_SMOOTHNESS = 1.0

#: Weight of ``‖s‖²`` (keeps vertices far from any data, e.g. the back of the head, at 0).
OFFSET_WEIGHT = 1e-3

def detail_vertices(model: FaceModel, candidates: np.ndarray) -> np.ndarray:
    """Data vertices ``(D,)`` of a model's :class:`FrameDetail`: every vertex of the face
    among ``candidates`` ``(N,)`` bool (the tracking fit's unmasked ones), and the inner
    lips (:func:`facefit.fitting.correspondences.inner_lip_vertices`)."""
    return np.union1d(data_subset(model, candidates, model.n_vertices),
                      inner_lip_vertices(model))


class FrameDetail:
    """The smooth normal offsets that take fitted meshes of one model onto their frames.

    Parameters
    ----------
    mean : (N, 3)
        The model's mean mesh (mm), whose Laplacian is the smoothness operator.
    faces : (F, 3) int
        The model's triangles.
    data_vertices : (D,) int
        The vertices matched with the frame (e.g. the tracking fit's even subset of the
        face, without masked regions such as the eye and mouth cavities); the others
        follow them smoothly.
    smoothness : float, keyword-only
        ``ω`` (see :data:`DETAIL_SMOOTHNESS`).
    max_distance : float, keyword-only
        Largest accepted distance (mm) of a vertex to its frame target; by default that of
        the residuals the expression correctives learn from, which an expression the
        model cannot form can exceed the fit's own threshold by.
    max_angle_deg : float, keyword-only
        Largest accepted angle between model and frame normals.
    """

    def __init__(self, mean: np.ndarray, faces: np.ndarray, data_vertices: np.ndarray, *,
                 smoothness: float = DETAIL_SMOOTHNESS,
                 max_distance: float = RESIDUAL_MAX_DISTANCE_MM, max_angle_deg: float = 60.0):
        if not smoothness > 0:
            raise ValueError(f"smoothness must be positive, got {smoothness}")
        self.faces = np.asarray(faces)
        self.data_vertices = np.asarray(data_vertices, dtype=np.int64)
        self.max_distance = float(max_distance)
        self.max_angle_deg = float(max_angle_deg)
        lap = detail_operator(np.asarray(mean, dtype=np.float64), self.faces)
        diagonal = np.full(len(lap.indptr) - 1, OFFSET_WEIGHT)
        diagonal[self.data_vertices] += 1.0
        self._solve = factor_spd((smoothness * (lap.T @ lap) + sp.diags(diagonal)).tocsr())

    def offsets(self, vertices: np.ndarray, pose: Similarity, index: ClosestPoints, *,
                iterations: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Offsets that move ``vertices`` onto the frame, along their normals.

        Parameters
        ----------
        vertices : (N, 3)
            The fitted mesh, model frame (mm).
        pose : Similarity
            Model frame → frame (mm).
        index : ClosestPoints
            The frame's closest-point index (frame coordinates, mm).
        iterations : int, keyword-only
            Solves, each from the correspondences of the mesh the last one moved.

        Returns
        -------
        offsets : (N,)
            Signed distances (mm) along ``normals``.
        normals : (N, 3)
            Unit vertex normals of ``vertices``, the directions of the offsets.
        """
        x = np.asarray(vertices, dtype=np.float64)
        normals = vertex_normals(x, self.faces)
        ids = self.data_vertices
        data, data_normals = x[ids], normals[ids]
        every = np.ones(len(ids), dtype=bool)
        total = np.zeros(len(x))
        rhs = np.zeros(len(x))
        for _ in range(iterations):
            moved = data + total[ids, None] * data_normals
            pairs = find_correspondences(
                moved, data_normals, pose, index, candidates=every,
                max_distance=self.max_distance, max_angle_deg=self.max_angle_deg,
                unsigned_normals=index.is_point_cloud)
            # each accepted vertex's signed distance along its normal from its model
            # position to its target: the field is solved whole, smooth as a whole
            along = np.einsum("ij,ij->i", data_normals, pairs.targets - moved) + total[ids]
            # a vertex without a pair keeps its last offset (0 at first): a hole or a
            # border is followed smoothly instead of pulled back to the model
            rhs[ids] = np.where(pairs.weights > 0, along, total[ids])
            total = self._solve(rhs)
        return total, normals
