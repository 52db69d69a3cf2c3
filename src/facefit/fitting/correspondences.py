"""Model-to-scan correspondences with the hygiene real scans need.

For every model vertex the scan is queried (in the scan's frame, through the current pose)
for the paper's two candidates, the closest scan vertex ``t`` and the projection ``p`` onto
the plane of the closest triangle; the nearer one becomes the vertex's target. A pair is
dropped when the closest point lies on a scan border (the model runs past a hole or the cut
edge of the scan), when the normals disagree by more than ``max_angle_deg``, when the
distance exceeds a robust threshold (a multiple of the median, annealed by the caller), or
when the model vertex is masked (eye and mouth cavities, ...).

The scan-to-model direction (:func:`find_coverage_targets`) completes it: a fixed sample of
scan points pulls the closest points of the model's face and mouth interior, folded onto
the triangles' vertices so the data term keeps one point target per vertex.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from facefit.geometry.closest import ClosestPoints, paper_distance
from facefit.geometry.mesh import triangle_areas
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel

#: Model regions that never get data correspondences by default: a scan shows eyeballs,
#: teeth or nothing where a model has cavities, so matching them only drags the fit.
DEFAULT_EXCLUDED_REGIONS = (
    "eye_cavities", "mouth_interior", "teeth", "eyelashes", "eye_overlays")


def candidate_mask(model: FaceModel, exclude_regions: Sequence[str]) -> np.ndarray:
    """``(N,)`` bool: model vertices allowed to have data (not in ``exclude_regions``)."""
    mask = np.ones(model.n_vertices, dtype=bool)
    for name in exclude_regions:
        if name in model.regions:
            mask[model.regions[name]] = False
    return mask


#: Mouth-interior vertices within this distance (mm, on the model's mean) of its ``lips``
#: region are the inside of the lips, which a funnelled, rolled or open mouth shows the
#: scanner: data of the fits that take what an expression leaves (the correctives' residual
#: fields, a tracked mesh's detail). ICT person011_2's held-out test0 (mouthFunnel 0.89),
#: tracked: 0.482 → 0.375 mm RMS (the whole mouth interior: 0.372). Deeper vertices would
#: meet the teeth, whose fronts face the opening while the inner lips face each other (the
#: pairs' normal check).
INNER_LIP_MM = 6.0


def inner_lip_vertices(model: FaceModel, *, margin_mm: float = INNER_LIP_MM) -> np.ndarray:
    """``(L,)`` ids of the mouth-interior vertices within ``margin_mm`` of the ``lips``
    region (see :data:`INNER_LIP_MM`); none when the model names neither region."""
    if "lips" not in model.regions or "mouth_interior" not in model.regions:
        return np.zeros(0, dtype=np.int64)
    inside = model.regions["mouth_interior"]
    distance, _ = cKDTree(model.mean[model.regions["lips"]]).query(model.mean[inside])
    return inside[distance <= margin_mm]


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
    normals : (N, 3)
        Unit scan normals at the targets, model frame (0 for vertices not queried and at
        degenerate triangles); for point clouds of unknown orientation, flipped to agree
        with the model's normals.
    threshold : float
        The robust distance threshold used (model-frame mm).
    """

    targets: np.ndarray
    scan_targets: np.ndarray
    weights: np.ndarray
    distance: np.ndarray
    use_plane: np.ndarray
    threshold: float
    normals: np.ndarray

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
    scan_targets = np.zeros((n, 3))
    if index.is_point_cloud:
        result = index.query(query)
        sqdist, plane = paper_distance(query, result)
        scan_targets[ids] = np.where(plane[:, None], result.plane_point, result.vertex_point)
        scan_normals, on_boundary = result.normal, result.on_boundary
    else:
        # On a triangle mesh the plane of the closest triangle contains the closest surface
        # point, so ‖m − p‖ ≤ dist(m, surface) ≤ ‖m − t‖: the paper's minimum is always the
        # plane branch (up to ties, where the distances agree) and the closest-vertex search
        # can be skipped.
        face, _, closest, on_boundary, _ = index.locate(query)
        scan_normals = index.face_normals[face]
        offset = np.einsum("ij,ij->i", query - closest, scan_normals)
        scan_targets[ids] = query - offset[:, None] * scan_normals
        # degenerate triangles have no normal: their closest point is the target
        degenerate = ~np.any(scan_normals != 0, axis=1)
        scan_targets[ids[degenerate]] = closest[degenerate]
        sqdist = np.einsum("ij,ij->i", query - scan_targets[ids], query - scan_targets[ids])
        plane = np.ones(len(ids), dtype=bool)
    targets = np.zeros((n, 3))
    targets[ids] = pose.inverse().apply(scan_targets[ids])
    distance = np.full(n, np.inf)
    distance[ids] = np.sqrt(sqdist) / pose.scale
    use_plane = np.zeros(n, dtype=bool)
    use_plane[ids] = plane

    scan_normals = scan_normals @ pose.rotation  # rotate into the model frame (Rᵀ n)
    cosine = np.einsum("ij,ij->i", normals[ids], scan_normals)
    if unsigned_normals:
        scan_normals = scan_normals * np.where(cosine < 0, -1.0, 1.0)[:, None]
        cosine = np.abs(cosine)
    target_normals = np.zeros((n, 3))
    target_normals[ids] = scan_normals
    good = np.isfinite(distance[ids]) & (cosine >= np.cos(np.radians(max_angle_deg)))
    if reject_boundary:
        good &= ~on_boundary
    ok = np.zeros(n, dtype=bool)
    ok[ids] = good
    threshold = float(max_distance)
    if np.any(ok):
        threshold = max(threshold, median_factor * float(np.median(distance[ok])))
    ok &= distance <= threshold
    return Correspondences(targets, scan_targets, ok.astype(np.float64), distance, use_plane,
                           threshold, target_normals)


