"""The global orientation search of the automatic alignment and its joint shape refinement.

:func:`search_hypotheses` scores rigid model → scan poses over all of SO(3) against a
voxel :class:`DistanceField` of the scan, vectorised, and returns the best distinct ones;
:func:`refine_with_shape` refines a pose jointly with a few shape modes of the model, so
the pose is that of the person's own model instance rather than of the mean face.
:func:`facefit.geometry.alignment.align_automatically` chains them with ICP.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from facefit.geometry.closest import ClosestPoints
from facefit.geometry.icp import IcpResult
from facefit.geometry.pointcloud import principal_axes, separated_pieces
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity, increment_plane_rows, similarity_increment

__all__ = ["DistanceField", "refine_with_shape", "rotation_grid", "search_hypotheses"]


def refine_with_shape(
    points: np.ndarray,
    basis: np.ndarray,
    tree: ClosestPoints,
    icp: IcpResult,
    *,
    weights: np.ndarray,
    normals: np.ndarray,
    trim: float,
    rounds: int,
    noise_mm: float,
) -> tuple[IcpResult, np.ndarray]:
    """Jointly refine a rigid pose and a few shape modes so the pose is that of the person.

    A mean face aligned to somebody else's face settles where the differences balance, which
    can be a few degrees of pitch away from where that person's own model instance sits. Each
    Gauss-Newton iteration linearises the point-to-plane residuals of the trimmed matches in
    the rotation, translation and mode coefficients ``c`` together (standard-normal prior on
    ``c``: the modes are σ-scaled) and minimises
    ``Σ w (n·(T(x + B c) − y))² / noise² + ‖c‖²``. The pose stays rigid: both frames are in mm
    and a free scale would trade off against the modes (mode 0 is mostly size).

    Parameters
    ----------
    points : (P, 3) float
        Model sample points ``x`` (model frame, mm).
    basis : (P, 3, K) float
        Their shape modes ``B`` (mm per unit, standard-normal coefficients).
    tree : ClosestPoints
        Index of the scan.
    icp : IcpResult
        The ICP result to start from (model → scan); its scale is dropped.
    weights : (P,) float
        Positive per-point weights.
    normals : (P, 3) float
        Unit normals of the points (model frame), for the compatibility test (60°).
    trim : float
        Fraction of the valid matches kept, the closest.
    rounds : int
        Gauss-Newton iterations, in tens.
    noise_mm : float
        Residual noise weighing the data against the prior.

    Returns
    -------
    result : IcpResult
        Rigid model → scan transform with the rms and inlier fraction of its last matches.
    coefficients : (K,) float64
        The fitted mode coefficients ``c``.
    """
    k = basis.shape[2]
    coeff = np.zeros(k)
    t0 = icp.transform
    centre = t0.apply(points).mean(0)
    transform = Similarity(1.0, t0.rotation, centre - t0.rotation @ points.mean(0))
    cos_max = np.cos(np.deg2rad(60.0))
    rms, inlier_fraction, it = np.inf, 0.0, 0
    for it in range(1, 10 * rounds + 1):  # noqa: B007 - `it` is reported
        shaped = points + basis @ coeff
        y = transform.apply(shaped)
        surface, normal, on_boundary, distance = tree.surface_query(y)
        valid = ~on_boundary
        valid &= np.einsum("ij,ij->i", transform.apply_vectors(normals), normal) >= cos_max
        if valid.sum() < 6 + k:
            break
        cut = np.quantile(distance[valid], trim)
        inl = valid & (distance <= cut)
        inlier_fraction = float(inl.mean())
        rms = float(np.sqrt(np.average(distance[inl] ** 2, weights=weights[inl])))
        n = normal[inl]
        yi = y[inl]
        ybar = yi.mean(0)
        a_pose = increment_plane_rows(yi - ybar, n, with_scale=False)  # (P, 6)
        rb = np.einsum("ij,pjk->pik", transform.rotation, basis[inl])  # d y / d c
        a_shape = np.einsum("pi,pik->pk", n, rb)  # (P, K)
        r = np.einsum("pi,pi->p", n, yi - surface[inl])
        sw = np.sqrt(weights[inl] / weights[inl].mean()) / noise_mm
        a = np.concatenate([a_pose, a_shape], axis=1) * sw[:, None]
        lhs = a.T @ a
        rhs = -(a.T @ (r * sw))
        lhs[6:, 6:] += np.eye(k)
        rhs[6:] -= coeff
        step = np.linalg.solve(lhs + 1e-9 * np.eye(6 + k), rhs)
        transform = similarity_increment(step[:6], ybar).compose(transform)
        coeff = coeff + step[6:]
        # Converged: the pose moves points by well under a micrometre per step.
        if np.linalg.norm(step[:3]) < 5e-6 and np.linalg.norm(step[3:6]) < 5e-4:
            break
    return IcpResult(transform, rms, inlier_fraction, it), coeff


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A rotation taking unit vector ``a`` onto unit vector ``b``."""
    rot, _ = Rotation.align_vectors(b[None], a[None])
    return rot.as_matrix()


