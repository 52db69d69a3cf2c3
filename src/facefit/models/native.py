"""facefit's native model format: one ``.npz`` file, no pickle.

Layout (format version 1). Every entry is a plain numpy array; strings are stored as numpy
unicode arrays, so the file loads with ``np.load(path, allow_pickle=False)``.

==========================  ==========================  =======================================
key                         dtype, shape                meaning
==========================  ==========================  =======================================
``format``                  str scalar                  ``"facefit-model"``
``format_version``          int scalar                  ``1``
``kind``                    str scalar                  ``"linear"`` or ``"multilinear"``
                                                        (the model class, see below)
``mean``                    float (N, 3)                mean shape ``S``, mm
``faces``                   int (F, 3)                  triangles, 0-based
``identity_basis``          float (N, 3, n_id)          linear only: ``U``
``expression_basis``        float (N, 3, n_ex)          linear only: ``V``
``core``                    float (N, 3, n_id, n_ex)    multilinear only: Tucker core ``𝒰``
``identity_names``          str (n_id,)
``expression_names``        str (n_ex,)
``identity_sigma``          float (n_id,)               Gaussian prior σ (``inf``: none)
``identity_lower/upper``    float (n_id,)               bounds (``∓inf``: none)
``expression_sigma``        float (n_ex,)               likewise for expressions
``expression_lower/upper``  float (n_ex,)
``identity``                float (n_id,)               identity used by default (fitted θ)
``landmarks/<set>``         int (L,)                    vertex ids, ``-1`` where undefined
``regions/<name>``          int (R,)                    vertex ids
``metadata_json``           str scalar                  JSON: name, source, licence, ...
``basis_levels``            int scalar                  version 2 only, see below
``basis_faces``             int (F₀, 3)                 version 2 only, see below
``detail/<basis>/rows``     int (M,)                    version 2 only, optional, see below
``detail/<basis>/columns``  int (M,)                    likewise
``detail/<basis>/values``   float (M, 3)                likewise
==========================  ==========================  =======================================

Floating-point arrays keep the dtype they were saved with (the embedded default model is
float32 to stay small); they are converted to float64 on load.

Format version 2 stores the bases of a subdivided model once, on the coarse mesh. A
personalised model is its source model subdivided (:meth:`FaceModel.subdivided`) with a new
mean ``S + U*``, so its dense bases are the source's interpolated at the edge midpoints,
``basis_levels`` times; such a file holds the coarse bases (``identity_basis`` /
``expression_basis`` / ``core`` with ``N₀`` rows) and the coarse triangles ``basis_faces``,
next to the model's own ``mean``, ``faces``, landmarks and regions (all on the fine mesh).
Loading subdivides the bases again with the same operator, so the model comes back as it
was saved: bit for bit where the coarse bases are exactly representable in the file's
dtype (a personalised default model in float32), else within that dtype's rounding (as a
dense file would be). A basis may also differ from the interpolation on the model's own
(finest) mesh, where that difference is sparse (a personalised model's own expression
shapes, :mod:`facefit.fitting.correctives`, are formed on the fine mesh): the
``detail/<basis>/...`` entries hold it as ``M`` triples of a row (vertex), a column (the
basis reshaped ``(N, 3, C)``, e.g. the expression unit) and its 3-vector, added after the
interpolation. :func:`save_native` writes this form whenever the bases are such an
interpolation (checked, not assumed), and version 1 otherwise; files of both versions load.

The format knows no model class: each :class:`~facefit.models.base.FaceModel` subclass is
registered here under its ``kind`` when it is defined (:func:`register_model_class`), says
which per-vertex arrays it stores (``basis_arrays`` / ``basis_ndims``) and builds itself
from them (``from_basis_arrays``); a file's ``kind`` picks the class. This module imports
nothing of the model classes, so ``FaceModel.save`` can use it without an import cycle.
"""

from __future__ import annotations

import json
import zipfile
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from facefit._atomic import atomic_path
from facefit.errors import FileFormatError
from facefit.models.coefficients import CoefficientPrior

if TYPE_CHECKING:
    import scipy.sparse as sp

    from facefit.models.base import FaceModel

FORMAT_NAME = "facefit-model"
FORMAT_VERSION = 2
#: Most subdivision levels a version-2 file may ask the loader to redo.
MAX_BASIS_LEVELS = 5


#: The model class of each ``kind`` tag, filled as the classes are defined.
_MODEL_CLASSES: dict[str, type[FaceModel]] = {}


