"""Prior knowledge about a model's coefficients: Gaussian σ and hard bounds per coefficient.

Kept apart from :mod:`facefit.models.base` so that the native file format
(:mod:`facefit.models.native`), which :class:`~facefit.models.base.FaceModel` uses to save
itself, can rebuild priors without importing the model classes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from facefit.errors import InvalidInputError


@dataclasses.dataclass(frozen=True)
class CoefficientPrior:
    """Prior knowledge about a coefficient vector of length ``n``.

    Attributes
    ----------
    sigma : (n,) float64
        Standard deviation of a zero-mean Gaussian prior per coefficient, positive; ``inf``
        where there is none.
    lower, upper : (n,) float64
        Hard bounds per coefficient, ``lower <= upper``; ``-inf`` / ``inf`` where unbounded.

    Raises
    ------
    InvalidInputError
        Unequal lengths, NaN, ``sigma <= 0`` or ``lower > upper``.
    """

    sigma: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    @classmethod
    def gaussian(cls, sigma: np.ndarray | Sequence[float]) -> CoefficientPrior:
        """A zero-mean Gaussian prior without bounds (PCA coefficients)."""
        sigma = np.asarray(sigma, dtype=np.float64).reshape(-1)
        n = sigma.size
        return cls(sigma, np.full(n, -np.inf), np.full(n, np.inf))

    @classmethod
    def bounded(cls, n: int, lower: float = 0.0, upper: float = 1.0) -> CoefficientPrior:
        """Box bounds without a Gaussian prior (blendshape weights in ``[0, 1]``)."""
        return cls(np.full(n, np.inf), np.full(n, float(lower)), np.full(n, float(upper)))

    def __post_init__(self):
        for name in ("sigma", "lower", "upper"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), np.float64).reshape(-1))
        if not (self.sigma.shape == self.lower.shape == self.upper.shape):
            raise InvalidInputError(
                f"prior arrays must have equal lengths, got sigma {self.sigma.shape}, "
                f"lower {self.lower.shape}, upper {self.upper.shape}"
            )
        for name in ("sigma", "lower", "upper"):
            values = getattr(self, name)
            if np.isnan(values).any():
                raise InvalidInputError(f"prior {name} contains NaN (coefficient "
                                        f"{int(np.flatnonzero(np.isnan(values))[0])})")
        bad = np.flatnonzero(self.sigma <= 0)
        if bad.size:
            raise InvalidInputError(f"prior sigma must be positive (inf: no Gaussian prior), "
                                    f"got {self.sigma[bad[0]]:g} for coefficient {bad[0]}")
        bad = np.flatnonzero((self.lower > self.upper) | (self.lower == np.inf)
                             | (self.upper == -np.inf))
        if bad.size:
            k = bad[0]
            raise InvalidInputError(f"prior bounds of coefficient {k} are empty: lower "
                                    f"{self.lower[k]:g} > upper {self.upper[k]:g}")

    def __len__(self) -> int:
        return self.sigma.size

    def clip(self, coefficients: np.ndarray) -> np.ndarray:
        """Project ``coefficients`` ``(n,)`` onto the bounds."""
        return np.clip(coefficients, self.lower, self.upper)

    def subset(self, index: np.ndarray) -> CoefficientPrior:
        return CoefficientPrior(self.sigma[index], self.lower[index], self.upper[index])