def _fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit vectors."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + 5**0.5) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def rotation_grid(forward: np.ndarray, n_dirs: int, n_rolls: int) -> np.ndarray:
    """Rotations taking ``forward`` to directions over the sphere, each with ``n_rolls``
    rolls about that direction: a cover of SO(3) at roughly ``sqrt(4π/n_dirs)`` and
    ``360°/n_rolls`` resolution.

    Parameters
    ----------
    forward : (3,) float
        Unit vector.
    n_dirs, n_rolls : int
        Directions (a Fibonacci sphere) and rolls about each.

    Returns
    -------
    (n_dirs · n_rolls, 3, 3) float64
    """
    dirs = _fibonacci_sphere(n_dirs)
    rolls = Rotation.from_rotvec(
        np.outer(np.arange(n_rolls) * 2 * np.pi / n_rolls, forward)
    ).as_matrix()
    bases = np.stack([_rotation_between(forward, d) for d in dirs])  # n_dirs small rotations
    return np.einsum("dij,rjk->drik", bases, rolls).reshape(-1, 3, 3)


class DistanceField:
    """Unsigned distance to a point set on a voxel grid (the coarse search's score).

    Parameters
    ----------
    points : (S, 3) float
        The scan's points (mm).
    voxel : float
        Voxel side (mm), raised so that no side has more than ``max_cells`` voxels.
    pad : float
        Margin (mm) around the points' bounding box.
    max_cells : int
        Most voxels along one side.
    """

    def __init__(self, points: np.ndarray, *, voxel: float, pad: float, max_cells: int = 200):
        from scipy.ndimage import distance_transform_edt

        lo = points.min(0) - pad
        hi = points.max(0) + pad
        voxel = max(voxel, float((hi - lo).max()) / max_cells)
        shape = np.ceil((hi - lo) / voxel).astype(int) + 1
        occupied = np.ones(shape, dtype=bool)
        cells = np.floor((points - lo) / voxel).astype(int)
        occupied[cells[:, 0], cells[:, 1], cells[:, 2]] = False
        self.field = distance_transform_edt(occupied, sampling=voxel).astype(np.float32)
        self.lo, self.voxel, self.shape = lo, voxel, shape

    def lookup(self, points: np.ndarray, far: float) -> np.ndarray:
        """Distances ``(...)`` at ``points`` ``(..., 3)``: that of the voxel each falls in,
        ``far`` outside the grid."""
        cells = ((points - self.lo.astype(points.dtype)) / self.voxel).astype(np.int32)
        cells[points < self.lo.astype(points.dtype)] = -1  # truncation rounds -0.5 up to 0
        inside = np.all((cells >= 0) & (cells < self.shape), axis=-1)
        flat = (cells[..., 0] * self.shape[1] + cells[..., 1]) * self.shape[2] + cells[..., 2]
        d = self.field.reshape(-1)[np.where(inside, flat, 0)]
        return np.where(inside, d, far)


#: The whole scan is also searched piece by piece when more than this fraction of its
#: points lies outside its face-sized pieces (:func:`separated_pieces`), or when it has
#: several. Of the 36 bench scans thinned to 4,000 points, at most 0.4 % are stray; with a
#: table and a box beside the face 2.6–4.4 %, with 5 % uniform outliers 4.4–4.8 %.
STRAY_FRACTION = 0.015


