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
unit is corrected only where the unit itself moves the face (its support), and the
residual at a vertex is shared among the units that move it: each vertex solves its own
ridge problem over those units (``Ψ`` with the other columns zeroed), so a jaw residual
goes to the jaw's units and not to a brow unit that happened to be active in the scan.
On ICT's three bench people (a different model's expressions), solving with the support
instead of masking afterwards, together with :data:`RESIDUAL_MAX_DISTANCE_MM`, took the
personalised RMS with landmarks from 0.41–0.56 to 0.35–0.53 mm on brows, from 0.43–0.55 to
0.33–0.48 mm on smiles and from 0.99–1.05 to 0.55–0.61 mm on open mouths (person011_0
with the support alone: brows 0.41 → 0.34, smile 0.43 → 0.33, open 0.99 → 0.83).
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
#: one scan takes three quarters of that scan's residual (0.09 / (0.09 + λ)), one used at
#: 0.1 a quarter. ICT's bench people with landmarks, λ = 0.1 → 0.03: open-mouth RMS 0.54 /
#: 0.62 / 0.61 → 0.47 / 0.56 / 0.55 mm (person011_0 / _1 / _2), the other scans 0.00–0.02 mm
#: closer, held-out tracking within ±0.03 mm; the exact bench's fits unchanged (its people
#: have the model's own expressions), its held-out weight error within 0.002.
CORRECTIVE_RIDGE = 0.03

#: Correspondence threshold (mm) of the residual fields. What an expression leaves
#: unexplained can lie beyond the fit's final threshold (3 mm), which then never sees it:
#: ICT's open mouth left the person's chin 3.4 mm outside the fit (person011_0: the worst
#: 5 % of the surface held 81 % of the squared error). Personalised open-mouth RMS with
#: landmarks, threshold 3 / 6 / 10 mm: 0.83 / 0.61 / 0.55 mm; the other scans and the
#: held-out tracking moved by at most 0.01 mm.
RESIDUAL_MAX_DISTANCE_MM = 10.0

#: Correspondence updates of each residual field
#: (:meth:`facefit.fitting.passes.PassFitter.residual_fields`): the field found on the first
#: correspondences leaves part of a surface several mm away, whose closest points on the fit
#: are not yet its own. ICT's bench people with landmarks, open mouths, 1 / 3 / 6 updates:
#: person011_0 0.487 / – / 0.479, person011_1 0.558 / 0.536 / 0.534, person011_2 0.536 /
#: 0.486 / – mm RMS; the other scans within 0.01 mm.
RESIDUAL_UPDATES = 3

#: A scan is an expression scan (it informs the correctives) when a weight exceeds this,
#: and only the units it uses above this take a share of its residual.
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
                           ridge: float = CORRECTIVE_RIDGE,
                           support: np.ndarray | None = None) -> np.ndarray:
    """The expression-basis corrections ``ΔV`` that explain the scans' residuals.

    Parameters
    ----------
    residuals : (K, N, 3)
        Per scan, the displacement (model frame, mm) that the fitted model still misses.
    expressions : (K, n_ex)
        The scans' fitted weights.
    ridge : float, keyword-only
        ``λ`` (see the module docstring); must be positive.
    support : (N, n_ex) bool, keyword-only, optional
        Where each unit may be corrected (:func:`unit_support`). The residual at a vertex
        is shared among the units that move that vertex only (one small ridge problem
        per vertex): masking a solution for all units afterwards would throw away the
        share of units that do not move it (a jaw residual given to a brow unit).
        Default: every unit everywhere.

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
    units = psi.shape[1]
    mask = np.ones((n, units)) if support is None else np.asarray(support, dtype=bool)
    if mask.shape != (n, units):
        raise ValueError(f"support must be (N, n_ex) = ({n}, {units}), got {mask.shape}")
    mask = mask.astype(np.float64)
    # per vertex i, with Ψ_i = Ψ restricted to the units supporting i (K × n_ex, zeros
    # elsewhere): ΔV_i = Ψ_iᵀ (Ψ_i Ψ_iᵀ + λ I)⁻¹ R_i, the minimum-norm ridge solution
    gram = np.einsum("kj,ij,lj->ikl", psi, mask, psi) + ridge * np.eye(k)   # (N, K, K)
    solved = np.linalg.solve(gram, residuals.transpose(1, 0, 2))           # (N, K, 3)
    return np.einsum("kj,ij,ikc->icj", psi, mask, solved)


def with_expression_correctives(fine: FaceModel, fitter: PassFitter, identity: np.ndarray,
                                offsets: np.ndarray, *, landmark_weight: float) -> FaceModel:
    """``fine`` (the model ``fitter`` fits, subdivided or not) with the expression
    correctives of ``fitter``'s scans at ``identity`` and the normal ``offsets`` ``(N,)`` of
    ``U*``, or ``fine`` itself when the model is not linear or no scan (but a designated
    neutral) shows an expression.

    The correctives are formed on ``fine``'s own vertices: a subdivided mesh holds what an
    open mouth does to the chin that its coarse vertices cannot (ICT's bench people with
    landmarks, open mouths, formed on the coarse vertices and interpolated / on the fine
    ones: 0.48 / 0.54 / 0.49 → 0.38 / 0.50 / 0.43 mm RMS). The model file keeps them as
    sparse detail beside its coarse bases (:mod:`facefit.models.native`).
    """
    expressive = [k for k, s in enumerate(fitter.states)
                  if not s.neutral and s.expression.max(initial=0.0) > MIN_EXPRESSION_WEIGHT]
    if not expressive or not hasattr(fine, "with_expression_basis"):
        return fine
    fields = fitter.residual_fields(identity, offsets, expressive,
                                    landmark_weight=landmark_weight,
                                    max_distance=RESIDUAL_MAX_DISTANCE_MM,
                                    updates=RESIDUAL_UPDATES)
    residuals = fields[:, :, None] * fitter.directions[None]
    # a unit's correction stays where the unit moves the face: the residual a smile leaves
    # on the forehead is not the smile's (and zeros keep the model file small)
    # a unit a scan barely uses (under MIN_EXPRESSION_WEIGHT) takes none of its residual:
    # its share would be noise, and every unit with a correction adds to the model file
    weights = np.stack([fitter.states[k].expression for k in expressive])
    weights = np.where(weights > MIN_EXPRESSION_WEIGHT, weights, 0.0)
    delta = expression_correctives(residuals, weights,
                                   support=unit_support(fine.expression_basis))
    log.info("expression correctives from %d scans: up to %.2f mm per unit", len(expressive),
             float(np.linalg.norm(delta, axis=1).max(initial=0.0)))
    return fine.with_expression_basis(fine.expression_basis + delta)
