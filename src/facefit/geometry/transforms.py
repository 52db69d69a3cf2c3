"""Similarity transforms ``x ↦ s·R·x + t``, their least-squares estimation (Umeyama), and
the one linearised small-similarity Gauss–Newton step every pose update uses."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from facefit.errors import InvalidInputError
from facefit.geometry._arrays import as_points

__all__ = [
    "Similarity",
    "increment_jacobian",
    "increment_plane_rows",
    "point_to_plane_step",
    "similarity_increment",
    "umeyama",
]


@dataclass(frozen=True)
class Similarity:
    """A similarity transform ``x ↦ scale · rotation @ x + translation``.

    Attributes
    ----------
    scale : float
        Positive uniform scale.
    rotation : (3, 3) float64
        Proper rotation (det = +1).
    translation : (3,) float64
        Translation, in the units of the target frame (mm inside facefit).
    """

    scale: float = 1.0
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        rotation = np.asarray(self.rotation, dtype=np.float64)
        translation = np.asarray(self.translation, dtype=np.float64).reshape(-1)
        if rotation.shape != (3, 3) or translation.shape != (3,):
            raise InvalidInputError(
                f"Similarity needs a (3, 3) rotation and (3,) translation, got {rotation.shape}"
                f" and {translation.shape}"
            )
        scale = float(self.scale)
        if not np.isfinite(scale) or scale <= 0:
            raise InvalidInputError(f"Similarity scale must be positive and finite, got {scale}")
        if not (np.all(np.isfinite(rotation)) and np.all(np.isfinite(translation))):
            raise InvalidInputError("Similarity rotation/translation contain NaN or inf")
        rotation.setflags(write=False)
        translation.setflags(write=False)
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "rotation", rotation)
        object.__setattr__(self, "translation", translation)

    @classmethod
    def identity(cls) -> Similarity:
        """The identity transform."""
        return cls(1.0, np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> Similarity:
        """Build from a (4, 4) homogeneous matrix ``[[sR, t], [0, 1]]``.

        Raises
        ------
        InvalidInputError
            If the upper-left block is not a positive multiple of a proper rotation.
        """
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise InvalidInputError(f"expected a (4, 4) matrix, got {m.shape}")
        block = m[:3, :3]
        det = np.linalg.det(block)
        if not np.isfinite(det) or det <= 0:
            raise InvalidInputError("matrix is not a similarity (non-positive determinant)")
        scale = det ** (1.0 / 3.0)
        rotation = block / scale
        # Tolerance is loose enough for matrices written with ~7 significant digits.
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-5):
            raise InvalidInputError("matrix is not a similarity (block is not s·R)")
        u, _, vt = np.linalg.svd(rotation)
        return cls(scale, u @ vt, m[:3, 3])

    @classmethod
    def from_rotvec(
        cls, scale: float, rotvec: np.ndarray, translation: np.ndarray
    ) -> Similarity:
        """Build from a scale, a rotation vector (axis · angle, radians) and a translation."""
        rot = Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64).reshape(3)).as_matrix()
        return cls(scale, rot, translation)

    @property
    def rotvec(self) -> np.ndarray:
        """(3,) rotation vector (axis · angle in radians)."""
        return Rotation.from_matrix(self.rotation).as_rotvec()

    @property
    def matrix(self) -> np.ndarray:
        """(4, 4) homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points.

        Parameters
        ----------
        points : (..., 3) float
            Points in the source frame.

        Returns
        -------
        (..., 3) float64
            Points in the target frame.
        """
        p = np.asarray(points, dtype=np.float64)
        if p.shape[-1] != 3:
            raise InvalidInputError(f"points must have a last axis of 3, got {p.shape}")
        return self.scale * (p @ self.rotation.T) + self.translation

    def apply_vectors(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate direction vectors (e.g. normals) without scaling or translating them."""
        return np.asarray(vectors, dtype=np.float64) @ self.rotation.T

    def inverse(self) -> Similarity:
        """The inverse transform ``y ↦ (1/s) Rᵀ (y − t)``."""
        rt = self.rotation.T
        inv_s = 1.0 / self.scale
        return Similarity(inv_s, rt, -inv_s * (rt @ self.translation))

    def compose(self, other: Similarity) -> Similarity:
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return Similarity(
            self.scale * other.scale,
            self.rotation @ other.rotation,
            self.scale * (self.rotation @ other.translation) + self.translation,
        )

    def __matmul__(self, other: Similarity) -> Similarity:
        return self.compose(other)


