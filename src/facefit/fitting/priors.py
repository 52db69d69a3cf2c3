"""Priors that make coefficients mean what their names say, shared by fitting and tracking.

A rich blendshape basis can explain the same surface in many ways: ``jawLeft`` and
``jawRight`` together widen the mouth, gaze units bend the eyelids a little, a frown plus a
smile flattens a cheek. The data term cannot choose between them, so without priors the
weights of a neutral face come out as ``eyeLookDown 1.0 + jawLeft 0.8``. Three priors pick
the explanation a person would give:

- **sparsity**: ``ℓ Σ_j ψ_j`` (an L1 norm, since blendshape weights are bounded below by 0):
  a unit is used only when it explains enough of the scan; linear, so it stays inside the
  bounded quadratic solve;
- **frozen units**: units that move no skin a scan can show (gaze, ``eyeLook*``) are held
  at 0 unless asked for;
- **exclusive pairs**: opposite motions of one part (``jawLeft``/``jawRight``, ``In``/
  ``Out`` and ``Up``/``Down`` of one eye) cannot both be active; when a step activates
  both, the weaker one is pinned to 0 for the next step.
"""

from __future__ import annotations

import fnmatch
import re
from collections.abc import Sequence

import numpy as np

from facefit.models.base import FaceModel

#: Expression units held at zero by default (fnmatch patterns, case-sensitive): gaze moves
#: the eyeballs, which scans do not show as skin.
DEFAULT_FROZEN_EXPRESSIONS = ("eyeLook*",)

#: Opposite motions of one part, as (first, second) name fragments; each unit whose name
#: contains the first fragment is paired with the unit whose name has the second instead.
_OPPOSITES = (("Left", "Right"), ("In", "Out"), ("Up", "Down"))

#: Units whose Left/Right names are opposite *directions* of one motion (not the two sides
#: of the face): only these form Left/Right pairs.
_DIRECTIONAL = re.compile(r"^(jaw|mouth)(Left|Right)$|^(jaw|mouth)_?(L|R)$")


def frozen_mask(names: Sequence[str], patterns: Sequence[str]) -> np.ndarray:
    """``(n_ex,)`` bool: units whose name matches any of ``patterns`` (fnmatch)."""
    return np.array([any(fnmatch.fnmatchcase(n, p) for p in patterns) for n in names],
                    dtype=bool)


def exclusive_pairs(names: Sequence[str]) -> np.ndarray:
    """``(P, 2)`` index pairs of units that are opposite motions of one part.

    ``jawLeft``/``jawRight``, ``mouthLeft``/``mouthRight`` (directions, not face sides), and
    for each eye ``eyeLookIn``/``eyeLookOut`` and ``eyeLookUp``/``eyeLookDown``; ICT-style
    ``_L``/``_R`` names are matched the same way.
    """
    index = {n: i for i, n in enumerate(names)}
    pairs = set()
    for name, i in index.items():
        if _DIRECTIONAL.match(name):
            for a, b in (("Left", "Right"), ("_L", "_R")):
                if name.endswith(a) and name[: -len(a)] + b in index:
                    pairs.add((i, index[name[: -len(a)] + b]))
        for a, b in _OPPOSITES[1:]:
            if a in name and name.startswith("eyeLook"):
                other = name.replace(a, b, 1)
                if other in index:
                    pairs.add((i, index[other]))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def exclusive_pins(expressions: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """``(K, n_ex)`` bool: the weaker unit of every pair that is active on both sides."""
    pins = np.zeros(np.shape(expressions), dtype=bool)
    if len(pairs) == 0:
        return pins
    a, b = expressions[:, pairs[:, 0]], expressions[:, pairs[:, 1]]
    both = (a > 0) & (b > 0)
    rows, cols = np.nonzero(both)
    weaker = np.where(a[rows, cols] < b[rows, cols], pairs[cols, 0], pairs[cols, 1])
    pins[rows, weaker] = True
    return pins


def expression_precision(model: FaceModel, weight: float) -> np.ndarray:
    """``(n_ex,)`` Gaussian precision of the expression weights.

    ``weight · 10⁻² (1 + 1/σ_j²)``: a weak ridge for bounded blendshapes (σ = ∞) that only
    keeps the system definite, the model's own Gaussian for PCA expression spaces.
    """
    sigma = model.expression_prior.sigma
    return weight * 1e-2 * (1.0 + np.where(np.isfinite(sigma), 1.0 / sigma**2, 0.0))


def expression_sparsity(model: FaceModel, weight: float) -> np.ndarray:
    """``(n_ex,)`` L1 weights: ``weight`` on units bounded below by 0, else 0.

    Only a one-sided (blendshape) weight has ``|ψ| = ψ``; a PCA expression coefficient of
    either sign keeps its Gaussian prior alone.
    """
    lower = model.expression_prior.lower
    return np.where(np.isfinite(lower) & (lower >= 0), float(weight), 0.0)


def expression_bounds(model: FaceModel, frozen: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)``, each ``(n_ex,)``: the model's expression bounds, with the units
    matching the ``frozen`` patterns (see :func:`frozen_mask`) held at 0."""
    lower = model.expression_prior.lower.copy()
    upper = model.expression_prior.upper.copy()
    held = frozen_mask(model.expression_names, frozen)
    lower[held] = upper[held] = 0.0
    return lower, upper