def register_model_class(cls: type[FaceModel]) -> None:
    """Make files of kind ``cls.kind`` load as ``cls`` (called by ``FaceModel`` for each
    subclass that sets its own ``kind``).

    Raises
    ------
    TypeError
        When another class already has that tag.
    """
    known = _MODEL_CLASSES.get(cls.kind)
    if known is not None and (known.__module__, known.__qualname__) != (cls.__module__,
                                                                        cls.__qualname__):
        raise TypeError(f"model kind {cls.kind!r} is taken by {known.__qualname__}")
    _MODEL_CLASSES[cls.kind] = cls


def _known_kinds() -> str:
    return " or ".join(repr(kind) for kind in sorted(_MODEL_CLASSES))


def map_bases(operator: sp.spmatrix, bases: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-vertex arrays ``(N, ...)`` mapped by a sparse ``(N', N)`` vertex operator.

    The one place they are mapped (:meth:`FaceModel.subdivided` and the version-2 loader
    both use it), so the bases a file rebuilds equal the subdivided model's bit for bit.
    """
    return {key: (operator @ value.reshape(len(value), -1)).reshape(operator.shape[0],
                                                                    *value.shape[1:])
            for key, value in bases.items()}


def _basis_arrays(model: FaceModel) -> dict[str, np.ndarray]:
    """The per-vertex bases of ``model`` by entry name (``(N, ...)`` float64)."""
    if _MODEL_CLASSES.get(model.kind) is None:
        raise TypeError(f"cannot save a model of kind {model.kind!r}")
    return model.basis_arrays()


def _subdivide_bases(bases: dict[str, np.ndarray], faces: np.ndarray, levels: int
                     ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Bases ``(N₀, ...)`` on ``faces`` interpolated ``levels`` times at the edge midpoints.

    The same sparse products, level by level, as :meth:`FaceModel.subdivided`, so the
    result equals the subdivided model's bases bit for bit. Returns the bases and the fine
    triangles.
    """
    from facefit.geometry.subdivision import midpoint_subdivision

    for _ in range(levels):
        operator, faces = midpoint_subdivision(faces, len(next(iter(bases.values()))))
        bases = map_bases(operator, bases)
    return bases, faces


#: Largest fraction of a basis's (vertex, column) pairs that may differ from the
#: interpolation of the coarser basis and still be stored compactly, as sparse detail.
MAX_DETAIL_FRACTION = 0.25

#: A basis's finest-level detail: ``(rows (M,), columns (M,), values (M, 3))``.
Detail = tuple[np.ndarray, np.ndarray, np.ndarray]


def _sparse_detail(residual: np.ndarray, tolerance: float) -> Detail | None:
    """The entries of ``residual`` ``(N, 3, ...)`` above ``tolerance`` as sparse detail, or
    None when more than :data:`MAX_DETAIL_FRACTION` of its (vertex, column) pairs have any."""
    flat = residual.reshape(len(residual), 3, -1)
    used = np.abs(flat).max(axis=1) > tolerance                          # (N, C)
    if used.sum() > MAX_DETAIL_FRACTION * used.size:
        return None
    rows, columns = np.nonzero(used)
    return rows, columns, flat[rows, :, columns]


def _coarse_bases(model: FaceModel, dtype
                  ) -> tuple[int, np.ndarray, dict[str, np.ndarray], dict[str, Detail]]:
    """How often the bases of ``model`` are a midpoint subdivision of coarser bases.

    Peels subdivision levels off while the triangles are those of
    :func:`facefit.geometry.subdivision.midpoint_subdivision` of coarser ones and the bases
    of the new vertices are the averages of their edge ends, up to the rounding of ``dtype``
    (what storing them densely in ``dtype`` would cost anyway); on the finest level a
    sparse difference (:func:`_sparse_detail`) is kept as detail.

    Returns
    -------
    levels : int
        0 when the bases are not interpolated.
    faces : (F₀, 3) int64
        The coarsest triangles.
    bases : dict of str to (N₀, ...) float64
        The coarsest bases (the first ``N₀`` rows of the model's: old vertices keep their
        ids).
    detail : dict of str to Detail
        Per basis that has it, the finest level's difference from the interpolation.
    """
    from facefit.geometry.subdivision import midpoint_subdivision

    faces, bases = model.faces, _basis_arrays(model)
    levels, detail = 0, {}
    eps = float(np.finfo(dtype).eps) if np.issubdtype(dtype, np.floating) else 0.0
    while levels < MAX_BASIS_LEVELS and len(faces) and len(faces) % 4 == 0:
        n_fine, quarter = len(next(iter(bases.values()))), len(faces) // 4
        coarse = np.stack([faces[:quarter, 0], faces[quarter:2 * quarter, 1],
                           faces[2 * quarter:3 * quarter, 2]], axis=1)
        corners = np.sort(coarse[:, [[1, 2], [2, 0], [0, 1]]].reshape(-1, 2), axis=1)
        n_coarse = n_fine - len(np.unique(corners, axis=0))
        if n_coarse <= int(coarse.max()) or n_coarse <= 0:
            break
        operator, fine = midpoint_subdivision(coarse, n_coarse)
        if not np.array_equal(fine, faces):
            break
        coarser = {key: value[:n_coarse] for key, value in bases.items()}
        found: dict[str, Detail] | None = {}
        for key, value in bases.items():
            residual = value - map_bases(operator, {key: coarser[key]})[key]
            tolerance = eps * float(np.abs(value).max(initial=0.0))
            if np.abs(residual).max(initial=0.0) <= tolerance:
                continue
            sparse = _sparse_detail(residual, tolerance) if levels == 0 else None
            if sparse is None:
                found = None
                break
            found[key] = sparse
        if found is None:
            break
        detail.update(found)
        faces, bases, levels = coarse, coarser, levels + 1
    return levels, faces, bases, detail


def model_arrays(model: FaceModel, *, dtype=np.float64, compact: bool = True,
                 detail_dtype=None) -> dict[str, np.ndarray]:
    """The native-format arrays of ``model`` (floating-point data cast to ``dtype``, the
    bases' sparse detail to ``detail_dtype``, by default ``dtype``).

    ``compact``: a model whose bases are a midpoint subdivision of coarser ones (a
    personalised model) stores them once, on the coarse mesh (format version 2, see the
    module docstring); otherwise, or with ``compact=False``, the dense bases (version 1).
    """
    levels, coarse_faces, bases, detail = _coarse_bases(model, dtype) if compact else (
        0, model.faces, _basis_arrays(model), {})
    index_type = np.int32 if model.n_vertices < 2**31 else np.int64
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT_NAME),
        "format_version": np.array(2 if levels else 1),
        "kind": np.array(model.kind),
        "mean": model.mean.astype(dtype),
        "faces": model.faces.astype(index_type),
        "identity_names": np.array(model.identity_names, dtype=str).reshape(-1),
        "expression_names": np.array(model.expression_names, dtype=str).reshape(-1),
        "identity": model.identity.astype(np.float64),
        "metadata_json": np.array(json.dumps(model.metadata, sort_keys=True)),
    }
    for what, prior in (("identity", model.identity_prior),
                        ("expression", model.expression_prior)):
        arrays[f"{what}_sigma"] = prior.sigma
        arrays[f"{what}_lower"] = prior.lower
        arrays[f"{what}_upper"] = prior.upper
    for key, value in bases.items():
        arrays[key] = value.astype(dtype)
    if levels:
        arrays["basis_levels"] = np.array(levels)
        arrays["basis_faces"] = coarse_faces.astype(index_type)
    for key, (rows, columns, values) in detail.items():
        arrays[f"detail/{key}/rows"] = rows.astype(np.int32)
        arrays[f"detail/{key}/columns"] = columns.astype(np.int32)
        arrays[f"detail/{key}/values"] = values.astype(detail_dtype or dtype)
    for name, ids in model.landmarks.items():
        arrays[f"landmarks/{name}"] = ids.astype(np.int32)
    for name, ids in model.regions.items():
        arrays[f"regions/{name}"] = ids.astype(np.int32)
    return arrays


