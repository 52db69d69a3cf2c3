"""What the Gauss–Newton steps share: model Jacobians, coefficient priors, sparse Cholesky.

:class:`Jacobians` holds ``J_θ``, ``J_ψ`` of one instance, possibly formed on a coarse mesh
and lifted onto a subdivided one; :class:`CoefficientBounds` the Gaussian precisions and box
bounds of the coefficients; :func:`factor_spd` factors the sparse ``N × N`` system of the
offsets ``U*``. The steps themselves are :mod:`facefit.fitting.joint` (personalisation) and
:mod:`facefit.fitting.frame_fit` (one frame); their small dense bounded solves are
:mod:`facefit.fitting.bounded_qp`.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import scipy.sparse as sp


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