def umeyama(
    source: np.ndarray,
    target: np.ndarray,
    weights: np.ndarray | None = None,
    *,
    with_scale: bool = True,
    scale_bounds: tuple[float, float] | None = None,
) -> Similarity:
    """Weighted least-squares similarity mapping ``source`` onto ``target`` (Umeyama 1991).

    Minimises ``Σ w_i ‖s R x_i + t − y_i‖²`` over proper rotations ``R`` (det = +1).

    Parameters
    ----------
    source, target : (P, 3) float
        Corresponding points, P ≥ 3 (not all collinear for a unique rotation).
    weights : (P,) float, optional
        Non-negative weights; at least three must be positive.
    with_scale : bool
        Estimate the scale; otherwise it is fixed to 1 (rigid).
    scale_bounds : (float, float), optional
        Keep the scale in ``[low, high]``. The optimal rotation does not depend on the
        scale and the energy is quadratic in it, so clipping gives the exact constrained
        optimum.

    Returns
    -------
    Similarity
        The transform with ``apply(source) ≈ target``.
    """
    x = as_points(source, "source", rows="P", finite=True)
    y = as_points(target, "target", rows="P", finite=True)
    if x.shape != y.shape:
        raise InvalidInputError(f"source {x.shape} and target {y.shape} differ in shape")
    if weights is None:
        w = np.ones(len(x))
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(x),) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise InvalidInputError("weights must be (P,) finite and non-negative")
    if np.count_nonzero(w > 0) < 3:
        raise InvalidInputError("umeyama needs at least 3 points with positive weight")
    w = w / w.sum()
    mx = w @ x
    my = w @ y
    xc = x - mx
    yc = y - my
    cov = (yc * w[:, None]).T @ xc
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0
    rotation = (u * sign) @ vt
    if with_scale:
        var_x = float(w @ np.einsum("ij,ij->i", xc, xc))
        if var_x <= 0:
            raise InvalidInputError("source points are all identical; scale is undefined")
        scale = float((d * sign).sum() / var_x)
        if scale <= 0:
            raise InvalidInputError("degenerate correspondences: estimated scale is not positive")
        if scale_bounds is not None:
            scale = float(np.clip(scale, *scale_bounds))
    else:
        scale = 1.0
    translation = my - scale * (rotation @ mx)
    return Similarity(scale, rotation, translation)


# ------------------------------------------------------------ the small-similarity step
# Every Gauss–Newton pose update in facefit (ICP, the joint pose + shape refinement of the
# automatic alignment, the frame fit and the joint personalisation step) linearises the
# same small motion about a centre c,
#     U(y) = e^σ R(ω) (y − c) + c + τ ≈ y + ω × (y − c) + σ (y − c) + τ,
# in the unknowns (ω, τ[, σ]), and applies the solved step as the exact similarity
# :func:`similarity_increment`. The columns and rows below are its Jacobian.


def increment_jacobian(points: np.ndarray, centre: np.ndarray, *,
                       with_scale: bool) -> np.ndarray:
    """Jacobian of the small motion ``U`` at ``(ω, τ, σ) = 0`` for each point.

    Parameters
    ----------
    points : (N, 3) float
        Points ``y`` (the frame ``U`` acts in).
    centre : (3,) float
        Centre ``c`` of the motion.
    with_scale : bool
        Include the scale column ``σ``.

    Returns
    -------
    (N, 3, q) float64
        ``q = 7`` with scale, else 6. Columns: rotation ``ω`` (``∂/∂ω (ω × v) = −[v]×``),
        translation ``τ`` (the identity) and scale ``σ`` (``v``), where ``v = y − c``.
    """
    v = points - centre
    q = 7 if with_scale else 6
    out = np.zeros((len(points), 3, q))
    # e_j × v for the unit axes e_j
    out[:, 0, 1], out[:, 0, 2] = v[:, 2], -v[:, 1]
    out[:, 1, 0], out[:, 1, 2] = -v[:, 2], v[:, 0]
    out[:, 2, 0], out[:, 2, 1] = v[:, 1], -v[:, 0]
    out[:, [0, 1, 2], [3, 4, 5]] = 1.0
    if with_scale:
        out[:, :, 6] = v
    return out