#: zlib level of compressed model files. Level 3 makes the default model personalised
#: (float32) 7.01 MB in 0.45 s; numpy's ``savez_compressed`` (level 6) 7.03 MB in 0.93 s;
#: level 1 7.43 MB in 0.30 s.
NPZ_COMPRESSLEVEL = 3


def save_native(model: FaceModel, path: str | PathLike, *, dtype=np.float64,
                compresslevel: int = NPZ_COMPRESSLEVEL, compact: bool = True,
                detail_dtype=None) -> None:
    """Write ``model`` to ``path`` (``.npz``) atomically.

    ``dtype=np.float32`` halves the size at ~1e-4 mm precision (used for the embedded model).
    ``compact``: the bases of a subdivided model (a personalised one) are stored once, on
    the coarse mesh (see the module docstring: the default model personalised is 7.0 MiB
    instead of 29 MB in float32). ``detail_dtype``: that of the bases' sparse detail
    (default ``dtype``). ``compresslevel``: zlib level 1–9, 0 to store the arrays
    uncompressed.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    arrays = model_arrays(model, dtype=dtype, compact=compact, detail_dtype=detail_dtype)
    with atomic_path(path) as tmp:
        write_npz(tmp, arrays, compresslevel=compresslevel)


def write_npz(path: str | PathLike, arrays: dict[str, np.ndarray], *,
              compresslevel: int) -> None:
    """Write ``arrays`` as an ``.npz`` archive (what ``np.load`` reads), deflated at
    ``compresslevel`` (1–9; 0 stores them uncompressed); never pickles. At level 6 the
    bytes are those of ``np.savez_compressed``."""
    compression = zipfile.ZIP_DEFLATED if compresslevel else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", compression=compression,
                         compresslevel=compresslevel or None) as archive:
        for key, value in arrays.items():
            with archive.open(f"{key}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)


def is_native(path: str | PathLike) -> bool:
    """True when ``path`` is a zip archive holding facefit's ``format.npy`` entry."""
    try:
        with zipfile.ZipFile(path) as archive:
            return "format.npy" in archive.namelist()
    except (OSError, zipfile.BadZipFile):
        return False