#: Model regions scan points may pull on (the scan-to-model term): the face, and the mouth
#: interior, whose rim is the lips' contact line. A model with parted lips has a gap there
#: that no model vertex sees, so without this pull a closed-mouth scan leaves it open.
COVERAGE_REGIONS = ("face", "mouth_interior")

#: Regions masked for the model-to-scan term (nothing in a scan should match them) that
#: scan points may still pull on: a scan with closed lips covers the model's lip gap.
PULLED_WHEN_MASKED = ("mouth_interior",)


def coverage_faces(model: FaceModel, candidates: np.ndarray) -> np.ndarray:
    """Triangles ``(F', 3)`` scan points may pull on.

    Those with all three vertices in :data:`COVERAGE_REGIONS` (all triangles when the model
    names none) and either allowed data (``candidates``, ``(N,)`` bool) or in
    :data:`PULLED_WHEN_MASKED`; other masked regions stay free of scan data.
    """
    named = [r for r in COVERAGE_REGIONS if r in model.regions]
    inside = np.zeros(model.n_vertices, dtype=bool) if named else np.ones(model.n_vertices,
                                                                           dtype=bool)
    for name in named:
        inside[model.regions[name]] = True
    allowed = candidates.copy()
    for name in PULLED_WHEN_MASKED:
        allowed[model.regions.get(name, [])] = True
    keep = inside & allowed
    return model.faces[keep[model.faces].all(axis=1)]