def increment_plane_rows(offsets: np.ndarray, normals: np.ndarray, *,
                         with_scale: bool) -> np.ndarray:
    """Point-to-plane rows ``nᵀ ∂U/∂(ω, τ[, σ])`` at 0: ``[v × n, n, n·v]``.

    Parameters
    ----------
    offsets : (N, 3) float
        ``v = y − c``: the points relative to the centre of the motion.
    normals : (N, 3) float
        Plane normals ``n``.
    with_scale : bool
        Include the scale column.

    Returns
    -------
    (N, q) float64
        ``q = 7`` with scale, else 6.
    """
    columns = [np.cross(offsets, normals), normals]
    if with_scale:
        columns.append(np.einsum("ij,ij->i", normals, offsets)[:, None])
    return np.concatenate(columns, axis=1)


def similarity_increment(step: np.ndarray, centre: np.ndarray) -> Similarity:
    """The similarity ``y ↦ e^σ R(ω)(y − c) + c + τ`` of a solved step.

    Parameters
    ----------
    step : (6,) or (7,) float
        ``(ω, τ)`` or ``(ω, τ, σ)``: rotation vector (rad), translation, log scale.
    centre : (3,) float
        Centre ``c`` the step was linearised about.

    Returns
    -------
    Similarity
        In the frame of ``centre``; compose it after the current pose.
    """
    rotation = Rotation.from_rotvec(step[:3]).as_matrix()
    scale = float(np.exp(step[6])) if len(step) > 6 else 1.0   # 1 + σ to first order, > 0
    return Similarity(scale, rotation, centre + step[3:6] - scale * (rotation @ centre))


def point_to_plane_step(
    points: np.ndarray, targets: np.ndarray, normals: np.ndarray, weights: np.ndarray, *,
    with_scale: bool, point_weight: float = 0.01,
) -> Similarity:
    """One linearised step minimising ``Σ w[(n·(U(y) − t))² + λ‖U(y) − t‖²]`` over a small
    similarity ``U`` about the weighted centroid ``ȳ`` of the points.

    The point-to-point term (``λ = point_weight``) keeps tangential sliding and scale
    determined on nearly flat patches.

    Parameters
    ----------
    points : (P, 3) float
        Points ``y`` to move.
    targets : (P, 3) float
        Their matched surface points ``t``.
    normals : (P, 3) float
        Unit surface normals ``n`` at the targets.
    weights : (P,) float
        Non-negative weights, not all zero.
    with_scale : bool
        Solve for the scale too.
    point_weight : float
        ``λ``.

    Returns
    -------
    Similarity
        ``U``, in the frame of ``points``.
    """
    y, c, n, w = points, targets, normals, weights
    wn = w / w.sum()
    centre = wn @ y
    yc = y - centre
    r_plane = np.einsum("ij,ij->i", y - c, n)
    cols = 7 if with_scale else 6
    a_plane = increment_plane_rows(yc, n, with_scale=with_scale)
    a_point = increment_jacobian(y, centre, with_scale=with_scale)
    r_point = (y - c).reshape(-1)
    sw = np.sqrt(wn)
    lam = np.sqrt(point_weight)
    a_point = (a_point * (lam * sw)[:, None, None]).reshape(-1, cols)
    a = np.concatenate([a_plane * sw[:, None], a_point])
    b = -np.concatenate([r_plane * sw, r_point * np.repeat(lam * sw, 3)])
    x, *_ = np.linalg.lstsq(a, b, rcond=None)
    return similarity_increment(x, centre)