def load_native(path: str | PathLike) -> FaceModel:
    """Read a model written by :func:`save_native`.

    Every entry is checked against the layout in the module docstring (dtype kind, shape,
    finite values, a JSON object for the metadata) before a model is built, and the
    model's own checks (bases finite, σ > 0, lower ≤ upper, ids in range) follow.

    Raises
    ------
    FileFormatError
        When the file is not a facefit model, is truncated or corrupted, or holds missing,
        mistyped or inconsistent arrays; the message names the file and the entry.
    """
    from facefit.models._files import blamed_on, read_npz

    path = Path(path)
    arrays = read_npz(path)

    def text(key: str, default: str | None = None) -> str:
        if key not in arrays:
            if default is not None:
                return default
            raise FileFormatError(path, f"missing entry {key!r}")
        value = arrays[key]
        if value.shape != () or value.dtype.kind != "U":
            raise FileFormatError(path, f"entry {key!r}: expected a text scalar, found "
                                        f"{value.dtype} of shape {value.shape}")
        return str(value)

    found = text("format", "nothing")
    if found != FORMAT_NAME:
        raise FileFormatError(path, f"expected a {FORMAT_NAME!r} archive, found format {found!r}")
    version = arrays.get("format_version")
    if version is None or version.shape != () or version.dtype.kind not in "iu":
        raise FileFormatError(path, "entry 'format_version': expected an integer scalar")
    version = int(version)
    if version > FORMAT_VERSION:
        raise FileFormatError(path, f"format version {version} is newer than this facefit "
                                    f"(reads up to {FORMAT_VERSION})")
    kind = text("kind")
    model_class = _MODEL_CLASSES.get(kind)
    if model_class is None:
        raise FileFormatError(path, f"expected kind {_known_kinds()}, found {kind!r}")

    def need(key: str, kinds: str = "fiu", ndim: int | None = None) -> np.ndarray:
        if key not in arrays:
            raise FileFormatError(path, f"missing array {key!r} for a {kind} model")
        value = arrays[key]
        if value.dtype.kind not in kinds:
            expected = {"iu": "integers", "U": "text"}.get(kinds, "numbers")
            raise FileFormatError(path, f"entry {key!r}: expected {expected}, found "
                                        f"{value.dtype}")
        if ndim is not None and value.ndim != ndim:
            raise FileFormatError(path, f"entry {key!r}: expected {ndim} dimension(s), found "
                                        f"shape {value.shape}")
        return value

    def ids(prefix: str) -> dict[str, np.ndarray]:
        out = {}
        for key in arrays:
            if key.startswith(prefix):
                out[key.split("/", 1)[1]] = need(key, "iu", 1)
        return out

    try:
        metadata = json.loads(text("metadata_json"))
    except ValueError as exc:
        raise FileFormatError(path, f"entry 'metadata_json': expected JSON, found "
                                    f"unreadable text ({exc})") from None
    if not isinstance(metadata, dict):
        raise FileFormatError(path, f"entry 'metadata_json': expected a JSON object, found "
                                    f"{type(metadata).__name__}")
    with blamed_on(path):
        common = dict(
            identity_names=[str(s) for s in need("identity_names", "U", 1)],
            expression_names=[str(s) for s in need("expression_names", "U", 1)],
            identity_prior=CoefficientPrior(need("identity_sigma", ndim=1),
                                            need("identity_lower", ndim=1),
                                            need("identity_upper", ndim=1)),
            expression_prior=CoefficientPrior(need("expression_sigma", ndim=1),
                                              need("expression_lower", ndim=1),
                                              need("expression_upper", ndim=1)),
            landmarks=ids("landmarks/"),
            regions=ids("regions/"),
            identity=need("identity", ndim=1),
            metadata=metadata,
        )
        mean, faces = need("mean", ndim=2), need("faces", "iu", 2)
        bases = {key: need(key, ndim=ndim) for key, ndim in model_class.basis_ndims.items()}
        compact = version >= 2 and "basis_levels" in arrays
        stray = sorted({key.split("/")[1] for key in arrays if key.startswith("detail/")}
                       - (set(bases) if compact else set()))
        if stray:
            raise FileFormatError(path, f"entries 'detail/{stray[0]}/...': detail of no "
                                        f"subdivided basis of this {kind} model")
        if compact:
            bases = _rebuilt_bases(path, arrays, need, bases, faces, len(mean))
        return model_class.from_basis_arrays(mean, faces, bases, **common)


