"""Personalised expression shapes: what the person's expressions add to the model's.

After pass 2 the fit of each expression scan still leaves a residual that neither the
person's shared detail ``U*`` nor the model's expression basis can explain: this person
smiles a little differently from the model's ``mouthSmile``. Like example-based rigging (Li,
Weise & Pauly 2010, in its simplest linear form), the residuals of the training scans are
distributed onto the units each scan used, and the personalised model's expression basis
becomes ``V + ΔV``: tracking the same person then starts from their own expressions.

With ``R_k`` the residual field of scan ``k`` (along the normals, smooth, in mm) and ``Ψ``
the ``(K, n_ex)`` weights of the K scans, ``ΔV`` is the minimum-norm ridge solution of
``Ψ ΔV = R``: ``ΔV = Ψᵀ (Ψ Ψᵀ + λ I)⁻¹ R``. A unit no scan used keeps its shape; a unit
used by one scan takes the share of that scan's residual its weight asks for; the ridge
``λ`` keeps a weakly used unit from taking a large shape to explain a small weight. A
unit's correction is kept only where the unit itself moves the face (its support).
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np

from facefit.models.base import FaceModel

if TYPE_CHECKING:
    from facefit.fitting.passes import PassFitter

log = logging.getLogger(__name__)

#: ``λ`` of the ridge, in units of squared blendshape weight: a unit used at weight 0.3 in
#: one scan takes less than half of that scan's residual (0.3 / (0.09 + λ)).
CORRECTIVE_RIDGE = 0.1

#: A scan is an expression scan (it informs the correctives) when a weight exceeds this.
MIN_EXPRESSION_WEIGHT = 0.05


#: A vertex is in a unit's support when the unit moves it by at least this fraction of the
#: unit's largest displacement.
SUPPORT_FRACTION = 0.01


def unit_support(basis: np.ndarray, *, fraction: float = SUPPORT_FRACTION) -> np.ndarray:
    """``(N, n_ex)`` bool: where each unit of an expression basis ``(N, 3, n_ex)`` moves the
    face (at least ``fraction`` of its largest displacement)."""
    size = np.linalg.norm(basis, axis=1)                       # (N, n_ex)
    return size >= fraction * np.maximum(size.max(axis=0, keepdims=True), 1e-300)


def expression_correctives(residuals: np.ndarray, expressions: np.ndarray, *,
                           ridge: float = CORRECTIVE_RIDGE) -> np.ndarray:
    """The expression-basis corrections ``ΔV`` that explain the scans' residuals.

    Parameters
    ----------
    residuals : (K, N, 3)
        Per scan, the displacement (model frame, mm) that the fitted model still misses.
    expressions : (K, n_ex)
        The scans' fitted weights.
    ridge : float, keyword-only
        ``λ`` (see the module docstring); must be positive.

    Returns
    -------
    (N, 3, n_ex)
        ``ΔV``, in the layout of :attr:`LinearFaceModel.expression_basis`.
    """
    residuals = np.asarray(residuals, dtype=np.float64)
    psi = np.asarray(expressions, dtype=np.float64)
    if residuals.ndim != 3 or residuals.shape[2] != 3 or psi.shape[0] != residuals.shape[0]:
        raise ValueError(f"expected residuals (K, N, 3) and expressions (K, n_ex) for the "
                         f"same K, got {residuals.shape} and {psi.shape}")
    if not ridge > 0:
        raise ValueError(f"ridge must be positive, got {ridge}")
    k, n, _ = residuals.shape
    gram = psi @ psi.T + ridge * np.eye(k)
    shares = psi.T @ np.linalg.solve(gram, residuals.reshape(k, -1))   # (n_ex, 3N)
    return shares.reshape(-1, n, 3).transpose(1, 2, 0)


def with_expression_correctives(model: FaceModel, fine: FaceModel, fitter: PassFitter,
                      identity: np.ndarray, offsets: np.ndarray, *, landmark_weight: float,
                      subdivide: int) -> FaceModel:
    """``fine`` (``model`` subdivided ``subdivide`` times, as ``fitter`` fits it) with the
    expression correctives of ``fitter``'s scans at ``identity`` and the normal ``offsets``
    ``(N,)`` of ``U*``, or ``fine`` itself when the model is not linear or no scan (but a
    designated neutral) shows an expression.

    The correctives are formed on ``model``'s own vertices (the first ones of the
    subdivided mesh) and subdivided with the rest of the basis, so the personalised model
    stays a subdivision of a coarse one (and its file stays small).
    """
    expressive = [k for k, s in enumerate(fitter.states)
                  if not s.neutral and s.expression.max(initial=0.0) > MIN_EXPRESSION_WEIGHT]
    if not expressive or not hasattr(model, "with_expression_basis"):
        return fine
    fields = fitter.residual_fields(identity, offsets, expressive,
                                    landmark_weight=landmark_weight)
    n = model.n_vertices
    residuals = fields[:, :n, None] * fitter.directions[None, :n]
    delta = expression_correctives(residuals, np.stack([fitter.states[k].expression
                                                        for k in expressive]))
    log.info("expression correctives from %d scans: up to %.2f mm per unit", len(expressive),
             float(np.linalg.norm(delta, axis=1).max(initial=0.0)))
    # a unit's correction stays where the unit moves the face: the residual a smile leaves
    # on the forehead is not the smile's (and zeros keep the model file small)
    delta *= unit_support(model.expression_basis)[:, None, :]
    return model.with_expression_basis(model.expression_basis + delta).subdivided(subdivide)
