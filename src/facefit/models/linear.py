"""Linear face models: ``M(θ, ψ) = S + Σ θ_i U_i + Σ ψ_j V_j``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

import numpy as np

from facefit.errors import InvalidInputError
from facefit.models.base import FaceModel, first_non_finite


class LinearFaceModel(FaceModel):
    """A PCA identity space plus additive expression blendshapes.

    Parameters
    ----------
    mean : (N, 3) array_like
        Mean shape ``S`` in mm.
    faces : (F, 3) array_like of int
        Triangles.
    identity_basis : (N, 3, n_id) array_like
        Identity offsets ``U`` in mm per unit coefficient (scaled so that coefficients
        follow the source model's convention).
    expression_basis : (N, 3, n_ex) array_like
        Expression offsets ``V`` in mm per unit weight.
    **kwargs
        Names, priors, landmarks, regions, identity, metadata: see :class:`FaceModel`.
    """

    kind = "linear"
    has_constant_jacobians = True
    basis_ndims: ClassVar[Mapping[str, int]] = {"identity_basis": 3, "expression_basis": 3}

    def __init__(self, mean, faces, identity_basis, expression_basis, **kwargs):
        mean = np.asarray(mean, dtype=np.float64)
        self.identity_basis = np.ascontiguousarray(identity_basis, dtype=np.float64)
        self.expression_basis = np.ascontiguousarray(expression_basis, dtype=np.float64)
        for what, basis in (("identity", self.identity_basis),
                            ("expression", self.expression_basis)):
            if basis.ndim != 3 or basis.shape[:2] != mean.shape:
                raise InvalidInputError(
                    f"{what} basis must have shape (N, 3, n) = ({len(mean)}, 3, n), "
                    f"got {basis.shape}"
                )
            if not np.isfinite(basis).all():
                raise InvalidInputError(f"{what} basis contains NaN or inf (first at "
                                        f"{first_non_finite(basis)})")
        kwargs.setdefault("identity_names",
                          [f"identity{i:03d}" for i in range(self.identity_basis.shape[2])])
        kwargs.setdefault("expression_names",
                          [f"expression{i:03d}" for i in range(self.expression_basis.shape[2])])
        super().__init__(mean, faces, **kwargs)
        if self.identity_basis.shape[2] != self.n_identity:
            raise InvalidInputError(f"{self.n_identity} identity names for "
                                    f"{self.identity_basis.shape[2]} identity components")
        if self.expression_basis.shape[2] != self.n_expression:
            raise InvalidInputError(f"{self.n_expression} expression names for "
                                    f"{self.expression_basis.shape[2]} expression components")

    def instance(self, identity=None, expression=None) -> np.ndarray:
        theta = self.identity_vector(identity)
        psi = self.expression_vector(expression)
        return self.mean + self.identity_basis @ theta + self.expression_basis @ psi

    def identity_jacobian(self, identity=None, expression=None) -> np.ndarray:
        # Constant, but the arguments are still checked so that both model kinds reject
        # the same bad input.
        self.identity_vector(identity)
        self.expression_vector(expression)
        return self.identity_basis

    def expression_jacobian(self, identity=None, expression=None) -> np.ndarray:
        self.identity_vector(identity)
        self.expression_vector(expression)
        return self.expression_basis

    def with_expression_basis(self, expression_basis: np.ndarray) -> LinearFaceModel:
        """A copy with another expression basis ``(N, 3, n_ex)`` (same names and priors),
        e.g. the model's plus a person's corrections."""
        basis = np.asarray(expression_basis, dtype=np.float64)
        if basis.shape != self.expression_basis.shape:
            raise InvalidInputError(f"expression basis must have shape "
                                    f"{self.expression_basis.shape}, got {basis.shape}")
        clone = self.with_mean(self.mean)
        clone.expression_basis = np.ascontiguousarray(basis)
        return clone

    def basis_arrays(self) -> dict[str, np.ndarray]:
        return {"identity_basis": self.identity_basis, "expression_basis": self.expression_basis}

    @classmethod
    def from_basis_arrays(cls, mean, faces, bases, **kwargs) -> LinearFaceModel:
        return cls(mean, faces, bases["identity_basis"], bases["expression_basis"], **kwargs)