@dataclasses.dataclass
class CoverageSamples:
    """A fixed subset of scan points for the scan-to-model term.

    Attributes
    ----------
    points, normals : (S, 3)
        Scan-frame positions (mm) and unit normals.
    area : float
        Scan area (mm²) each sample stands for. Divided by the model's area per vertex it
        gives the sample's weight relative to one model vertex of the data term, so the term
        does not depend on the scan's or the model's resolution.
    """

    points: np.ndarray
    normals: np.ndarray
    area: float

    @classmethod
    def from_scan(cls, scan, pose: Similarity, box: tuple[np.ndarray, np.ndarray], *,
                  max_samples: int = 8000, seed: int = 0) -> CoverageSamples:
        """Up to ``max_samples`` interior scan vertices inside a model-frame box.

        Parameters
        ----------
        scan : Scan
        pose : Similarity
            Current model frame → scan frame.
        box : ((3,), (3,))
            Model-frame corners (mm) of the region worth sampling (the covered model
            region, with a margin): the samples go where the model can use them.
        max_samples : int
            Drawn at random (reproducibly) when more scan vertices qualify.
        """
        inside = np.all((pose.inverse().apply(scan.vertices) >= box[0])
                        & (pose.inverse().apply(scan.vertices) <= box[1]), axis=1)
        if len(scan.boundary_vertices) == scan.n_vertices:
            inside &= ~scan.boundary_vertices
        candidates = np.flatnonzero(inside)
        rng = np.random.default_rng(seed)
        ids = rng.choice(candidates, size=min(max_samples, len(candidates)), replace=False)
        # the sampled vertices stand for the whole qualifying area (that area alone: a
        # table or a box beside the face, or a cloud's stray points, must not weigh in)
        area = float(_vertex_areas(scan)[candidates].sum())
        return cls(scan.vertices[ids], scan.normals[ids], area / max(len(ids), 1))


def _vertex_areas(scan) -> np.ndarray:
    """Surface area (mm²) each scan vertex stands for, ``(V,)``: a third of its triangles'
    for a mesh; for a cloud, the squared median distance between neighbouring points."""
    if not scan.is_point_cloud:
        third = np.repeat(triangle_areas(scan.vertices, scan.faces) / 3.0, 3)
        return np.bincount(scan.faces.ravel(), weights=third, minlength=scan.n_vertices)
    from scipy.spatial import cKDTree

    spacing, _ = cKDTree(scan.vertices).query(scan.vertices, k=2)
    return np.full(scan.n_vertices, float(np.median(spacing[:, 1])) ** 2)


