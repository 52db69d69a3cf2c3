"""The joint Gauss–Newton step over coefficients and scan poses, point-to-plane.

One outer iteration of personalisation (and of pass 2's coefficient half-step) fixes the
correspondences of every scan ``k`` and linearises both the model and the rigid motion of
the model relative to the scan around the current point:

    m_k(Δ) ≈ m_k + J_θ Δθ + J_ψ Δψ_k + J_p,k δ_k

with ``J_p,k`` the Jacobian of a small rigid motion (rotation ``ω`` and translation ``τ``
about the centroid ``g_k`` of the matched points, optionally a scale ``σ``):
``T(x) = (1 + σ) R(ω) (x − g) + g + τ``. The energy

    Σ_k [ Σ_i a_ki ‖T(m_ki) − c_ki‖² + Σ_i b_ki (n_kiᵀ T(m_ki) − n_kiᵀ p_ki)² ] + priors

is then quadratic in ``x = (Δθ, Δψ_1..Δψ_K, δ_1..δ_K)`` and minimised exactly under the
coefficient bounds (:func:`facefit.fitting.bounded_qp.solve_bounded_quadratic`).

Why point-to-plane and why jointly: the data term is a distance to a *surface*. A point
target ``c = p`` held fixed for the iteration behaves like a spring that keeps each vertex
where it slid to, so the tangential placement of the face (where the lips, the nose tip
and the eye corners sit on the scan) converges at the slow rate of point-to-point ICP; the
plane residual ``nᵀ(m − p)`` leaves tangential motion free, so the coefficients and the
poses go straight to where the shape of the whole face fits. Solving the poses in the same
system matters for the same reason: a pose step with the shape fixed and a shape step with
the pose fixed trade along the directions where the two are nearly interchangeable.

The pose increments move the model against the scan targets, so they enter only the data
rows. The Laplacian detail term regularises the offsets ``U*`` alone (the detail the model
cannot express), so it does not enter this step; see :func:`normal_offset_step`.

Point targets ``(a, c)`` carry everything that is a point pair rather than a surface: the
closest-vertex branch of point clouds, landmarks and the folded scan-to-model term.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.sparse as sp

from facefit.fitting.bounded_qp import solve_bounded_quadratic
from facefit.fitting.solver import CoefficientBounds, Jacobians, factor_spd
from facefit.geometry.transforms import Similarity, increment_jacobian, similarity_increment

#: Prior weight on each pose increment (per unit of rotation in radians and of translation
#: in mm): only keeps the system definite when a scan barely constrains a direction.
POSE_PRECISION = 1e-6


@dataclasses.dataclass
class ScanData:
    """The linearised data of one scan for one joint step (model frame, mm).

    Attributes
    ----------
    instance : (N, 3)
        The current instance ``m_k`` (with any fixed offsets ``U*``) on the fitted mesh.
    jacobians : Jacobians
        ``J_θ``, ``J_ψ`` at the current coefficients (shared by all scans of a linear
        model: pass the same object).
    point_weights : (N,)
        ``a_ki``: weights of point targets (λ included).
    point_targets : (N, 3)
        ``c_ki``; ignored where the weight is 0.
    plane_weights : (N,)
        ``b_ki``: weights of plane pairs (λ included).
    plane_normals : (N, 3)
        Unit normals ``n_ki`` of the scan at the plane pairs.
    plane_points : (N, 3)
        Points ``p_ki`` on the scan planes.
    centre : (3,)
        ``g_k``, the pivot of the pose increment (model frame, mm): near the data's
        centroid for a well-conditioned system, and the same for every step that reuses
        a Hessian (the Hessian's pose columns are taken about it).
    """

    instance: np.ndarray
    jacobians: Jacobians
    point_weights: np.ndarray
    point_targets: np.ndarray
    plane_weights: np.ndarray
    plane_normals: np.ndarray
    plane_points: np.ndarray
    centre: np.ndarray


@dataclasses.dataclass(frozen=True)
class JointPriors:
    """Priors of the joint step besides the coefficient Gaussians and bounds.

    Attributes
    ----------
    bounds : CoefficientBounds
        Gaussian precisions and box bounds of ``θ`` and ``ψ`` (``pinned`` holds stacked
        values to keep fixed, e.g. a designated neutral's ``ψ = 0``).
    expression_sparsity : (n_ex,)
        ``ℓ_j`` of the sparsity term ``Σ_k Σ_j ℓ_j ψ_kj`` (an L1 norm for weights bounded
        below by 0; it is linear inside the bounded solve).
    with_scale : bool
        Also estimate a scale increment per scan.
    scale_bounds : list of (float, float), optional
        Per scan, the allowed range of the pose scale (with ``with_scale``).
    """

    bounds: CoefficientBounds
    expression_sparsity: np.ndarray
    with_scale: bool = False
    scale_bounds: tuple | None = None


def _rows_along(jacobians: Jacobians, rows: np.ndarray, normals: np.ndarray, *,
                identity: bool = True) -> np.ndarray:
    """``nᵢᵀ [J_θ | J_ψ]ᵢ`` ``(M, n_id + n_ex)`` float32 at fitted-mesh vertices ``rows``
    ``(M,)`` for (not necessarily unit) normals ``(M, 3)``; ``nᵢᵀ J_ψ,ᵢ`` ``(M, n_ex)``
    without the ``identity`` columns."""
    coordinates = (jacobians.fitted_coordinates if identity
                   else jacobians.fitted_expression_coordinates)
    block = np.take(coordinates, rows, axis=0)                           # (M, 3, K)
    return np.matmul(normals.astype(np.float32)[:, None, :], block)[:, 0]


def _gram_of_rows(rows: np.ndarray) -> np.ndarray:
    """``RᵀR`` ``(K, K)`` float64 of float32 rows ``R`` ``(M, K)`` (one symmetric rank-M
    update, half the products of a general matrix product)."""
    from scipy.linalg.blas import ssyrk

    upper = ssyrk(1.0, rows.T, trans=0).astype(np.float64)   # rows.T is Fortran-ordered
    return np.triu(upper) + np.triu(upper, 1).T


def _pose_rows(points: np.ndarray, centre: np.ndarray, normals: np.ndarray, *,
               with_scale: bool) -> np.ndarray:
    """``nᵢᵀ J_p,i`` ``(M, q)``: the plane rows of the small motion about ``centre`` at
    ``points`` ``(M, 3)`` for normals ``(M, 3)``, without the ``(M, 3, q)`` Jacobian: with
    ``v = y − c``, ``nᵀ(ω × v) = ω · (v × n)``, then ``n`` (translation) and ``nᵀv`` (scale)."""
    v = points - centre
    parts = [np.cross(v, normals), normals]
    if with_scale:
        parts.append(np.einsum("ij,ij->i", v, normals)[:, None])
    return np.concatenate(parts, axis=1)


def _pull_back(jacobians: Jacobians, field: np.ndarray) -> np.ndarray:
    """``[J_θ | J_ψ]ᵀ f`` ``(n_id + n_ex, q)`` for a fitted-mesh field ``f`` ``(N, 3, q)``;
    only the Jacobians' vertices the field reaches are read (point pairs are few)."""
    n, q = field.shape[0], field.shape[2]
    flat = field.reshape(n, 3 * q)
    if jacobians.lift is not None:
        flat = jacobians.lift.T @ flat
    used = np.flatnonzero(np.any(flat != 0, axis=1))
    basis = jacobians.basis
    return basis[used].reshape(-1, basis.shape[2]).T @ flat[used].reshape(-1, q)


@dataclasses.dataclass
class JointStep:
    """Result of :func:`joint_step`.

    Attributes
    ----------
    identity : (n_id,)
    expressions : (K, n_ex)
    motions : list of Similarity
        Per scan, the model-frame motion ``T_k``; the new pose is ``pose_k ∘ T_k``.
    hessian : (P, P)
        The Gauss–Newton Hessian of the step.
    """

    identity: np.ndarray
    expressions: np.ndarray
    motions: list[Similarity]
    hessian: np.ndarray


def _layout(n_id: int, n_ex: int, n_scans: int, q: int):
    ex = [slice(n_id + k * n_ex, n_id + (k + 1) * n_ex) for k in range(n_scans)]
    start = n_id + n_scans * n_ex
    pose = [slice(start + k * q, start + (k + 1) * q) for k in range(n_scans)]
    return ex, pose, start + n_scans * q


def _identity_pinned(priors: JointPriors, n_id: int) -> bool:
    """Whether the step holds every identity coefficient at a given value."""
    pinned = priors.bounds.pinned
    return pinned is not None and bool(np.isfinite(pinned[:n_id]).all())


def joint_hessian(scans: list[ScanData], priors: JointPriors) -> np.ndarray:
    """The Gauss–Newton Hessian ``(P, P)`` in ``(θ, ψ_1..ψ_K, δ_1..δ_K)``, priors included.

    When the priors pin the whole identity (personalisation's pass 2), the step cannot move
    it, so its rows and columns are left at the prior alone (the coupling with the free
    unknowns multiplies a zero step): the plane rows then carry the ``n_ex`` expression
    columns instead of all ``n_id + n_ex`` (the subdivided model's 13k plane rows: 52 of
    270 columns).
    """
    jac0 = scans[0].jacobians
    n_id, n_ex, n_scans = jac0.n_identity, jac0.n_expression, len(scans)
    q = 7 if priors.with_scale else 6
    ex, pose, size = _layout(n_id, n_ex, n_scans, q)
    hessian = np.zeros((size, size))
    with_identity = not _identity_pinned(priors, n_id)
    shared = all(s.jacobians is jac0 for s in scans)
    metrics = [s.jacobians.coarse(sp.diags(s.point_weights, format="csr")) for s in scans]
    if shared and with_identity:
        hessian[:n_id, :n_id] = jac0.gram(sum(metrics), 0, 0)
    for k, (s, metric) in enumerate(zip(scans, metrics, strict=True)):
        jac = s.jacobians
        if with_identity:
            if not shared:
                hessian[:n_id, :n_id] += jac.gram(metric, 0, 0)
            cross = jac.gram(metric, 0, 1)
            hessian[:n_id, ex[k]] += cross
            hessian[ex[k], :n_id] += cross.T
        hessian[ex[k], ex[k]] += jac.gram(metric, 1, 1)
        # point targets' pose columns (point pairs are few: landmarks, cloud vertices)
        points = np.flatnonzero(s.point_weights > 0)
        columns = increment_jacobian(s.instance[points], s.centre,
                                     with_scale=priors.with_scale)
        weighted = s.point_weights[points, None, None] * columns
        field = np.zeros((len(s.instance), 3, q))
        field[points] = weighted
        coupling = _pull_back(jac, field)                         # (n_id + n_ex, q)
        pp = np.einsum("ncq,ncr->qr", columns, weighted)
        # plane pairs: one row each, whitened by sqrt(b) so the block is one rank-M update
        rows = np.flatnonzero(s.plane_weights > 0)
        if len(rows):
            root = np.sqrt(s.plane_weights[rows])
            n = s.plane_normals[rows] * root[:, None]
            # (M, n_id + n_ex) float32, or (M, n_ex) with the identity pinned
            coefficient_rows = _rows_along(jac, rows, n, identity=with_identity)
            pose_rows = _pose_rows(s.instance[rows], s.centre, n,
                                   with_scale=priors.with_scale)  # (M, q)
            block = _gram_of_rows(coefficient_rows)
            pulled = (pose_rows.T @ coefficient_rows.astype(np.float64)).T
            if with_identity:
                hessian[:n_id, :n_id] += block[:n_id, :n_id]
                hessian[:n_id, ex[k]] += block[:n_id, n_id:]
                hessian[ex[k], :n_id] += block[n_id:, :n_id]
                hessian[ex[k], ex[k]] += block[n_id:, n_id:]
                coupling = coupling + pulled
            else:
                hessian[ex[k], ex[k]] += block
                coupling[n_id:] += pulled
            pp = pp + pose_rows.T @ pose_rows
        if with_identity:
            hessian[:n_id, pose[k]] = coupling[:n_id]
            hessian[pose[k], :n_id] = coupling[:n_id].T
        hessian[ex[k], pose[k]] = coupling[n_id:]
        hessian[pose[k], ex[k]] = coupling[n_id:].T
        hessian[pose[k], pose[k]] = pp
    precision, _, _ = priors.bounds.stacked(n_scans)
    diagonal = np.concatenate([precision, np.full(n_scans * q, POSE_PRECISION)])
    hessian[np.diag_indices_from(hessian)] += diagonal
    return hessian


def joint_gradient(scans: list[ScanData], priors: JointPriors, identity: np.ndarray,
                   expressions: np.ndarray) -> np.ndarray:
    """Half the energy's gradient ``(P,)`` at the current point (``δ = 0``)."""
    jac0 = scans[0].jacobians
    n_id, n_ex, n_scans = jac0.n_identity, jac0.n_expression, len(scans)
    q = 7 if priors.with_scale else 6
    ex, pose, size = _layout(n_id, n_ex, n_scans, q)
    gradient = np.zeros(size)
    for k, s in enumerate(scans):
        m = s.instance
        plane_residual = s.plane_weights * np.einsum("ij,ij->i", s.plane_normals,
                                                     m - s.plane_points)
        # point and plane residuals as one force field on the vertices
        force = (s.point_weights[:, None] * (m - s.point_targets)
                 + plane_residual[:, None] * s.plane_normals)
        g_id, g_ex = s.jacobians.transpose(force)
        gradient[:n_id] += g_id
        gradient[ex[k]] = g_ex
        columns = increment_jacobian(m, s.centre, with_scale=priors.with_scale)
        gradient[pose[k]] = np.einsum("ncq,nc->q", columns, force)
    precision, _, _ = priors.bounds.stacked(n_scans)
    current = np.concatenate([identity, np.asarray(expressions).ravel()])
    gradient[: n_id + n_scans * n_ex] += precision * current
    gradient[n_id: n_id + n_scans * n_ex] += 0.5 * np.tile(priors.expression_sparsity,
                                                           n_scans)
    return gradient


def joint_step(scans: list[ScanData], priors: JointPriors, identity: np.ndarray,
               expressions: np.ndarray, poses: list[Similarity]) -> JointStep:
    """One exact Gauss–Newton step (the exact minimiser of the linearised energy).

    Parameters
    ----------
    scans : list of ScanData
        One per scan, linearised at the current point.
    priors : JointPriors
    identity : (n_id,)
    expressions : (K, n_ex)
        The current coefficients.
    poses : list of Similarity
        Current poses (model → scan); only their scale is read, for the scale bounds.

    Returns
    -------
    JointStep
    """
    n_id = len(identity)
    n_scans, n_ex = np.shape(expressions)
    q = 7 if priors.with_scale else 6
    hessian = joint_hessian(scans, priors)
    gradient = joint_gradient(scans, priors, identity, expressions)
    _, lower, upper = priors.bounds.stacked(n_scans)
    current = np.concatenate([identity, np.asarray(expressions).ravel()])
    pose_lower = np.full((n_scans, q), -np.inf)
    pose_upper = np.full((n_scans, q), np.inf)
    if priors.with_scale and priors.scale_bounds is not None:
        for k, (pose, (low, high)) in enumerate(zip(poses, priors.scale_bounds, strict=True)):
            pose_lower[k, 6] = np.log(low / pose.scale)
            pose_upper[k, 6] = np.log(high / pose.scale)
    lo = np.concatenate([lower - current, pose_lower.ravel()])
    hi = np.concatenate([upper - current, pose_upper.ravel()])
    hi = np.maximum(hi, lo)
    size = len(lo)
    at_lower = np.zeros(size, bool)
    at_upper = np.zeros(size, bool)
    at_lower[: len(current)] = current <= lower
    at_upper[: len(current)] = current >= upper
    step = solve_bounded_quadratic(hessian, -gradient, lo, hi, active=(at_lower, at_upper))
    coefficients = current + step[: len(current)]
    motions = [similarity_increment(step[len(current) + k * q: len(current) + (k + 1) * q],
                              s.centre) for k, s in enumerate(scans)]
    return JointStep(coefficients[:n_id], coefficients[n_id:].reshape(n_scans, n_ex),
                     motions, hessian)


def joint_energy(scans: list[ScanData], priors: JointPriors, identity: np.ndarray,
                 expressions: np.ndarray, instances: list[np.ndarray] | None = None) -> float:
    """The step's quadratic energy at the current point, or with the instances replaced
    by ``instances`` (``(N, 3)`` per scan, e.g. moved by their motions); for tests."""
    precision, _, _ = priors.bounds.stacked(len(scans))
    current = np.concatenate([identity, np.asarray(expressions).ravel()])
    energy = float(np.sum(precision * current**2))
    energy += float(np.sum(priors.expression_sparsity * np.asarray(expressions)))
    for k, s in enumerate(scans):
        m = s.instance if instances is None else instances[k]
        diff = m - s.point_targets
        energy += float(np.einsum("i,ij,ij->", s.point_weights, diff, diff))
        plane = np.einsum("ij,ij->i", s.plane_normals, m - s.plane_points)
        energy += float(np.sum(s.plane_weights * plane**2))
    return energy


def normal_offset_step(scans: list[ScanData], operator: sp.csr_matrix, directions: np.ndarray,
                       offsets: np.ndarray, *, regularizer_weights: np.ndarray,
                       offset_weight: float | np.ndarray) -> np.ndarray:
    """Exact minimiser over per-vertex offsets along fixed directions, the rest fixed.

    ``U* = s ⊙ d``: one scalar ``s_i`` per vertex along the unit direction ``d_i`` (the
    personalised neutral's normal). Detail along the normal is what a person adds to a
    model; a tangential offset would only slide vertices along the surface, which the data
    term cannot see and which moves features away from their semantic place. With the IRLS
    weights ``ω`` of the Charbonnier detail term ``Φ(L U*)`` fixed, the energy

        Σ_k [data_k(m_k + s ⊙ d)] + Σ_i ω_i ‖(L (s ⊙ d))_i‖² + μ ‖s‖²

    is quadratic in ``s`` with an ``N × N`` sparse SPD matrix (the data weights projected
    on ``d``, ``Σ_c D_c Lᵀ Ω L D_c``, ``μ I``), solved by one sparse Cholesky factorisation.

    Parameters
    ----------
    scans : list of ScanData
        Linearised at the current point; ``instance`` includes the current offsets.
    operator : (N, N) sparse
        The detail operator ``L``.
    directions : (N, 3)
        Unit directions ``d``.
    offsets : (N,)
        The current ``s`` (mm), contained in every ``instance``.
    regularizer_weights : (N,)
        ``ω`` (γ and the scan count included).
    offset_weight : float or (N,)
        ``μ``, per vertex when an array (IRLS weights of a robust amplitude prior).

    Returns
    -------
    (N,)
        The new ``s`` (mm).
    """
    n = len(directions)
    diagonal = np.broadcast_to(np.asarray(offset_weight, dtype=np.float64), (n,)).copy()
    rhs = np.zeros(n)
    for s in scans:
        base = s.instance - offsets[:, None] * directions
        along = np.einsum("ij,ij->i", s.plane_normals, directions)
        diagonal += s.point_weights + s.plane_weights * along**2
        rhs += s.point_weights * np.einsum("ij,ij->i", directions, s.point_targets - base)
        rhs += s.plane_weights * along * np.einsum("ij,ij->i", s.plane_normals,
                                                   s.plane_points - base)
    weighted = sp.diags(np.sqrt(regularizer_weights)) @ operator
    stacked = sp.vstack([weighted @ sp.diags(directions[:, c]) for c in range(3)])
    matrix = (stacked.T @ stacked + sp.diags(diagonal)).tocsr()
    return factor_spd(matrix)(rhs[:, None])[:, 0]