def _rebuilt_bases(path: Path, arrays: dict, need, bases: dict[str, np.ndarray],
                   faces: np.ndarray, n_vertices: int) -> dict[str, np.ndarray]:
    """The dense bases of a version-2 file: its coarse bases subdivided ``basis_levels``
    times, checked against the model's own triangles and vertex count."""
    levels = need("basis_levels", "iu")
    if levels.shape != () or not 1 <= int(levels) <= MAX_BASIS_LEVELS:
        raise FileFormatError(path, f"entry 'basis_levels': expected an integer in "
                                    f"1..{MAX_BASIS_LEVELS}, found {levels!r}")
    coarse_faces = need("basis_faces", "iu", 2)
    rows = {len(value) for value in bases.values()}
    if len(rows) != 1:
        raise FileFormatError(path, "the bases have different numbers of rows: "
                                    f"{sorted(rows)}")
    n_coarse = rows.pop()
    if coarse_faces.shape[1:] != (3,) or len(coarse_faces) == 0 or \
            coarse_faces.min() < 0 or coarse_faces.max() >= n_coarse:
        raise FileFormatError(path, f"entry 'basis_faces': expected (F, 3) vertex ids below "
                                    f"{n_coarse}, found shape {coarse_faces.shape}")
    # the size the subdivision will have, from the edge count, before allocating it
    expected_faces = len(coarse_faces) * 4 ** int(levels)
    if expected_faces != len(faces):
        raise FileFormatError(path, f"entry 'basis_faces': {len(coarse_faces)} triangles "
                                    f"subdivided {int(levels)} times give {expected_faces}, "
                                    f"but the model has {len(faces)}")
    dense, fine = _subdivide_bases({key: np.asarray(value, dtype=np.float64)
                                    for key, value in bases.items()},
                                   coarse_faces.astype(np.int64), int(levels))
    if len(fine) != len(faces) or not np.array_equal(fine, faces):
        raise FileFormatError(path, f"entry 'basis_faces' subdivided {int(levels)} times "
                                    f"does not give the model's triangles 'faces'")
    n_fine = len(next(iter(dense.values())))
    if n_fine != n_vertices:
        raise FileFormatError(path, f"the bases subdivided {int(levels)} times have {n_fine} "
                                    f"vertices, but the mean has {n_vertices}")
    for key, value in dense.items():
        if f"detail/{key}/rows" in arrays:
            _add_detail(path, need, key, value.reshape(n_fine, 3, -1))
    return dense


def _add_detail(path: Path, need, key: str, basis: np.ndarray) -> None:
    """Add the ``detail/<key>/...`` entries to ``basis`` ``(N, 3, C)`` (a view of the
    rebuilt basis), after checking their shapes, ranges and values."""
    prefix = f"detail/{key}/"
    rows, columns = need(prefix + "rows", "iu", 1), need(prefix + "columns", "iu", 1)
    values = need(prefix + "values", "f", 2)
    if not len(rows) == len(columns) == len(values) or values.shape[1:] != (3,):
        raise FileFormatError(path, f"entry {prefix}values: expected ({len(rows)}, 3) "
                                    f"beside {len(rows)} rows and {len(columns)} columns, "
                                    f"found {values.shape}")
    for name, index, size in (("rows", rows, basis.shape[0]), ("columns", columns,
                                                                basis.shape[2])):
        if index.size and (index.min() < 0 or index.max() >= size):
            raise FileFormatError(path, f"entry {prefix}{name}: expected ids below {size}, "
                                        f"found {index.min()}..{index.max()}")
    if not np.all(np.isfinite(values)):
        raise FileFormatError(path, f"entry {prefix}values: holds NaN or inf")
    np.add.at(basis, (rows.astype(np.int64), slice(None), columns.astype(np.int64)),
              values.astype(np.float64))