def mean_vertex_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Surface area per vertex (mm²) of the vertices the triangles ``faces`` use."""
    area = triangle_areas(vertices, faces).sum()
    return float(area / max(len(np.unique(faces)), 1))


@dataclasses.dataclass
class CoverageTargets:
    """The scan-to-model pairs of one instance, folded onto the model vertices.

    A pair (scan sample ``q``, closest model point ``p = Σ_j b_j m_j``) contributes
    ``w b_j ‖m_j − (m_j + q − p)‖²`` to vertex ``j``: the same gradient as ``w‖p − q‖²``
    and, by convexity (``Σ b_j = 1``), an upper bound of it, so the per-vertex quadratic is
    a majoriser and the data term keeps its block-diagonal form.

    Attributes
    ----------
    weights : (N,)
        Summed ``w b_j`` per model vertex (0 where no sample pulls).
    targets : (N, 3)
        Weighted mean target per vertex, model frame (mm); 0 where ``weights`` is 0.
    normals : (N, 3)
        Weighted mean unit normal of the pulling samples per vertex, model frame: a pair's
        residual ``q − p`` is along the surface normal (``p`` is the closest point), so the
        fit can use the pull as a distance to the scan's plane instead of a point spring
        that would hold the vertex's tangential position.
    n_accepted : int
        Accepted sample pairs.
    """

    weights: np.ndarray
    targets: np.ndarray
    normals: np.ndarray
    n_accepted: int


def find_coverage_targets(index: ClosestPoints, pose: Similarity, samples: CoverageSamples, *,
                          weight: float, max_distance: float, max_angle_deg: float = 60.0,
                          unsigned_normals: bool = False) -> CoverageTargets:
    """Scan-to-model targets: every scan sample pulls its closest point on the model.

    Parameters
    ----------
    index : ClosestPoints
        Over the model instance (model frame, mm) and the triangles samples may pull on
        (:func:`coverage_faces`; re-index a deforming instance with
        :meth:`ClosestPoints.moved`). A sample whose closest point is on their border (the
        face outline, the eye rims) is dropped, as it lies beyond what they model.
    pose : Similarity
        Model frame → scan frame.
    samples : CoverageSamples
    weight : float
        Weight of one sample pair relative to one model vertex of the data term.
    max_distance : float
        Pairs farther apart (model-frame mm) are outliers.
    max_angle_deg : float
        Largest accepted angle between the sample's and the triangle's normals.
    unsigned_normals : bool
        Compare normals up to sign (point clouds of unknown orientation).
    """
    points, faces = index.vertices, index.faces
    queries = pose.inverse().apply(samples.points)
    # samples farther from the triangles' bounding box than max_distance are farther from
    # the triangles too: never accepted, so never asked (they are the slowest queries)
    lo, hi = index.surface_bounds()
    gap = np.maximum(np.maximum(lo - queries, queries - hi), 0.0)
    near = np.einsum("ij,ij->i", gap, gap) <= (max_distance * (1.0 + 1e-9)) ** 2
    queries = queries[near]
    face, bary, closest, on_border, distance = index.locate(queries)
    sample_normals = samples.normals[near] @ pose.rotation
    cosine = np.einsum("ij,ij->i", index.face_normals[face], sample_normals)
    if unsigned_normals:
        sample_normals = sample_normals * np.where(cosine < 0, -1.0, 1.0)[:, None]
        cosine = np.abs(cosine)
    ok = ~on_border & (distance <= max_distance) & (cosine >= np.cos(np.radians(max_angle_deg)))
    tri = faces[face[ok]]                                   # (S', 3) pulled vertices
    weights, targets = fold_point_pairs(points, tri, bary[ok], np.full(len(tri), weight),
                                        queries[ok] - closest[ok])
    w = (weight * bary[ok]).ravel()                         # (3 S',)
    pulling = np.repeat(sample_normals[ok], 3, axis=0)
    normals = np.stack([np.bincount(tri.ravel(), w * pulling[:, c], minlength=len(points))
                        for c in range(3)], axis=1).astype(np.float64)
    length = np.linalg.norm(normals, axis=1)
    normals[length > 0] /= length[length > 0, None]
    return CoverageTargets(weights, targets, normals, int(np.count_nonzero(ok)))


def fold_point_pairs(vertices: np.ndarray, triangles: np.ndarray, barycentric: np.ndarray,
                     weights: np.ndarray, residuals: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Pairs between points on the model's triangles and targets, as per-vertex targets.

    A pair (model point ``p = Σ_j b_j m_j``, target ``q = p + r``, weight ``w``) becomes
    ``w b_j ‖m_j − (m_j + r)‖²`` on each corner ``j``: the same gradient as ``w‖p − q‖²``
    and, by convexity (``Σ b_j = 1``), an upper bound of it, so the per-vertex quadratic is
    a majoriser and the data term keeps one point target per vertex.

    Parameters
    ----------
    vertices : (N, 3)
        The model instance (mm).
    triangles : (P, 3) int
        Corner vertices of each pair's model point.
    barycentric : (P, 3)
        The point's weights on those corners (rows sum to 1).
    weights : (P,)
        Pair weights.
    residuals : (P, 3)
        ``q − p`` per pair (mm), in the frame of ``vertices``.

    Returns
    -------
    weights : (N,)
        Summed ``w b_j`` per vertex (0 where no pair pulls).
    targets : (N, 3)
        Weighted mean target per vertex (mm); 0 where ``weights`` is 0.
    """
    n = len(vertices)
    w = (np.asarray(weights, np.float64)[:, None] * barycentric).ravel()       # (3 P,)
    pulled = (vertices[triangles] + residuals[:, None, :]).reshape(-1, 3)
    # float64 even when there is no pair (bincount of nothing is integer)
    total = np.bincount(triangles.ravel(), w, minlength=n).astype(np.float64)
    targets = np.stack([np.bincount(triangles.ravel(), w * pulled[:, c], minlength=n)
                        for c in range(3)], axis=1).astype(np.float64)
    has = total > 0
    targets[has] /= total[has, None]
    return total, targets


def annealed(start: float, stop: float, step: int, steps: int) -> float:
    """Geometric interpolation from ``start`` (step 0) to ``stop`` (step ``steps − 1``).

    The schedule of the correspondence thresholds and robust scales over a fit's
    iterations: wide while the fit is far off, tight once it has settled.
    """
    if steps <= 1:
        return float(stop)
    return float(start * (stop / start) ** (step / (steps - 1)))
