"""Retargeting: expression weights tracked on one model, played on another.

Tracking person A with A's personalised model gives per-frame expression weights ``ψ_A``
in A's expression names. Retargeting maps them **by name** onto person B's model, so that
frame ``t`` of B is ``B.instance(ψ_B[t])`` — B's face (B's fitted identity and
personalised mean) making A's expression. Names are matched across spellings with
:func:`facefit.animation.names.name_map` (ARKit ``eyeBlinkLeft``, Live Link
``EyeBlinkLeft``, ICT ``eyeBlink_L``); when both models share their expression names (two
people personalised from the same base model) the mapping is 1:1 and ``ψ_B = ψ_A``.

Weights are copied, not re-fitted: this is semantic (blendshape-name) retargeting, which
is what a blendshape rig expects. Source names with no counterpart are reported in
:attr:`RetargetResult.unmapped`, targets with none stay at zero and are listed in
:attr:`RetargetResult.missing`.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np

from facefit.animation.names import NameMap, name_map
from facefit.errors import InvalidInputError
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class RetargetResult:
    """Weights for the target model.

    Attributes
    ----------
    weights : (T, n_ex_target) float64
        In ``target_model.expression_names`` order.
    unmapped : list of str
        Source expressions with no target counterpart (their motion is lost).
    missing : list of str
        Target expressions no source drives (kept at zero).
    mapping : NameMap
    """

    weights: np.ndarray
    unmapped: list[str]
    missing: list[str]
    mapping: NameMap


def retarget(weights: np.ndarray, source_model: FaceModel,
             target_model: FaceModel) -> RetargetResult:
    """Map expression weights of ``source_model`` onto ``target_model`` by name.

    Parameters
    ----------
    weights : (T, n_ex_source) or (n_ex_source,) array_like
        Expression weights in ``source_model.expression_names`` order (e.g. from
        ``facefit track`` with A's model).
    source_model, target_model : FaceModel
        A's and B's models; typically both personalised from the same base model.

    Returns
    -------
    RetargetResult
        ``target_model.instance(None, result.weights[t])`` is frame ``t`` on B.

    Raises
    ------
    InvalidInputError
        Wrong weight shape, or no expression name in common.
    """
    weights = np.asarray(weights, dtype=np.float64)
    single = weights.ndim == 1
    weights2 = weights[None] if single else weights
    if weights2.ndim != 2 or weights2.shape[1] != source_model.n_expression:
        raise InvalidInputError(f"weights must have shape (T, {source_model.n_expression}) "
                                f"for source model {source_model.name!r}, got {weights.shape}")
    if not np.all(np.isfinite(weights2)):
        raise InvalidInputError("weights contain NaN or inf")
    mapping = name_map(source_model.expression_names, target_model.expression_names)
    if not mapping.pairs:
        raise InvalidInputError(
            f"models {source_model.name!r} and {target_model.name!r} share no expression "
            "names; retargeting maps by name")
    if mapping.unmapped:
        log.warning("retarget: %d source expression(s) have no counterpart in %s: %s",
                    len(mapping.unmapped), target_model.name, ", ".join(mapping.unmapped))
    out = mapping.apply(weights2)
    return RetargetResult(out[0] if single else out, mapping.unmapped, mapping.missing, mapping)
