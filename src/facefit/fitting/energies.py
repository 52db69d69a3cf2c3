"""The terms of the personalisation energy, as small pure functions.

``E = λ Σ_k E_d(M_k) + γ Σ_k E_r(M_k) + priors`` with

- the data term ``E_d = Σ_i w_i ‖m_i − c_i‖²``: ``c_i`` is the paper's target for model
  vertex ``i``, the closest scan vertex ``t_i`` or the projection ``p_i`` of ``m_i`` onto
  the plane of the closest scan triangle, whichever is nearer (``min(‖m−t‖², ‖m−p‖²)``),
  fixed for one outer iteration; ``w_i`` drops borders, outliers and masked regions;
- the regulariser ``E_r = Σ_i Φ((L D)_i)``, the Charbonnier penalty
  ``Φ(x) = sqrt(‖x‖² + ε²)`` of the Laplacian of a detail field ``D`` (the personalisation
  applies it to ``U*``, the detail the model cannot express: ``L M_k − L M(θ, ψ_k)``; the
  functions take any instance and reference, ``D = M − S``). It is minimised by IRLS:
  around the current residuals ``r`` it is majorised by ``Σ_i ω_i/2 ‖(L D)_i‖²`` plus a
  constant, ``ω_i = 1 / Φ(r_i)``, which touches ``E_r`` and has the same gradient there.

``L`` is the cotangent Laplacian normalised per row (:func:`detail_operator`), so a detail
vector is "vertex minus the cotangent-weighted average of its neighbours", in millimetres,
whatever the mesh resolution or the model's absolute size.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from facefit.geometry.laplacian import laplacian


def detail_operator(vertices: np.ndarray, faces: np.ndarray) -> sp.csr_matrix:
    """Row-normalised cotangent Laplacian ``L = D⁻¹ C`` of the mesh ``(vertices, faces)``.

    Parameters
    ----------
    vertices : (N, 3) float64
        Vertex positions (mm) of the reference (mean) shape.
    faces : (F, 3) int
        Triangles.

    Returns
    -------
    (N, N) scipy.sparse.csr_matrix
        ``(L V)_i = v_i − Σ_j (c_ij / Σ_j c_ij) v_j``; rows of vertices without any
        neighbour are zero. ``L · 1 = 0``.
    """
    cot = laplacian(vertices, faces, kind="cotangent")
    diagonal = np.asarray(cot.diagonal()).copy()
    scale = np.divide(1.0, diagonal, out=np.zeros_like(diagonal), where=diagonal > 1e-12)
    return sp.csr_matrix(sp.diags(scale) @ cot)


def charbonnier(residuals: np.ndarray, epsilon: float) -> float:
    """``Σ_i sqrt(‖r_i‖² + ε²)`` for residual rows ``r`` ``(N, 3)``."""
    return float(np.sqrt(np.einsum("ij,ij->i", residuals, residuals) + epsilon**2).sum())


def charbonnier_weights(residuals: np.ndarray, epsilon: float) -> np.ndarray:
    """IRLS weights ``ω_i = 1 / sqrt(‖r_i‖² + ε²)`` ``(N,)`` for residual rows ``(N, 3)``."""
    return 1.0 / np.sqrt(np.einsum("ij,ij->i", residuals, residuals) + epsilon**2)


def data_energy(points: np.ndarray, targets: np.ndarray, weights: np.ndarray) -> float:
    """``Σ_i w_i ‖m_i − c_i‖²`` for points and targets ``(N, 3)`` and weights ``(N,)``."""
    diff = points - targets
    return float(np.einsum("i,ij,ij->", weights, diff, diff))


def regularizer_energy(points: np.ndarray, mean: np.ndarray, operator: sp.spmatrix,
                       epsilon: float) -> float:
    """``E_r = Σ_i Φ((L(M − S))_i)`` for an instance ``(N, 3)`` and the mean ``(N, 3)``."""
    return charbonnier(operator @ (points - mean), epsilon)


def regularizer_gradient(points: np.ndarray, mean: np.ndarray, operator: sp.spmatrix,
                         epsilon: float) -> np.ndarray:
    """Gradient ``(N, 3)`` of :func:`regularizer_energy` with respect to the points."""
    residuals = operator @ (points - mean)
    return operator.T @ (residuals * charbonnier_weights(residuals, epsilon)[:, None])


def gaussian_prior_energy(coefficients: np.ndarray, sigma: np.ndarray) -> float:
    """``Σ (c_i / σ_i)²`` over coefficients with a finite σ."""
    finite = np.isfinite(sigma)
    return float(np.sum((coefficients[finite] / sigma[finite]) ** 2))
