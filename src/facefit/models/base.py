"""The common interface of every statistical face model in facefit.

Fitting, tracking and animation code only talks to :class:`FaceModel`; whether a model is
linear (PCA identity + blendshape expressions) or multilinear (a Tucker core tensor) is an
implementation detail of the subclass. What callers may rely on is stated as a capability
(:attr:`FaceModel.has_constant_jacobians`), never as a test of the model's :attr:`kind`.

Each subclass describes its own data to the native file format
(:mod:`facefit.models.native`): the per-vertex arrays it stores (:meth:`basis_arrays`,
:attr:`basis_ndims`) and how to build a model from them (:meth:`from_basis_arrays`); it is
registered under its :attr:`kind`, the tag the format stores, when the class is defined.

Conventions
-----------
- Vertices are ``(N, 3)`` float64 arrays in **millimetres**, +Y up, the face looking +Z.
- Jacobians have shape ``(N, 3, n)``: ``J[i, c, k] = d instance[i, c] / d coefficient[k]``.
- Coefficients follow the source model's own convention (e.g. ICT identity weights are
  N(0, 1) because its identity modes are already scaled by their standard deviations), so an
  instance equals what the source toolkit computes for the same coefficients.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from os import PathLike
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from facefit.errors import InvalidInputError
from facefit.models.coefficients import CoefficientPrior
from facefit.models.native import map_bases, register_model_class, save_native

if TYPE_CHECKING:  # scipy.sparse costs ~0.15 s to import; only subdivision needs it
    import scipy.sparse as sp


def first_non_finite(array: np.ndarray) -> tuple[int, ...]:
    """Index of the first NaN or inf entry of ``array`` (e.g. ``(vertex, coordinate, k)``
    of an ``(N, 3, n)`` basis), for error messages."""
    return tuple(int(i) for i in np.unravel_index(int(np.argmin(np.isfinite(array))),
                                                  array.shape))


def _vertex_id_sets(kind: str, table: Mapping[str, Any] | None, n_vertices: int
                    ) -> dict[str, np.ndarray]:
    """Named vertex-id sets as ``(L,)`` int64 arrays (``-1``: undefined), checked against
    the model's ``n_vertices``; ``kind`` names them in the error."""
    sets = {k: np.asarray(v, dtype=np.int64).reshape(-1) for k, v in (table or {}).items()}
    for name, ids in sets.items():
        if ids.size and (ids.max() >= n_vertices or ids.min() < -1):
            raise InvalidInputError(f"{kind} {name!r} holds vertex ids {ids.min()}..{ids.max()}, "
                                    f"but the model has {n_vertices} vertices")
    return sets


