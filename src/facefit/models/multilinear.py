"""Multilinear (Tucker) face models: ``M(θ, ψ) = S + 𝒰 ×₂ θ ×₃ ψ``, and an HOSVD builder.

The core tensor ``𝒰`` has shape ``(N, 3, n_id, n_ex)``: the vertex mode is kept whole (it is
never truncated), identity and expression are the second and third modes. An instance is
``S + einsum('vcij,i,j->vc', 𝒰, θ, ψ)``.

Unlike a linear model, the instance is bilinear in ``(θ, ψ)``: with ``ψ = 0`` identity has
no effect at all, and with ``θ = 0`` expression has none. So "neutral" is not ``ψ = 0`` but
the coefficients of a neutral training expression: :attr:`MultilinearFaceModel.neutral_expression`
(used when ``expression=None``), and the default identity is the mean training identity.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import ClassVar

import numpy as np

from facefit.errors import InvalidInputError
from facefit.models.base import FaceModel, first_non_finite
from facefit.models.coefficients import CoefficientPrior


class MultilinearFaceModel(FaceModel):
    """A Tucker-core face model ``M(θ, ψ) = S + 𝒰 ×₂ θ ×₃ ψ``.

    Parameters
    ----------
    mean : (N, 3) array_like
        Mean shape ``S`` in mm.
    faces : (F, 3) array_like of int
        Triangles.
    core : (N, 3, n_id, n_ex) array_like
        Core tensor ``𝒰`` in mm per unit ``θ_i ψ_j``.
    neutral_expression : (n_ex,) array_like, optional
        Expression coefficients of the neutral face, used when :meth:`instance` gets
        ``expression=None``. Defaults to ``metadata["neutral_expression"]`` when present
        (that is how the native format stores it), else zeros.
    **kwargs
        Names, priors, landmarks, regions, identity, metadata: see :class:`FaceModel`.
        Both default priors are unit Gaussians: multilinear expression coefficients are
        not blendshape weights, so the base class's ``[0, 1]`` bounds would be wrong.
    """

    kind = "multilinear"
    has_constant_jacobians = False  # the identity Jacobian depends on ψ, and vice versa
    basis_ndims: ClassVar[Mapping[str, int]] = {"core": 4}

    def __init__(self, mean, faces, core, *, neutral_expression=None, **kwargs):
        mean = np.asarray(mean, dtype=np.float64)
        self.core = np.ascontiguousarray(core, dtype=np.float64)
        if self.core.ndim != 4 or self.core.shape[:2] != mean.shape:
            raise InvalidInputError(
                f"core must have shape (N, 3, n_id, n_ex) = ({len(mean)}, 3, n_id, n_ex), "
                f"got {self.core.shape}"
            )
        if not np.isfinite(self.core).all():
            raise InvalidInputError(f"core contains NaN or inf (first at "
                                    f"{first_non_finite(self.core)})")
        n_id, n_ex = self.core.shape[2:]
        kwargs.setdefault("identity_names", [f"identity{i:03d}" for i in range(n_id)])
        kwargs.setdefault("expression_names", [f"expression{i:03d}" for i in range(n_ex)])
        kwargs.setdefault("expression_prior", CoefficientPrior.gaussian(np.ones(n_ex)))
        super().__init__(mean, faces, **kwargs)
        if n_id != self.n_identity or n_ex != self.n_expression:
            raise InvalidInputError(
                f"{self.n_identity} identity / {self.n_expression} expression names for a core "
                f"with {n_id} identity / {n_ex} expression components"
            )
        if neutral_expression is None:
            neutral_expression = self.metadata.get("neutral_expression", np.zeros(n_ex))
        self.neutral_expression = self._coerce(neutral_expression, self.expression_names,
                                               "neutral expression")
        # Kept in the metadata so the native format (which saves metadata as JSON) restores it.
        self.metadata["neutral_expression"] = self.neutral_expression.tolist()

    def expression_vector(self, expression=None) -> np.ndarray:
        """``(n_ex,)`` expression coefficients; ``None`` means :attr:`neutral_expression`."""
        if expression is None:
            return self.neutral_expression.copy()
        return self._coerce(expression, self.expression_names, "expression")

    def _flat_core(self) -> np.ndarray:
        return self.core.reshape(self.n_vertices * 3, self.n_identity, self.n_expression)

    def instance(self, identity=None, expression=None) -> np.ndarray:
        theta = self.identity_vector(identity)
        psi = self.expression_vector(expression)
        return self.mean + ((self._flat_core() @ psi) @ theta).reshape(self.n_vertices, 3)

    def identity_jacobian(self, identity=None, expression=None) -> np.ndarray:
        self.identity_vector(identity)  # unused (the map is linear in θ) but still checked
        psi = self.expression_vector(expression)
        return (self._flat_core() @ psi).reshape(self.n_vertices, 3, self.n_identity)

    def expression_jacobian(self, identity=None, expression=None) -> np.ndarray:
        theta = self.identity_vector(identity)
        self.expression_vector(expression)
        return (theta @ self._flat_core()).reshape(self.n_vertices, 3, self.n_expression)

    def basis_arrays(self) -> dict[str, np.ndarray]:
        return {"core": self.core}

    @classmethod
    def from_basis_arrays(cls, mean, faces, bases, **kwargs) -> MultilinearFaceModel:
        return cls(mean, faces, bases["core"], **kwargs)

    def _init_kwargs(self) -> dict:
        return dict(super()._init_kwargs(), neutral_expression=self.neutral_expression)


def hosvd_model(
    data_tensor: np.ndarray,
    faces: np.ndarray,
    *,
    ranks: tuple[int, int],
    neutral_index: int = 0,
    identity_names: Sequence[str] | None = None,
    expression_names: Sequence[str] | None = None,
    **kwargs,
) -> MultilinearFaceModel:
    """Build a multilinear model from registered meshes by N-mode SVD (Vlasic et al. 2005).

    The mean shape ``S`` over all samples is subtracted, the identity and expression
    unfoldings of the centred tensor ``D`` are decomposed by SVD and truncated to ``ranks``,
    and ``𝒰 = D ×₂ U₂ᵀ ×₃ U₃ᵀ``; the vertex mode is not truncated. Sample ``(i, e)`` then has
    coefficients ``θ = U₂[i]``, ``ψ = U₃[e]`` and is reproduced exactly when the ranks reach
    the tensor's multilinear rank.

    Parameters
    ----------
    data_tensor : (3N, I, E) or (N, 3, I, E) array_like
        Registered meshes in mm: sample ``(i, e)`` is identity ``i`` in expression ``e``; a
        ``3N`` axis is interleaved ``xyzxyz…``.
    faces : (F, 3) array_like of int
        Shared triangles.
    ranks : (int, int)
        Kept identity and expression components ``(r_id, r_ex)``, ``1 ≤ r_id ≤ I``,
        ``1 ≤ r_ex ≤ E``.
    neutral_index : int
        Expression sample whose coefficients become the model's ``neutral_expression``.
    identity_names, expression_names : sequence of str, optional
        Component names; default ``identity000…``, ``expression000…``.
    **kwargs
        Landmarks, regions, metadata, priors: see :class:`FaceModel`.

    Returns
    -------
    MultilinearFaceModel
        Its ``identity`` is the mean training identity ``mean_i U₂[i]``. Default priors are
        zero-mean Gaussians whose σ is the RMS of the training coefficients per component.
        ``metadata`` holds ``training_identity_coefficients`` ``(I, r_id)``,
        ``training_expression_coefficients`` ``(E, r_ex)`` (as nested lists) and the
        singular values of both unfoldings.
    """
    data = np.asarray(data_tensor, dtype=np.float64)
    if data.ndim == 3 and data.shape[0] % 3 == 0:
        data = data.reshape(data.shape[0] // 3, 3, *data.shape[1:])
    if data.ndim != 4 or data.shape[1] != 3:
        raise InvalidInputError(
            f"data_tensor must have shape (3N, I, E) or (N, 3, I, E), got {np.shape(data_tensor)}"
        )
    if not np.all(np.isfinite(data)):
        raise InvalidInputError("data_tensor contains NaN or infinite values")
    _, _, n_identities, n_expressions = data.shape
    try:
        r_id, r_ex = (int(r) for r in ranks)
    except (TypeError, ValueError):
        raise InvalidInputError(f"ranks must be two integers (r_id, r_ex), got {ranks!r}") from None
    if not (1 <= r_id <= n_identities and 1 <= r_ex <= n_expressions):
        raise InvalidInputError(
            f"ranks must satisfy 1 <= r_id <= {n_identities} and 1 <= r_ex <= {n_expressions}, "
            f"got ({r_id}, {r_ex})"
        )
    if not 0 <= neutral_index < n_expressions:
        raise InvalidInputError(
            f"neutral_index must be in 0..{n_expressions - 1}, got {neutral_index}")

    mean = data.mean(axis=(2, 3))
    centred = data - mean[:, :, None, None]
    unfold_id = np.moveaxis(centred, 2, 0).reshape(n_identities, -1)
    unfold_ex = np.moveaxis(centred, 3, 0).reshape(n_expressions, -1)
    # SVD of the unfolding itself, not an eigendecomposition of its Gram matrix: the Gram
    # matrix squares the condition number and would cost the 1e-9 reproduction accuracy.
    u_id, s_id, _ = np.linalg.svd(unfold_id, full_matrices=False)
    u_ex, s_ex, _ = np.linalg.svd(unfold_ex, full_matrices=False)
    u_id, u_ex = u_id[:, :r_id], u_ex[:, :r_ex]
    core = np.einsum("vcie,ir,es->vcrs", centred, u_id, u_ex, optimize=True)

    sigma_id = np.sqrt(np.mean(u_id**2, axis=0))
    sigma_ex = np.sqrt(np.mean(u_ex**2, axis=0))
    kwargs.setdefault("identity_prior", CoefficientPrior.gaussian(sigma_id))
    kwargs.setdefault("expression_prior", CoefficientPrior.gaussian(sigma_ex))
    kwargs.setdefault("identity", u_id.mean(axis=0))
    metadata = dict(kwargs.pop("metadata", None) or {})
    metadata.setdefault("source", "HOSVD (N-mode SVD) of a registered data tensor")
    metadata.update(
        training_identity_coefficients=u_id.tolist(),
        training_expression_coefficients=u_ex.tolist(),
        singular_values_identity=s_id.tolist(),
        singular_values_expression=s_ex.tolist(),
    )
    names = {}
    if identity_names is not None:
        names["identity_names"] = identity_names
    if expression_names is not None:
        names["expression_names"] = expression_names
    return MultilinearFaceModel(mean, faces, core, neutral_expression=u_ex[neutral_index],
                                metadata=metadata, **names, **kwargs)