def search_hypotheses(
    m_pts: np.ndarray,
    m_normals: np.ndarray,
    m_w: np.ndarray,
    scan: Scan,
    *,
    keep: int,
    n_dirs: int = 60,
    n_rolls: int = 12,
    step_mm: float = 15.0,
    truncation_mm: float = 10.0,
) -> tuple[list[Similarity], int]:
    """Coarse global search: unit-scale model → scan poses, best ``keep`` first.

    Rotations cover SO(3) (``n_dirs`` forward directions × ``n_rolls`` rolls, ~26° × 30°, well
    inside the capture range of point-to-plane ICP). For each, the model region is put
    against the front-most slab of the scan along its forward direction (the front-most
    points, a robust percentile, coincide along it; across it the region's centroid goes to the
    centroid of the scan points in a slab as deep as the region) and a grid of translations
    around that is scored by the truncated
    distance of ``m_pts`` to the scan, looked up in a voxel distance field, all vectorised.

    Parameters
    ----------
    m_pts : (P, 3) float
        Model points scored (model frame, mm).
    m_normals : (M, 3) float
        Unit normals of the model region (any sample of it), whose weighted mean is its
        forward direction.
    m_w : (M,) float
        Their weights.
    scan : Scan
    keep : int
        Hypotheses returned, each more than 20° of rotation from the others.
    n_dirs, n_rolls : int
        The rotation grid (:func:`rotation_grid`).
    step_mm : float
        Spacing of the translation grid across the forward direction (half along it).
    truncation_mm : float
        Distance at which a point's score saturates.

    Returns
    -------
    hypotheses : list of Similarity
        Model → scan, unit scale, best first.
    n_tried : int
        Rotations × translations scored.
    """
    m_dir = np.average(m_normals, axis=0, weights=m_w)
    if np.linalg.norm(m_dir) < 1e-6:
        m_dir = principal_axes(m_pts)[:, 2]
    m_dir = m_dir / np.linalg.norm(m_dir)
    m_centre = m_pts.mean(0)
    rots = rotation_grid(m_dir, n_dirs, n_rolls)
    s_pts = scan.vertices
    if len(s_pts) > 20000:
        s_pts = s_pts[np.random.default_rng(0).choice(len(s_pts), 20000, replace=False)]
    field = DistanceField(s_pts, voxel=4.0, pad=50.0)

    hm = (m_pts - m_centre) @ m_dir
    m_front = float(np.percentile(hm, 99.5))
    depth = m_front - float(np.percentile(hm, 0.5))
    fwd = rots @ m_dir  # (R, 3) forward direction of each hypothesis in the scan frame
    few = s_pts[:: max(1, len(s_pts) // 4000)]
    # Translation offsets: a grid across and along the forward direction of each rotation.
    lateral = np.arange(-2, 3) * step_mm
    depthwise = np.arange(-1, 2) * step_mm * 0.5
    gu, gv, gw = np.meshgrid(lateral, lateral, depthwise, indexing="ij")
    offsets_local = np.stack([gu.ravel(), gv.ravel(), gw.ravel()], axis=1)  # (T, 3)
    # Local frame per rotation: two axes across forward and forward itself.
    ref = np.where(np.abs(fwd[:, [0]]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = np.cross(fwd, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(fwd, e1)
    frames = np.stack([e1, e2, fwd], axis=1)  # (R, 3, 3) rows
    offsets = np.einsum("tk,rki->rti", offsets_local, frames)  # (R, T, 3)
    rotated = np.einsum("rij,pj->rpi", rots, m_pts - m_centre).astype(np.float32)
    # The front-most slab is looked for in the whole scan and, where the scan falls apart
    # into pieces (a face beside a table or a box, a cloud's stray points), in each piece
    # that could hold a face: the scene's front-most points need not be the face's.
    pieces = separated_pieces(few)
    scattered = sum(len(ids) for ids in pieces) < (1.0 - STRAY_FRACTION) * len(few)
    groups = [few] + ([few[ids] for ids in pieces] if len(pieces) > 1 or scattered else [])
    best_scores, positions = [], []
    for group in groups:
        centre = _slab_centres(group, fwd, m_front, depth)
        scores = np.empty((len(rots), len(offsets_local)))
        for lo in range(0, len(rots), 64):  # chunks bound memory to ~64·T·P points
            hi = min(lo + 64, len(rots))
            shift = (centre[lo:hi, None] + offsets[lo:hi]).astype(np.float32)
            pts = rotated[lo:hi, None] + shift[:, :, None]
            d = np.minimum(field.lookup(pts, truncation_mm), truncation_mm)
            scores[lo:hi] = np.mean(d.astype(np.float64) ** 2, axis=2)
        best_t = np.argmin(scores, axis=1)
        best_scores.append(scores[np.arange(len(rots)), best_t])
        positions.append(centre + offsets[np.arange(len(rots)), best_t])
    best = np.concatenate(best_scores)     # (G·R,): group-major
    position = np.concatenate(positions)   # (G·R, 3)
    chosen: list[Similarity] = []
    chosen_at: list[tuple[np.ndarray, np.ndarray, int]] = []
    for flat in np.argsort(best, kind="stable"):
        group, rot, pos = flat // len(rots), rots[flat % len(rots)], position[flat]
        # Skip near-duplicates (within ~20°, in the same piece or at nearly the same
        # place) so the kept hypotheses are diverse.
        if any(np.trace(rot.T @ c) > 1 + 2 * np.cos(np.deg2rad(20))
               and (g == group or np.linalg.norm(pos - q) < 2 * step_mm)
               for c, q, g in chosen_at):
            continue
        chosen.append(Similarity(1.0, rot, pos - rot @ m_centre))
        chosen_at.append((rot, pos, group))
        if len(chosen) == keep:
            break
    return chosen, int(best.size * len(offsets_local))


def _slab_centres(points: np.ndarray, fwd: np.ndarray, m_front: float, depth: float
                  ) -> np.ndarray:
    """Per forward direction ``fwd`` ``(R, 3)``, where the model region's centre goes
    ``(R, 3)``: across it, at the centroid of the ``points`` ``(S, 3)`` in the front-most
    slab as deep as the region; along it, so that the region's front (``m_front`` ahead of
    its centre) meets the points' front (a robust percentile)."""
    hs = fwd @ points.T  # (R, S)
    top = np.percentile(hs, 99.5, axis=1)
    slab = (hs >= (top - depth)[:, None]).astype(np.float64)
    centre = (slab @ points) / slab.sum(1, keepdims=True)
    return centre + ((top - m_front) - np.einsum("ri,ri->r", centre, fwd))[:, None] * fwd
