"""The solver's building blocks, and the point-target reference solver.

What the fit uses from here: :class:`Jacobians` (model Jacobians, possibly lifted from a
coarse mesh), :class:`CoefficientBounds`, the bounded dense solve
:func:`solve_bounded_quadratic` and the sparse Cholesky :func:`factor_spd`; the steps of
personalisation and tracking are :mod:`facefit.fitting.joint` (point-to-plane, joint with
the poses, ``U*`` along the normals) and :mod:`facefit.fitting.frame_fit`.

The rest of this module is the earlier point-target formulation, kept as the reference the
tests check the exact Schur and alternating pass-2 solves against (to be folded into the
joint step's tests or removed with the layout rework). In it, one outer iteration fixes
the correspondences (targets ``c_k``, weights ``w_k``) and the IRLS weights ``ω_k`` of
every scan ``k`` and linearises the model around the current coefficients,
``m_k ≈ o_k + B_k a_k + u`` with ``a_k = (θ, ψ_k)`` and ``B_k = [J_θ | J_ψ]`` (for a
linear model ``o_k = S`` and ``B_k = [U | V]`` exactly). The energy

    Σ_k Σ_i w_ki ‖m_ki − c_ki‖² + ω_ki ‖(L(m_k − S))_i‖²  +  priors  +  μ ‖u‖²

is then quadratic and is minimised exactly:

- pass 1 (:func:`solve_coefficients`): over ``a = (θ, ψ_1..ψ_K)`` with ``u`` fixed, a dense
  ``P × P`` system, ``P = n_id + K n_ex``;
- pass 2: jointly over ``a`` and the shared offsets ``u = U*`` ``(N, 3)``. Because every
  data target is a point (the paper's closest vertex or plane projection, held fixed for
  the iteration), the ``u``-block ``A = Σ_k (W_k + Lᵀ Ω_k L) + μ I`` is the same ``N × N``
  matrix for the three coordinates and is factored once (sparse Cholesky, CHOLMOD).
  :func:`solve_coefficients_and_offsets` is the exact Schur-complement solve (``3P``
  right-hand sides of ``A⁻¹ H_ua``); :func:`alternate_coefficients_and_offsets`, used by
  the fit, reaches the same minimiser by exact block steps with 3 right-hand sides.

The dense blocks are ``Jᵀ (M_k ⊗ I₃) J`` with the sparse per-scan metric
``M_k = W_k + Lᵀ Ω_k L``, formed on the coarse mesh when the fitted model is a subdivided one
(:class:`Jacobians` with a ``lift``).

Box bounds on coefficients (blendshape weights in ``[0, 1]``) are handled exactly on the
small dense (reduced) system by a primal–dual active-set method
(:func:`solve_bounded_quadratic`). A bilinear (multilinear) model is stepped one block at
a time through :attr:`CoefficientBounds.pinned`, which makes each step exact.
Weights passed in already include λ and γ/2.
"""

from __future__ import annotations

import dataclasses
import functools
import logging

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp

from facefit.errors import FittingError

log = logging.getLogger(__name__)