class FaceModel(ABC):
    """A statistical face model: a mean mesh plus identity and expression variation.

    Subclasses implement :meth:`instance` and the two Jacobians; everything else (names,
    landmarks, regions, priors, the fitted identity) is shared state held here.

    Parameters
    ----------
    mean : (N, 3) array_like
        Mean (neutral) shape in millimetres.
    faces : (F, 3) array_like of int
        Triangles, 0-based, counter-clockwise seen from outside.
    identity_names, expression_names : sequence of str
        One name per coefficient.
    identity_prior, expression_prior : CoefficientPrior, optional
        Defaults: unit Gaussian for identity, ``[0, 1]`` bounds for expressions.
    landmarks : mapping of str to (L,) int, optional
        Named landmark sets as vertex ids, ``-1`` where a landmark is undefined.
    regions : mapping of str to (R,) int, optional
        Named vertex sets (``face``, ``eye_cavities``, ...).
    identity : (n_id,) array_like, optional
        The identity coefficients used when :meth:`instance` gets ``identity=None``; zero
        for a generic model, the fitted identity for a personalised one.
    metadata : mapping, optional
        JSON-serialisable provenance (name, source, licence, ...).
    """

    #: Short description of the model class ("linear", "multilinear"), shown by
    #: ``facefit info`` and stored in native files as the tag of the class to rebuild.
    kind: ClassVar[str] = "abstract"
    #: True when the Jacobians do not depend on the coefficients (a linear model), so a fit
    #: may compute them once; False when they must be re-evaluated at every step.
    has_constant_jacobians: ClassVar[bool] = False
    #: The per-vertex arrays of :meth:`basis_arrays` by entry name and their number of
    #: dimensions, as the native format stores and checks them.
    basis_ndims: ClassVar[Mapping[str, int]] = {}

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "kind" in cls.__dict__:  # a class with its own tag; subclasses of it share it
            register_model_class(cls)

    def __init__(
        self,
        mean: np.ndarray,
        faces: np.ndarray,
        *,
        identity_names: Sequence[str],
        expression_names: Sequence[str],
        identity_prior: CoefficientPrior | None = None,
        expression_prior: CoefficientPrior | None = None,
        landmarks: Mapping[str, np.ndarray] | None = None,
        regions: Mapping[str, np.ndarray] | None = None,
        identity: np.ndarray | None = None,
        metadata: Mapping[str, Any] | None = None,
    ):
        mean = np.asarray(mean, dtype=np.float64)
        if mean.ndim != 2 or mean.shape[1] != 3 or len(mean) == 0:
            raise InvalidInputError(f"mean must have shape (N, 3), got {mean.shape}")
        if not np.all(np.isfinite(mean)):
            raise InvalidInputError("mean contains NaN or infinite coordinates")
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
            raise InvalidInputError(f"faces must be an (F, 3) integer array, got {faces.shape} "
                                    f"{faces.dtype}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(mean)):
            raise InvalidInputError(
                f"faces index vertices {faces.min()}..{faces.max()}, but the mean has "
                f"{len(mean)} vertices"
            )
        self.mean = mean
        self.faces = faces.astype(np.int64)
        self.identity_names = [str(n) for n in identity_names]
        self.expression_names = [str(n) for n in expression_names]
        n_id, n_ex = len(self.identity_names), len(self.expression_names)
        self.identity_prior = identity_prior or CoefficientPrior.gaussian(np.ones(n_id))
        self.expression_prior = expression_prior or CoefficientPrior.bounded(n_ex)
        if len(self.identity_prior) != n_id or len(self.expression_prior) != n_ex:
            raise InvalidInputError(
                f"priors have {len(self.identity_prior)} identity / {len(self.expression_prior)} "
                f"expression entries, expected {n_id} / {n_ex}"
            )
        self.landmarks = _vertex_id_sets("landmark set", landmarks, len(mean))
        self.regions = _vertex_id_sets("region", regions, len(mean))
        self.identity = (np.zeros(n_id) if identity is None
                         else self._coerce(identity, self.identity_names, "identity"))
        self.metadata = dict(metadata or {})

    # ------------------------------------------------------------------ sizes
    @property
    def n_vertices(self) -> int:
        return len(self.mean)

    @property
    def n_identity(self) -> int:
        return len(self.identity_names)

    @property
    def n_expression(self) -> int:
        return len(self.expression_names)

    @property
    def name(self) -> str:
        return str(self.metadata.get("name", type(self).__name__))

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(name={self.name!r}, vertices={self.n_vertices}, "
                f"faces={len(self.faces)}, identity={self.n_identity}, "
                f"expressions={self.n_expression})")

    # ------------------------------------------------------------ coefficients
    def _coerce(self, values, names: list[str], what: str) -> np.ndarray:
        """Turn an array or a ``{name: weight}`` mapping into an ``(n,)`` float64 vector."""
        n = len(names)
        if isinstance(values, Mapping):
            out = np.zeros(n)
            index = {name: i for i, name in enumerate(names)}
            unknown = [k for k in values if k not in index]
            if unknown:
                raise InvalidInputError(
                    f"unknown {what} name(s) {unknown[:5]}; the model has {n} {what} "
                    f"coefficients, e.g. {names[:5]}"
                )
            for key, weight in values.items():
                out[index[key]] = float(weight)
            return out
        arr = np.asarray(values, dtype=np.float64).reshape(-1)
        if arr.size != n:
            raise InvalidInputError(f"{what} coefficients must have length {n}, got {arr.size}")
        if not np.all(np.isfinite(arr)):
            raise InvalidInputError(f"{what} coefficients contain NaN or inf")
        return arr

    def identity_vector(self, identity=None) -> np.ndarray:
        """``(n_id,)`` identity coefficients; ``None`` means the model's own :attr:`identity`."""
        if identity is None:
            return self.identity.copy()
        return self._coerce(identity, self.identity_names, "identity")

    def expression_vector(self, expression=None) -> np.ndarray:
        """``(n_ex,)`` expression coefficients; ``None`` means neutral (zeros)."""
        if expression is None:
            return np.zeros(self.n_expression)
        return self._coerce(expression, self.expression_names, "expression")

    # ------------------------------------------------------------- evaluation
    @abstractmethod
    def instance(self, identity=None, expression=None) -> np.ndarray:
        """Vertices ``(N, 3)`` in mm for the given coefficients.

        Parameters
        ----------
        identity : (n_id,) array_like or mapping, optional
            Defaults to the model's :attr:`identity`.
        expression : (n_ex,) array_like or mapping of name to weight, optional
            Defaults to neutral.
        """

    @abstractmethod
    def identity_jacobian(self, identity=None, expression=None) -> np.ndarray:
        """``(N, 3, n_id)`` derivative of :meth:`instance` with respect to the identity."""

    @abstractmethod
    def expression_jacobian(self, identity=None, expression=None) -> np.ndarray:
        """``(N, 3, n_ex)`` derivative of :meth:`instance` with respect to the expression."""

    # ------------------------------------------------------ per-vertex data
    @abstractmethod
    def basis_arrays(self) -> dict[str, np.ndarray]:
        """The arrays besides the mean that define the model, by native-format entry name:
        ``(N, ...)`` float64, one row per vertex (e.g. ``identity_basis`` ``(N, 3, n_id)``),
        with the dimensions :attr:`basis_ndims` names. Not copies: do not modify them."""

    @classmethod
    @abstractmethod
    def from_basis_arrays(cls, mean: np.ndarray, faces: np.ndarray,
                          bases: Mapping[str, np.ndarray], **kwargs) -> FaceModel:
        """A model of this class from its mean ``(N, 3)``, triangles ``(F, 3)`` and
        :meth:`basis_arrays`; ``kwargs`` are the :class:`FaceModel` keywords (names, priors,
        landmarks, regions, identity, metadata)."""

    def _init_kwargs(self) -> dict[str, Any]:
        """The :class:`FaceModel` keywords that rebuild this model's shared state."""
        return dict(identity_names=self.identity_names, expression_names=self.expression_names,
                    identity_prior=self.identity_prior, expression_prior=self.expression_prior,
                    landmarks=self.landmarks, regions=self.regions, identity=self.identity,
                    metadata=self.metadata)

    # --------------------------------------------------------- derived models
    def _map_vertices(self, operator: sp.spmatrix, faces: np.ndarray) -> FaceModel:
        """A copy whose per-vertex data (mean and bases) are ``operator @ data``.

        ``operator`` is a sparse ``(N', N)`` matrix mapping old vertices to new ones and
        ``faces`` the new ``(F', 3)`` triangles; names, priors and identity are kept. Used by
        :meth:`subdivided` (landmarks and regions are fixed up by the caller).
        """
        return self.from_basis_arrays(operator @ self.mean, faces,
                                      map_bases(operator, self.basis_arrays()),
                                      **self._init_kwargs())

    def with_mean(self, mean: np.ndarray, *, identity=None,
                  metadata: Mapping[str, Any] | None = None,
                  landmarks: Mapping[str, np.ndarray] | None = None) -> FaceModel:
        """A copy with a new mean ``(N, 3)`` (e.g. ``S + U*``), same bases.

        ``identity`` replaces the stored identity coefficients (the fitted ``θ`` of a
        personalised model); ``metadata`` entries are merged into the copy's metadata;
        ``landmarks`` sets (name → ``(L,)`` vertex ids, ``-1`` where undefined) replace the
        copy's sets of those names.

        Raises
        ------
        InvalidInputError
            When ``mean`` has another shape, or a landmark id is not a vertex.
        """
        mean = np.asarray(mean, dtype=np.float64)
        if mean.shape != self.mean.shape:
            raise InvalidInputError(f"new mean must have shape {self.mean.shape}, got {mean.shape}")
        landmarks = _vertex_id_sets("landmark set", landmarks, len(mean))
        # the bases are never modified in place, so the copy shares them
        clone = copy.copy(self)
        clone.regions = dict(self.regions)
        clone.landmarks = {**self.landmarks, **landmarks}
        clone.metadata = copy.deepcopy(self.metadata)
        clone.mean = mean.copy()
        if identity is not None:
            clone.identity = self.identity_vector(identity)
        clone.metadata.update(metadata or {})
        return clone

    def subdivided(self, levels: int = 1) -> FaceModel:
        """A finer model: every triangle split into four, ``levels`` times.

        New vertices sit at edge midpoints and every basis is interpolated the same way,
        so ``subdivided().instance(θ, ψ)`` is the midpoint subdivision of
        ``instance(θ, ψ)``. Old vertices keep their ids, so landmarks carry over
        unchanged; a new vertex belongs to a region when either edge end does, so the
        seam between two regions belongs to both (a mask such as ``eye_cavities`` keeps
        covering its border, and ``face`` keeps reaching it).

        Raises
        ------
        InvalidInputError
            ``levels`` not an integer in ``0..MAX_SUBDIVIDE`` (5), or a subdivided model
            whose fit would need more memory than is available
            (:func:`facefit._options.check_subdivision`).
        """
        import scipy.sparse as sp

        from facefit._options import check_subdivision
        from facefit.geometry.subdivision import midpoint_subdivision

        if int(levels) != levels or levels < 0:
            raise InvalidInputError(f"levels must be a non-negative integer, got {levels!r}")
        check_subdivision(self, levels)  # refuses what would not fit in memory
        model = self
        for _ in range(int(levels)):
            operator, faces = midpoint_subdivision(model.faces, model.n_vertices)
            finer = model._map_vertices(operator, faces)
            # rows of the operator for new vertices have two 0.5 entries; a new vertex is in
            # a region when one of its parents is.
            regions = {}
            for name, ids in model.regions.items():
                member = np.zeros(model.n_vertices)
                member[ids] = 1.0
                regions[name] = np.flatnonzero(operator @ member > 0.25)
            finer.regions = regions
            finer.landmarks = {k: v.copy() for k, v in model.landmarks.items()}
            finer.metadata["subdivision_levels"] = int(model.metadata.get(
                "subdivision_levels", 0)) + 1
            model = finer
        return model if levels else self._map_vertices(
            sp.identity(self.n_vertices, format="csr"), self.faces)

    # -------------------------------------------------------------------- I/O
    def save(self, path: str | PathLike) -> None:
        """Write the model in facefit's native ``.npz`` (see :mod:`facefit.models.native`)."""
        save_native(self, path)
