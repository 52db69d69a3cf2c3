"""What the Gauss–Newton steps share: model Jacobians, coefficient priors, sparse Cholesky.

:class:`Jacobians` holds ``J_θ``, ``J_ψ`` of one instance, possibly formed on a coarse mesh
and lifted onto a subdivided one; :class:`CoefficientBounds` the Gaussian precisions and box
bounds of the coefficients; :func:`factor_spd` factors the sparse ``N × N`` system of the
offsets ``U*`` (CHOLMOD, its symbolic analysis reused). The steps themselves are
:mod:`facefit.fitting.joint` (personalisation) and :mod:`facefit.fitting.frame_fit` (one
frame); their small dense bounded solves are :mod:`facefit.fitting.bounded_qp`.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import hashlib
import threading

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
        Jacobians' mesh (``left``/``right``: 0 identity, 1 expression).

        Only the vertices the metric touches are read: a metric of point pairs (landmarks)
        has a few dozen, and skipping the rest gives the same sums.
        """
        metric = sp.csr_matrix(metric)
        n = self.identity.shape[0]
        kl, kr = self.single[left].shape[1], self.single[right].shape[1]
        used = np.flatnonzero(np.diff(metric.indptr) > 0)
        a = self.single[left].reshape(n, 3 * kl)
        b = self.single[right].reshape(n, 3 * kr)
        if len(used) < n:
            metric = metric[used][:, used]
            a, b = a[used], b[used]
        # the metric acts on each coordinate alike: one sparse product on (u, 3 k) columns
        weighted = metric.astype(np.float32) @ b
        return (a.reshape(-1, kl).T @ weighted.reshape(-1, kr)).astype(np.float64)

    @functools.cached_property
    def basis(self) -> np.ndarray:
        """``[J_θ | J_ψ]`` ``(n, 3, n_id + n_ex)`` on the Jacobians' mesh."""
        return np.concatenate([self.identity, self.expression], axis=2)

    @functools.cached_property
    def fitted_coordinates(self) -> np.ndarray:
        """float32 ``[J_θ | J_ψ]`` ``(N, 3, n_id + n_ex)`` on the fitted mesh (lifted), for
        per-vertex rows such as point-to-plane residuals (a vertex's three coordinate rows
        side by side, so gathering rows reads one block per vertex)."""
        return self._fitted_float32(self.basis)

    @functools.cached_property
    def fitted_expression_coordinates(self) -> np.ndarray:
        """float32 ``J_ψ`` ``(N, 3, n_ex)`` on the fitted mesh, laid out as
        :attr:`fitted_coordinates` (for steps with the identity held fixed)."""
        return self._fitted_float32(self.expression)

    def _fitted_float32(self, block: np.ndarray) -> np.ndarray:
        """A Jacobian block ``(n, 3, k)`` of the Jacobians' mesh as float32 ``(N, 3, k)``
        on the fitted mesh (lifted)."""
        if self.lift is None:
            return block.astype(np.float32)
        k = block.shape[2]
        coarse = block.reshape(len(block), 3 * k).astype(np.float32)
        return np.asarray(self.lift @ coarse, dtype=np.float32).reshape(-1, 3, k)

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



class _Analyses(threading.local):
    """Per thread, CHOLMOD's symbolic analyses of the last few sparsity patterns (a pass
    refactors one pattern every iteration: only the numeric factorisation is repeated)."""

    def __init__(self) -> None:
        self.entries: collections.OrderedDict = collections.OrderedDict()


_ANALYSES = _Analyses()
_MAX_ANALYSES = 4


@functools.cache
def _cholmod_blas():
    """threadpoolctl's handle on the BLAS CHOLMOD (cvxopt) loaded, to hold it at one
    thread as :func:`facefit._runtime.fitting_runtime` does the others (it is loaded
    inside such a block, after the limit was set)."""
    from threadpoolctl import ThreadpoolController

    return ThreadpoolController().select(user_api="blas")