class Jacobians:
    """The model Jacobians of one instance, possibly formed on a coarser mesh.

    Parameters
    ----------
    identity : (n, 3, n_id)
        ``J_θ`` on the Jacobians' mesh (mm per unit coefficient).
    expression : (n, 3, n_ex)
        ``J_ψ``.
    lift : (N, n) sparse, optional
        Maps the Jacobians' mesh onto the fitted one. A subdivided model's bases are exactly
        ``lift @`` the coarse ones (midpoint subdivision), so every product the solver needs
        is formed on the coarse mesh, e.g. ``Jᵀ M J = J_cᵀ (liftᵀ M lift) J_c``, at a
        fraction of the cost and memory. ``None``: the identity (``n = N``).

    For a linear model the Jacobians are constant: build one ``Jacobians`` per pass and
    give the same object to every scan, so the solver can share the identity block.
    """

    def __init__(self, identity: np.ndarray, expression: np.ndarray,
                 lift: sp.spmatrix | None = None):
        self.identity = np.asarray(identity, dtype=np.float64)
        self.expression = np.asarray(expression, dtype=np.float64)
        n = self.identity.shape[0]
        if self.expression.shape[0] != n:
            raise ValueError(f"identity and expression Jacobians have {n} and "
                             f"{self.expression.shape[0]} vertices")
        self.lift = None if lift is None else sp.csr_matrix(lift)
        if self.lift is not None and self.lift.shape[1] != n:
            raise ValueError(f"lift is {self.lift.shape}, the Jacobians have {n} vertices")
        self._lift_t = None if self.lift is None else self.lift.T.tocsr()

    @property
    def n_vertices(self) -> int:
        """Vertices ``N`` of the fitted mesh."""
        return self.identity.shape[0] if self.lift is None else self.lift.shape[0]

    @property
    def n_identity(self) -> int:
        return self.identity.shape[2]

    @property
    def n_expression(self) -> int:
        return self.expression.shape[2]

    def apply(self, identity: np.ndarray, expression: np.ndarray) -> np.ndarray:
        """``J_θ θ + J_ψ ψ`` ``(N, 3)`` on the fitted mesh."""
        out = self.identity @ identity + self.expression @ expression
        return out if self.lift is None else self.lift @ out

    def transpose(self, residual: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(J_θᵀ r, J_ψᵀ r)``, ``(n_id,)`` and ``(n_ex,)``, for ``r`` ``(N, 3)``."""
        r = residual if self._lift_t is None else self._lift_t @ residual
        r = r.reshape(-1)
        return (self.identity.reshape(-1, self.n_identity).T @ r,
                self.expression.reshape(-1, self.n_expression).T @ r)

    def coarse(self, metric: sp.spmatrix) -> sp.csr_matrix:
        """``liftᵀ M lift``: a per-vertex metric ``(N, N)`` pulled back to the Jacobians' mesh."""
        if self.lift is None:
            return sp.csr_matrix(metric)
        return (self._lift_t @ metric @ self.lift).tocsr()

    @functools.cached_property
    def single(self) -> tuple[np.ndarray, np.ndarray]:
        """float32 ``(J_θ, J_ψ)`` flattened to ``(3n, n_id)``, ``(3n, n_ex)``, for Grams."""
        # float32 halves the cost of the dominant products; entries keep ~1e-7 relative
        # accuracy, far below what the Gauss-Newton iteration needs; every solve is float64.
        return tuple(a.reshape(-1, a.shape[2]).astype(np.float32)
                     for a in (self.identity, self.expression))

    def gram(self, metric: sp.csr_matrix, left: int, right: int) -> np.ndarray:
        """``J_leftᵀ (M ⊗ I₃) J_right`` ``(k_l, k_r)`` float64 for a metric on the
        Jacobians' mesh (``left``/``right``: 0 identity, 1 expression)."""
        a, b = self.single[left], self.single[right]
        n = self.identity.shape[0]
        # the metric acts on each coordinate alike: one sparse product on (n, 3 k) columns
        weighted = metric.astype(np.float32) @ b.reshape(n, -1)
        return (a.T @ weighted.reshape(3 * n, -1)).astype(np.float64)

    @functools.cached_property
    def basis(self) -> np.ndarray:
        """``[J_θ | J_ψ]`` ``(n, 3, n_id + n_ex)`` on the Jacobians' mesh."""
        return np.concatenate([self.identity, self.expression], axis=2)

    @functools.cached_property
    def fitted_coordinates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """float32 ``[J_θ | J_ψ]`` rows of each coordinate, ``(N, n_id + n_ex)`` each, on
        the fitted mesh (lifted), for per-vertex rows such as point-to-plane residuals."""
        rows = [np.ascontiguousarray(self.basis[:, c, :], dtype=np.float32) for c in range(3)]
        if self.lift is not None:
            rows = [np.asarray(self.lift @ r, dtype=np.float32) for r in rows]
        return tuple(rows)

    @functools.cached_property
    def basis_gram(self) -> np.ndarray:
        """``BᵀB`` ``(n_id + n_ex, n_id + n_ex)`` of ``B = [J_θ | J_ψ]`` on the fitted mesh."""
        identity_metric = self.coarse(sp.identity(self.n_vertices, format="csr"))
        blocks = [[self.gram(identity_metric, i, j) for j in (0, 1)] for i in (0, 1)]
        return np.block(blocks)


@dataclasses.dataclass
class ScanTerms:
    """The linearised problem of one scan for one outer iteration.

    Attributes
    ----------
    offset : (N, 3)
        ``o_k``: the instance is ``o_k + J_θ θ + J_ψ ψ_k (+ u)`` to first order.
    jacobians : Jacobians
    targets : (N, 3)
        Data targets ``c_k`` in the model frame (mm); ignored where ``weights`` is 0.
    weights : (N,)
        Data weights ``λ w_ki``.
    regularizer_weights : (N,)
        ``γ ω_ki / 2`` (IRLS weights of the Charbonnier regulariser).
    """

    offset: np.ndarray
    jacobians: Jacobians
    targets: np.ndarray
    weights: np.ndarray
    regularizer_weights: np.ndarray

    def metric(self, operator: sp.csr_matrix) -> sp.csr_matrix:
        """``W + Lᵀ Ω L`` ``(N, N)``: the energy's quadratic form per coordinate."""
        return (operator.T @ sp.diags(self.regularizer_weights) @ operator
                + sp.diags(self.weights)).tocsr()

    def residual_force(self, operator: sp.csr_matrix, mean: np.ndarray,
                       instance: np.ndarray) -> np.ndarray:
        """``W (m − c) + Lᵀ Ω L (m − S)`` ``(N, 3)``: half the energy's gradient in ``m``."""
        detail = self.regularizer_weights[:, None] * (operator @ (instance - mean))
        return self.weights[:, None] * (instance - self.targets) + operator.T @ detail


@dataclasses.dataclass(frozen=True)
class CoefficientBounds:
    """Quadratic priors and box bounds on the stacked coefficients ``a``.

    Attributes
    ----------
    identity_precision : (n_id,)
        Weight of ``θ_i²`` in the energy (``β / σ_i²``).
    expression_precision : (n_ex,)
        Weight of ``ψ_kj²`` for every scan.
    identity_lower, identity_upper : (n_id,)
    expression_lower, expression_upper : (n_ex,)
        Bounds on ``θ`` and on every ``ψ_k``.
    pinned : (n_id + K n_ex,), optional
        Stacked values to hold fixed for a step (NaN: free), e.g. one block of a bilinear
        model.
    """

    identity_precision: np.ndarray
    expression_precision: np.ndarray
    identity_lower: np.ndarray
    identity_upper: np.ndarray
    expression_lower: np.ndarray
    expression_upper: np.ndarray
    pinned: np.ndarray | None = None

    def stacked(self, n_scans: int):
        """``(precision, lower, upper)`` each ``(n_id + K n_ex,)`` for ``K`` scans."""
        def stack(a, b):
            return np.concatenate([a, np.tile(b, n_scans)])
        lower = stack(self.identity_lower, self.expression_lower)
        upper = stack(self.identity_upper, self.expression_upper)
        if self.pinned is not None:
            fixed = np.isfinite(self.pinned)
            lower = np.where(fixed, self.pinned, lower)
            upper = np.where(fixed, self.pinned, upper)
        return stack(self.identity_precision, self.expression_precision), lower, upper


def normal_equations(terms: list[ScanTerms], operator: sp.csr_matrix, mean: np.ndarray,
                     bounds: CoefficientBounds, offsets: np.ndarray | None = None):
    """Dense normal equations ``H a = g`` over ``a = (θ, ψ_1..ψ_K)`` with ``U*`` fixed.

    Returns
    -------
    hessian : (P, P)
        Including the priors; it does not depend on ``offsets``.
    gradient : (P,)
    """
    return (coefficient_hessian(terms, operator, bounds),
            coefficient_gradient(terms, operator, mean, offsets))


def coefficient_hessian(terms: list[ScanTerms], operator: sp.csr_matrix,
                        bounds: CoefficientBounds) -> np.ndarray:
    """The ``(P, P)`` Hessian of the energy in ``a = (θ, ψ_1..ψ_K)``, priors included.

    Each block is ``Jᵀ (M_k ⊗ I₃) J`` with the sparse per-scan metric ``M_k = W_k + Lᵀ Ω_k L``
    pulled back to the Jacobians' mesh (:meth:`Jacobians.coarse`). When every scan shares
    one Jacobian (a linear model), the identity block is one product with the metrics
    summed instead of K.
    """
    n_id, n_ex, n_scans = _sizes(terms)
    n_params = n_id + n_scans * n_ex
    hessian = np.zeros((n_params, n_params))
    shared = all(t.jacobians is terms[0].jacobians for t in terms)
    metrics = [t.jacobians.coarse(t.metric(operator)) for t in terms]
    if shared:
        hessian[:n_id, :n_id] = terms[0].jacobians.gram(sum(metrics), 0, 0)
    for k, (t, metric) in enumerate(zip(terms, metrics, strict=True)):
        ex = slice(n_id + k * n_ex, n_id + (k + 1) * n_ex)
        if not shared:
            hessian[:n_id, :n_id] += t.jacobians.gram(metric, 0, 0)
        cross = t.jacobians.gram(metric, 0, 1)
        hessian[:n_id, ex] = cross
        hessian[ex, :n_id] = cross.T
        hessian[ex, ex] = t.jacobians.gram(metric, 1, 1)
    precision, _, _ = bounds.stacked(n_scans)
    hessian[np.diag_indices_from(hessian)] += precision
    return hessian


def coefficient_gradient(terms: list[ScanTerms], operator: sp.csr_matrix, mean: np.ndarray,
                         offsets: np.ndarray | None = None) -> np.ndarray:
    """The right-hand side ``g`` ``(P,)`` of the normal equations in ``a``, ``U*`` fixed."""
    n_id, n_ex, n_scans = _sizes(terms)
    gradient = np.zeros(n_id + n_scans * n_ex)
    for k, t in enumerate(terms):
        base = t.offset if offsets is None else t.offset + offsets
        g_id, g_ex = t.jacobians.transpose(-t.residual_force(operator, mean, base))
        gradient[:n_id] += g_id
        gradient[n_id + k * n_ex: n_id + (k + 1) * n_ex] = g_ex
    return gradient


def solve_bounded_quadratic(hessian: np.ndarray, gradient: np.ndarray, lower: np.ndarray,
                            upper: np.ndarray, *, max_iterations: int = 50,
                            active: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Exact minimiser of ``½ aᵀ H a − gᵀ a`` subject to ``lower ≤ a ≤ upper``.

    The primal–dual active-set method (Hintermüller, Ito & Kunisch 2002): guess which
    variables sit on a bound from the current point and multipliers, solve for the free
    ones with the others clamped, repeat until the guess no longer changes, at which point
    the KKT conditions hold exactly. It usually needs a handful of dense solves, and one or
    two from a good first guess.

    Parameters
    ----------
    hessian : (P, P) symmetric positive definite
    gradient : (P,)
    lower, upper : (P,)
        Bounds (``∓inf`` where unbounded).
    active : ((P,) bool, (P,) bool), optional
        First guess of the variables at their lower and upper bounds (e.g. those at a bound
        before this step); the solution does not depend on it, only the work does.
    """
    n = len(gradient)

    def solve_free(free: np.ndarray, x: np.ndarray) -> np.ndarray:
        x = x.copy()
        rhs = gradient[free] - hessian[np.ix_(free, ~free)] @ x[~free]
        try:
            factor = la.cho_factor(hessian[np.ix_(free, free)], check_finite=False)
        except la.LinAlgError:
            raise FittingError("the normal equations are singular; check that the scans "
                               "overlap the model and that the priors are positive") from None
        x[free] = la.cho_solve(factor, rhs, check_finite=False)
        return x

    def clamped_solve(at_lower, at_upper, x):
        x = solve_free(~(at_lower | at_upper), np.where(at_lower, lower,
                                                        np.where(at_upper, upper, x)))
        multiplier = hessian @ x - gradient
        multiplier[~(at_lower | at_upper)] = 0.0
        return x, multiplier

    if active is None:
        x = solve_free(np.ones(n, bool), np.zeros(n))
        if np.all(x >= lower) and np.all(x <= upper):
            return x
        multiplier = np.zeros(n)
        at_lower = at_upper = np.zeros(n, bool)
        checked = False  # the all-free guess was just rejected; no fixed point to test yet
    else:
        at_lower = np.isfinite(lower) & np.asarray(active[0], bool)
        at_upper = np.isfinite(upper) & np.asarray(active[1], bool) & ~at_lower
        x, multiplier = clamped_solve(at_lower, at_upper, np.zeros(n))
        checked = True
    # c only balances primal and dual units; the method's fixed point does not depend on it
    c = float(np.mean(np.diag(hessian)))
    for _ in range(max_iterations):
        new_lower = np.isfinite(lower) & (multiplier + c * (lower - x) > 0)
        new_upper = np.isfinite(upper) & (multiplier + c * (upper - x) < 0) & ~new_lower
        if checked and np.array_equal(new_lower, at_lower) and np.array_equal(new_upper,
                                                                              at_upper):
            break
        at_lower, at_upper, checked = new_lower, new_upper, True
        x, multiplier = clamped_solve(at_lower, at_upper, x)
    else:
        # PDAS can cycle on problems far from an M-matrix; finish with the monotone
        # primal active-set method from the point reached.
        return _primal_active_set(hessian, gradient, lower, upper, np.clip(x, lower, upper),
                                  solve_free)
    return np.clip(x, lower, upper)


def _primal_active_set(hessian, gradient, lower, upper, x, solve_free,
                       max_iterations: int = 500) -> np.ndarray:
    """Primal active-set iterations from a feasible ``x`` (monotone, slower than PDAS)."""
    bounded = np.isfinite(lower) | np.isfinite(upper)
    at_lower = bounded & (x <= lower)
    at_upper = bounded & (x >= upper)
    bold = True
    for _ in range(max_iterations):
        free = ~(at_lower | at_upper)
        direction = solve_free(free, x) - x
        with np.errstate(divide="ignore", invalid="ignore"):
            to_upper = np.where(direction > 0, (upper - x) / direction, np.inf)
            to_lower = np.where(direction < 0, (lower - x) / direction, np.inf)
        limits = np.where(free, np.minimum(to_upper, to_lower), np.inf)
        alpha = min(1.0, float(limits.min()))
        x = np.clip(x + alpha * direction, lower, upper)
        if alpha < 1.0:
            blocking = free & (limits <= alpha + 1e-12)
            at_upper = at_upper | (blocking & (direction > 0))
            at_lower = at_lower | (blocking & (direction < 0))
            bold = alpha > 1e-12
            continue
        grad = hessian @ x - gradient
        release = (at_lower & (grad < -1e-10)) | (at_upper & (grad > 1e-10))
        if not release.any():
            return x
        if not bold:
            # a bold release just led nowhere (a released variable was pushed straight
            # back by the others): release only the worst, which must move inwards
            release = np.arange(len(x)) == int(np.argmax(np.abs(grad) * release))
        # Otherwise release every bound whose multiplier has the wrong sign at once: the
        # minimiser over the larger free set lies downhill from x, so the energy keeps
        # falling, at far fewer solves than one release per step (from ψ = 0, with every
        # blendshape weight at its bound, that would be hundreds).
        at_lower &= ~release
        at_upper &= ~release
        bold = True
    log.warning("bounded solve stopped after %d active-set iterations", max_iterations)
    return x


def _split(solution: np.ndarray, n_id: int, n_ex: int, n_scans: int):
    return solution[:n_id], solution[n_id:].reshape(n_scans, n_ex)


def _sizes(terms: list[ScanTerms]) -> tuple[int, int, int]:
    return terms[0].jacobians.n_identity, terms[0].jacobians.n_expression, len(terms)


def coefficient_energy_gradient(terms: list[ScanTerms], operator: sp.csr_matrix,
                                mean: np.ndarray, bounds: CoefficientBounds,
                                identity: np.ndarray, expressions: np.ndarray,
                                offsets: np.ndarray | None = None) -> np.ndarray:
    """Half the gradient ``(P,)`` of the quadratic energy with respect to ``a`` at ``a``."""
    n_id, n_ex, n_scans = _sizes(terms)
    gradient = np.zeros(n_id + n_scans * n_ex)
    for k, (t, psi) in enumerate(zip(terms, expressions, strict=True)):
        m = t.offset + t.jacobians.apply(identity, psi)
        if offsets is not None:
            m = m + offsets
        g_id, g_ex = t.jacobians.transpose(t.residual_force(operator, mean, m))
        gradient[:n_id] += g_id
        gradient[n_id + k * n_ex: n_id + (k + 1) * n_ex] = g_ex
    precision, _, _ = bounds.stacked(n_scans)
    return gradient + precision * np.concatenate([identity, np.asarray(expressions).ravel()])


def solve_coefficients(terms: list[ScanTerms], operator: sp.csr_matrix, mean: np.ndarray,
                       bounds: CoefficientBounds, *, offsets: np.ndarray | None = None,
                       hessian: np.ndarray | None = None, identity: np.ndarray | None = None,
                       expressions: np.ndarray | None = None):
    """Pass-1 step: minimiser over ``θ`` and every ``ψ_k`` with ``U*`` fixed.

    With ``hessian=None`` this is the exact minimiser of the quadratic. A Hessian computed
    at an earlier iteration (the weights change little between outer iterations) can be
    passed together with the current ``identity`` and ``expressions``: the step then uses
    the exact gradient at the current point with that Hessian, a modified Newton step whose
    fixed points are exactly the minimisers, at a fraction of the cost.

    Parameters
    ----------
    terms : list of ScanTerms
        One per scan.
    operator : (N, N) sparse
        The detail operator ``L``.
    mean : (N, 3)
        The model mean ``S`` the detail deviation is measured against.
    bounds : CoefficientBounds
    offsets : (N, 3), optional
        A fixed ``U*`` added to every instance.
    hessian : (P, P), optional
        Reuse this Hessian (from :func:`coefficient_hessian`).
    identity, expressions : (n_id,), (K, n_ex), optional
        The current point; required with ``hessian``.

    Returns
    -------
    identity : (n_id,)
    expressions : (K, n_ex)
    """
    n_id, n_ex, n_scans = _sizes(terms)
    _, lower, upper = bounds.stacked(n_scans)
    if hessian is None:
        hessian = coefficient_hessian(terms, operator, bounds)
        gradient = coefficient_gradient(terms, operator, mean, offsets)
        return _split(solve_bounded_quadratic(hessian, gradient, lower, upper), n_id, n_ex,
                      n_scans)
    current = np.concatenate([identity, np.asarray(expressions).ravel()])
    gradient = coefficient_energy_gradient(terms, operator, mean, bounds, identity,
                                           expressions, offsets)
    # coefficients at a bound now mostly stay there: a first guess that saves PDAS rounds
    step = solve_bounded_quadratic(hessian, -gradient, lower - current, upper - current,
                                   active=(current <= lower, current >= upper))
    return _split(current + step, n_id, n_ex, n_scans)


def factor_spd(matrix: sp.spmatrix):
    """Sparse Cholesky solve function of an SPD matrix (cholespy, i.e. CHOLMOD)."""
    import cholespy

    matrix = sp.csr_matrix(matrix)
    matrix.sort_indices()
    solver = cholespy.CholeskySolverD(matrix.shape[0], matrix.indptr.astype(np.int32),
                                      matrix.indices.astype(np.int32),
                                      matrix.data.astype(np.float64), cholespy.MatrixType.CSR)

    def solve(rhs: np.ndarray) -> np.ndarray:
        rhs = np.ascontiguousarray(rhs, dtype=np.float64)
        out = np.zeros_like(rhs)
        solver.solve(rhs, out)
        return out

    return solve


def offset_system(terms: list[ScanTerms], operator: sp.csr_matrix, offset_weight: float):
    """The ``u``-block ``A = Σ_k (W_k + Lᵀ Ω_k L) + μ I`` ``(N, N)`` and its solver."""
    weights = sum(t.weights for t in terms) + offset_weight
    regularizer = sum(t.regularizer_weights for t in terms)
    block = (operator.T @ sp.diags(regularizer) @ operator + sp.diags(weights)).tocsr()
    return block, factor_spd(block)


def _offset_rhs(terms, operator, mean, identity, expressions):
    """``g_u − H_ua a`` ``(N, 3)``: the u-block right-hand side with ``a`` fixed."""
    rhs = np.zeros_like(mean)
    for t, psi in zip(terms, expressions, strict=True):
        rhs -= t.residual_force(operator, mean, t.offset + t.jacobians.apply(identity, psi))
    return rhs


def solve_coefficients_and_offsets(terms: list[ScanTerms], operator: sp.csr_matrix,
                                   mean: np.ndarray, bounds: CoefficientBounds, *,
                                   offset_weight: float):
    """Pass-2 step, exact: joint minimiser over ``θ``, every ``ψ_k`` and ``U*`` (Schur).

    The reference solver of pass 2. Its cost is dominated by the ``3P`` right-hand sides
    of ``A⁻¹ H_ua``; :func:`alternate_coefficients_and_offsets` reaches the same minimiser
    for a fraction of that (see its docstring and the convergence test).

    Parameters
    ----------
    terms, operator, mean, bounds
        As for :func:`solve_coefficients`.
    offset_weight : float
        ``μ``, the weight of ``‖U*‖²`` (keeps ``U*`` zero where nothing asks for it and
        makes the ``u``-block positive definite where no scan has data).

    Returns
    -------
    identity : (n_id,)
    expressions : (K, n_ex)
    offsets : (N, 3)
        ``U*``.
    """
    n = len(mean)
    n_id, n_ex, n_scans = _sizes(terms)
    n_params = n_id + n_scans * n_ex
    hessian, gradient = normal_equations(terms, operator, mean, bounds)
    _, lower, upper = bounds.stacked(n_scans)

    coupling = np.zeros((n, 3, n_params))
    gradient_u = np.zeros((n, 3))
    for k, t in enumerate(terms):
        index = np.r_[0:n_id, n_id + k * n_ex: n_id + (k + 1) * n_ex]
        jac = t.jacobians
        basis = np.concatenate([jac.identity, jac.expression], axis=2)
        p = len(index)
        if jac.lift is not None:
            basis = (jac.lift @ basis.reshape(basis.shape[0], -1)).reshape(n, 3, p)
        coupling[:, :, index] += (t.metric(operator) @ basis.reshape(n, 3 * p)).reshape(n, 3, p)
        gradient_u -= t.residual_force(operator, mean, t.offset)
    _, solve = offset_system(terms, operator, offset_weight)

    # One factorisation, 3P + 3 right-hand sides: X = A⁻¹ H_ua and y = A⁻¹ g_u.
    solved = solve(np.concatenate([coupling.reshape(n, 3 * n_params), gradient_u], axis=1))
    x = solved[:, : 3 * n_params].reshape(n, 3, n_params)
    y = solved[:, 3 * n_params:]
    coupling_flat = coupling.reshape(3 * n, n_params)
    reduced = hessian - coupling_flat.T @ x.reshape(3 * n, n_params)
    reduced = 0.5 * (reduced + reduced.T)
    reduced_rhs = gradient - coupling_flat.T @ y.reshape(3 * n)
    solution = solve_bounded_quadratic(reduced, reduced_rhs, lower, upper)
    offsets = y - np.einsum("ncp,p->nc", x, solution)
    identity, expressions = _split(solution, n_id, n_ex, n_scans)
    return identity, expressions, offsets


def alternate_coefficients_and_offsets(terms: list[ScanTerms], operator: sp.csr_matrix,
                                       mean: np.ndarray, bounds: CoefficientBounds,
                                       offsets: np.ndarray, *, offset_weight: float,
                                       sweeps: int = 1, hessian: np.ndarray | None = None,
                                       identity: np.ndarray | None = None,
                                       expressions: np.ndarray | None = None):
    """Pass-2 step by block coordinate descent: ``a`` with ``U*`` fixed, then ``U*``, then ``a``.

    Each half-step is an exact minimisation of the same convex quadratic as
    :func:`solve_coefficients_and_offsets`, so the energy never increases. Plain block
    Gauss–Seidel would crawl along the directions that trade ``θ``/``ψ`` for ``U*`` without
    changing any instance; every sweep therefore ends with an exact step along them
    (:func:`_gauge_step`), and the sweeps reach the Schur solution's energy in a few
    iterations for a linear model (checked by the test suite). Inside the outer loop, where the
    correspondences change every iteration anyway, one sweep per iteration is enough, and a
    sweep costs one ``N × N`` factorisation with 3 right-hand sides plus two small dense
    solves, instead of ``3P`` right-hand sides.

    Parameters
    ----------
    offsets : (N, 3)
        The current ``U*`` (start of the sweep).
    sweeps : int
        Number of (U*, a) sweeps after the first ``a`` step.
    hessian, identity, expressions
        As for :func:`solve_coefficients` (a reused Hessian and the current point); without
        them the Hessian is computed here.

    Returns
    -------
    identity, expressions, offsets
        As :func:`solve_coefficients_and_offsets`.
    """
    if hessian is None:
        hessian = coefficient_hessian(terms, operator, bounds)
        identity, expressions = solve_coefficients(terms, operator, mean, bounds,
                                                   offsets=offsets)
    _, solve = offset_system(terms, operator, offset_weight)

    def coefficient_step(u, identity, expressions):
        return solve_coefficients(terms, operator, mean, bounds, offsets=u, hessian=hessian,
                                  identity=identity, expressions=expressions)

    identity, expressions = coefficient_step(offsets, identity, expressions)
    for _ in range(sweeps):
        offsets = solve(_offset_rhs(terms, operator, mean, identity, expressions))
        identity, expressions = coefficient_step(offsets, identity, expressions)
        identity, expressions, offsets = _gauge_step(terms, bounds, identity, expressions,
                                                     offsets, offset_weight)
    return identity, expressions, offsets


def _gauge_step(terms, bounds, identity, expressions, offsets, offset_weight):
    """Exact minimisation along the directions that leave every instance unchanged.

    With one Jacobian for all scans (a linear model), ``θ + α``, every ``ψ_k + β`` and
    ``U* − J_θ α − J_ψ β`` give the same instances: only the priors and ``μ‖U*‖²`` see
    ``(α, β)``, so block alternation alone moves along it at a rate of ~0.99 per sweep (the
    θ/ψ ↔ U* split, not the geometry). Minimising over ``(α, β)`` exactly, a bounded
    ``(n_id + n_ex)``-sized problem, makes the sweeps reach the joint minimiser in a few
    iterations (see the convergence test). Skipped for per-scan Jacobians (multilinear).
    """
    jac = terms[0].jacobians
    if not all(t.jacobians is jac for t in terms):
        return identity, expressions, offsets
    n_id, n_scans = len(identity), len(terms)
    precision = np.concatenate([bounds.identity_precision,
                                n_scans * bounds.expression_precision])
    hessian = offset_weight * jac.basis_gram
    hessian[np.diag_indices_from(hessian)] += precision
    gradient = offset_weight * np.concatenate(jac.transpose(offsets)) - np.concatenate(
        [bounds.identity_precision * identity,
         bounds.expression_precision * np.sum(expressions, axis=0)])
    lower = np.concatenate([bounds.identity_lower - identity,
                            np.max(bounds.expression_lower - expressions, axis=0)])
    upper = np.concatenate([bounds.identity_upper - identity,
                            np.min(bounds.expression_upper - expressions, axis=0)])
    step = solve_bounded_quadratic(hessian, gradient, lower, np.maximum(upper, lower))
    offsets = offsets - jac.apply(step[:n_id], step[n_id:])
    return identity + step[:n_id], expressions + step[n_id:], offsets


def quadratic_energy(terms: list[ScanTerms], operator: sp.csr_matrix, mean: np.ndarray,
                     bounds: CoefficientBounds, identity: np.ndarray, expressions: np.ndarray,
                     offsets: np.ndarray | None = None, offset_weight: float = 0.0) -> float:
    """The quadratic model energy the two solvers minimise (for tests and diagnostics)."""
    precision, _, _ = bounds.stacked(len(terms))
    stacked = np.concatenate([identity, np.asarray(expressions).reshape(-1)])
    energy = float(np.sum(precision * stacked**2))
    u = np.zeros_like(mean) if offsets is None else offsets
    for t, psi in zip(terms, expressions, strict=True):
        m = t.offset + t.jacobians.apply(identity, psi) + u
        diff = m - t.targets
        detail = operator @ (m - mean)
        energy += float(np.einsum("i,ij,ij->", t.weights, diff, diff))
        energy += float(np.einsum("i,ij,ij->", t.regularizer_weights, detail, detail))
    return energy + offset_weight * float(np.sum(u * u))