def _lower_columns(matrix: sp.spmatrix) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(indptr, indices, data)`` of the lower triangle of a symmetric matrix, by columns:
    the upper triangle of its rows (``Aᵀ = A``)."""
    rows = sp.csr_matrix(matrix)
    rows.sum_duplicates()   # canonical: sorted, no duplicates
    n = rows.shape[0]
    row_of = np.repeat(np.arange(n), np.diff(rows.indptr))
    keep = rows.indices >= row_of
    indptr = np.concatenate([[0], np.cumsum(np.bincount(row_of[keep], minlength=n))])
    return (indptr.astype(np.int64), rows.indices[keep].astype(np.int64),
            rows.data[keep].astype(np.float64))


def factor_spd(matrix: sp.spmatrix):
    """Sparse Cholesky solve function of an SPD matrix ``(N, N)`` (CHOLMOD).

    With the optional ``cvxopt`` (``pip install facefit[cholmod]``; GPL-3, so facefit does
    not require it) the supernodal factorisation keeps its symbolic analysis (fill-reducing
    ordering, elimination tree, supernodes) for the last few sparsity patterns, so a pass
    that refactors the same ``U*`` system every iteration pays for it once (0.2 s against
    0.8–1.5 s a factorisation here); without it, cholespy (BSD) factors each matrix afresh.
    The solutions agree to rounding. Returns ``solve(rhs)`` for ``rhs`` ``(N,)`` or
    ``(N, k)``.

    Raises
    ------
    numpy.linalg.LinAlgError
        When the matrix is not positive definite.
    """
    return (_factor_cholmod if _has_cvxopt() else _factor_cholespy)(matrix)


@functools.cache
def _has_cvxopt() -> bool:
    import importlib.util

    return importlib.util.find_spec("cvxopt") is not None


def _factor_cholespy(matrix: sp.spmatrix):
    """:func:`factor_spd` by cholespy (a fresh analysis every call)."""
    import cholespy

    rows = sp.csr_matrix(matrix)
    rows.sum_duplicates()
    n = rows.shape[0]
    try:
        solver = cholespy.CholeskySolverD(n, rows.indptr.astype(np.int32),
                                          rows.indices.astype(np.int32),
                                          rows.data.astype(np.float64),
                                          cholespy.MatrixType.CSR)
    except ValueError as error:
        raise np.linalg.LinAlgError(f"matrix is not positive definite ({error})") from None

    def solve(rhs: np.ndarray) -> np.ndarray:
        b = np.asarray(rhs, dtype=np.float64)
        if b.shape[0] != n:
            raise ValueError(f"rhs has {b.shape[0]} rows, the matrix {n}")
        x = np.ascontiguousarray(b.reshape(n, -1))
        out = np.zeros_like(x)
        solver.solve(x, out)
        return out.reshape(b.shape)

    return solve


def _factor_cholmod(matrix: sp.spmatrix):
    """:func:`factor_spd` by cvxopt's CHOLMOD, the symbolic analysis kept per pattern."""
    from cvxopt import cholmod, spmatrix
    from cvxopt import matrix as dense

    n = matrix.shape[0]
    indptr, indices, values = _lower_columns(matrix)
    key = (n, hashlib.sha1(indptr.tobytes() + indices.tobytes()).digest())
    entries = _ANALYSES.entries
    blas = _cholmod_blas()
    if key not in entries:
        columns = np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr))
        pattern = spmatrix(dense(values), dense(indices), dense(columns), (n, n), "d")
        with blas.limit(limits=1):
            entries[key] = [pattern, cholmod.symbolic(pattern, uplo="L"), None]
        while len(entries) > _MAX_ANALYSES:
            entries.popitem(last=False)
    entries.move_to_end(key)
    entry = entries[key]
    token = object()

    def factorise() -> None:
        entry[0].V = dense(values)   # same pattern, same (column-major) order
        try:
            with blas.limit(limits=1):
                cholmod.numeric(entry[0], entry[1])
        except ArithmeticError as error:
            raise np.linalg.LinAlgError(f"matrix is not positive definite (column "
                                        f"{error.args[0]})") from None
        entry[2] = token

    factorise()

    def solve(rhs: np.ndarray) -> np.ndarray:
        b = np.asarray(rhs, dtype=np.float64)
        if b.shape[0] != n:
            raise ValueError(f"rhs has {b.shape[0]} rows, the matrix {n}")
        x = dense(np.asfortranarray(b.reshape(n, -1)))
        if entry[2] is not token:   # a later matrix of this pattern was factored since
            factorise()
        with blas.limit(limits=1):
            cholmod.solve(entry[1], x)
        return np.array(x).reshape(b.shape)

    return solve
