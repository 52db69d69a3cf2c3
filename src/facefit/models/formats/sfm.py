"""eos / Surrey Face Model loader (cereal ``BinaryArchive`` ``.bin`` files).

Byte layout (little-endian, no padding; see the eos ``MorphableModel::serialize`` code):

- ``Eigen::MatrixXf``: ``int32 rows, int32 cols``, then ``rows*cols`` float32, column-major.
- ``std::vector<std::array<int,3>>``: ``uint64 count``, then ``count*3`` int32;
  ``std::vector<std::array<double,2>>``: ``uint64 count``, then ``count*2`` float64.
- ``std::string``: ``uint64 length``, UTF-8 bytes. ``std::vector<T>``: ``uint64 count``, items.
- ``PcaModel``: mean, orthonormal basis, eigenvalues (three matrices), triangle list.
- ``Blendshape``: name (string), deformation (matrix, ``xyzxyz`` offsets in mm).
- ``MorphableModel``: ``uint32`` class version, then by version —
  v1: shape PcaModel, colour PcaModel, texture coordinates;
  v2: shape, colour, expression model, texture coordinates;
  v3: shape, colour, expression model, landmark definitions, texture coordinates;
  v4: as v3 then texture triangle indices.
  The expression model is ``optional<variant<PcaModel, vector<Blendshape>>>``: a 1-byte
  ``nullopt`` flag (1 = absent), then an ``int32`` variant index (0 PcaModel, 1 Blendshapes)
  and the value. Landmark definitions are ``optional<unordered_map<string,int>>``: the flag,
  ``uint64 count``, then (string, int32) pairs.

An instance equals eos's ``MorphableModel::draw_sample``: ``mean + rescaled_basis @ α``
(``rescaled = orthonormal * sqrt(eigenvalues)``, so ``α ~ N(0, 1)``) plus ``blendshapes @ ψ``
or, for an expression PCA model, its own ``mean + rescaled @ ψ_e`` (its mean is folded into
the model mean).
"""

from __future__ import annotations

import logging
import tomllib
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError
from facefit.models._files import blamed_on
from facefit.models.coefficients import CoefficientPrior
from facefit.models.formats._binary import BinaryReader, read_bytes
from facefit.models.linear import LinearFaceModel

log = logging.getLogger(__name__)

#: Largest plausible matrix side; anything bigger means we are reading garbage.
_MAX_SIDE = 1 << 28


def _matrix(r: BinaryReader, what: str) -> np.ndarray:
    start = r.offset
    rows = r.scalar("<i4", f"rows of {what}")
    cols = r.scalar("<i4", f"cols of {what}")
    if not (0 <= rows < _MAX_SIDE and 0 <= cols < _MAX_SIDE):
        raise r.fail(f"{what} at offset {start}: expected a matrix size, found {rows} x {cols}")
    return r.array("<f4", rows * cols, what).reshape(cols, rows).T.astype(np.float64)


def _count(r: BinaryReader, what: str, item_bytes: int) -> int:
    start = r.offset
    count = r.scalar("<u8", f"count of {what}")
    if count * item_bytes > r.remaining:
        raise r.fail(f"truncated: expected {count * item_bytes} bytes for {count} {what} at "
                     f"offset {r.offset}, found {r.remaining} (count read at offset {start})")
    return int(count)


def _triangles(r: BinaryReader, what: str) -> np.ndarray:
    n = _count(r, what, 12)
    return r.array("<i4", 3 * n, what).reshape(n, 3).astype(np.int64)


def _pca_model(r: BinaryReader, what: str) -> dict[str, np.ndarray]:
    mean = _matrix(r, f"{what} mean")
    basis = _matrix(r, f"{what} orthonormal basis")
    eigenvalues = _matrix(r, f"{what} eigenvalues")
    triangles = _triangles(r, f"{what} triangles")
    if mean.size and (mean.shape[1] != 1 or basis.shape[0] != mean.shape[0]
                      or eigenvalues.size != basis.shape[1]):
        raise r.fail(f"{what}: expected mean (D, 1), basis (D, K) and eigenvalues (K, 1), "
                     f"found {mean.shape}, {basis.shape}, {eigenvalues.shape}")
    if np.any(eigenvalues < 0):
        raise r.fail(f"{what}: expected non-negative eigenvalues, found {eigenvalues.min()}")
    return {"mean": mean[:, 0] if mean.size else mean.reshape(0), "basis": basis,
            "eigenvalues": eigenvalues.reshape(-1), "triangles": triangles}


def _blendshapes(r: BinaryReader) -> tuple[list[str], np.ndarray]:
    n = _count(r, "blendshapes", 16)
    names, offsets = [], []
    for k in range(n):  # a handful of named records, not per-vertex work
        names.append(r.string(f"name of blendshape {k}"))
        deformation = _matrix(r, f"deformation of blendshape {k} ({names[-1]!r})")
        if offsets and deformation.shape != offsets[0].shape:
            raise r.fail(f"blendshape {names[-1]!r}: expected shape {offsets[0].shape}, "
                         f"found {deformation.shape}")
        offsets.append(deformation)
    if not offsets:
        return [], np.zeros((0, 0))
    return names, np.concatenate(offsets, axis=1)


def read_blendshapes(path: str | PathLike) -> tuple[list[str], np.ndarray]:
    """Read an eos ``std::vector<Blendshape>`` file.

    Returns
    -------
    names : list of str
    offsets : (3N, E) float64
        Interleaved ``xyz`` offsets in mm, one column per blendshape.
    """
    path = Path(path)
    r = BinaryReader(path, read_bytes(path))
    names, offsets = _blendshapes(r)
    r.expect_end("the blendshapes")
    return names, offsets


def read_landmark_mapping(path: str | PathLike, n_vertices: int) -> np.ndarray:
    """``(68,)`` vertex ids from an eos ``ibug_to_sfm.txt`` TOML mapping, ``-1`` where unmapped.

    Mapped ids not present in a model of ``n_vertices`` vertices (the file's ids above 845
    exist only in the finer SFM resolutions) become ``-1`` with a warning.
    """
    path = Path(path)
    try:
        table = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileFormatError(path, "no such file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise FileFormatError(path, f"expected a TOML landmark mapping, found unreadable "
                                    f"content ({exc})") from None
    mapping = table.get("landmark_mappings")
    if not isinstance(mapping, dict):
        raise FileFormatError(path, f"expected a [landmark_mappings] table, found sections "
                                    f"{sorted(table)}")
    ids = np.full(68, -1, dtype=np.int64)
    for key, vertex in mapping.items():
        if not (str(key).isdigit() and 1 <= int(key) <= 68 and isinstance(vertex, int)):
            raise FileFormatError(path, f"expected 'ibug number (1..68) = vertex id', found "
                                        f"{key} = {vertex!r}")
        ids[int(key) - 1] = vertex
    outside = (ids >= n_vertices) | (ids < -1)
    if outside.any():
        log.warning("%s: landmarks %s map to vertices outside this %d-vertex model; left "
                    "undefined", path, (np.flatnonzero(outside) + 1).tolist(), n_vertices)
        ids[outside] = -1
    return ids


def load_sfm(path: str | PathLike, *, expressions: str | PathLike | None = None,
             landmarks: str | PathLike | None = None) -> LinearFaceModel:
    """Load an eos ``MorphableModel`` ``.bin`` (Surrey Face Model) as a linear model.

    Parameters
    ----------
    path
        The model file (class versions 1–4).
    expressions : path, optional
        An eos blendshapes ``.bin`` (e.g. ``expression_blendshapes_3448.bin``). Overrides an
        expression model stored in the model file.
    landmarks : path, optional
        ``ibug_to_sfm.txt`` (TOML); gives the ``ibug68`` landmark set.

    Returns
    -------
    LinearFaceModel
        Identity basis ``orthonormal * sqrt(eigenvalues)`` (coefficients N(0, 1) as in eos);
        blendshape weights bounded to ``[0, 1]``, or unit-Gaussian expression PCA coefficients.

    Raises
    ------
    FileFormatError
        Unsupported version, truncated or inconsistent data, in the model or blendshapes file.
    """
    path = Path(path)
    r = BinaryReader(path, read_bytes(path))
    version = r.scalar("<u4", "MorphableModel class version")
    if not 1 <= version <= 4:
        raise r.fail(f"expected an eos MorphableModel class version 1..4 at offset 0, "
                     f"found {version}")
    shape = _pca_model(r, "shape model")
    _pca_model(r, "colour model")
    expression_pca, names, offsets = None, [], None
    if version >= 2:
        absent = r.scalar("u1", "expression model presence flag")
        if absent not in (0, 1):
            raise r.fail(f"expected an optional flag 0 or 1 at offset {r.offset - 1}, "
                         f"found {absent}")
        if not absent:
            which = r.scalar("<i4", "expression model variant index")
            if which == 0:
                expression_pca = _pca_model(r, "expression PCA model")
            elif which == 1:
                names, offsets = _blendshapes(r)
            else:
                raise r.fail(f"expected expression model variant 0 (PcaModel) or 1 "
                             f"(Blendshapes) at offset {r.offset - 4}, found {which}")
    if version >= 3:
        absent = r.scalar("u1", "landmark definitions presence flag")
        if not absent:
            for k in range(_count(r, "landmark definitions", 12)):
                r.string(f"landmark definition {k} name")
                r.scalar("<i4", f"landmark definition {k} vertex")
    n_uv = _count(r, "texture coordinates", 16)
    r.array("<f8", 2 * n_uv, "texture coordinates")
    if version >= 4:
        _triangles(r, "texture triangle indices")
    r.expect_end(f"a version {version} MorphableModel")

    dim = shape["mean"].size
    if dim == 0 or dim % 3:
        raise r.fail(f"expected a shape mean of 3N values, found {dim}")
    n = dim // 3
    identity_basis = (shape["basis"] * np.sqrt(shape["eigenvalues"])).reshape(n, 3, -1)
    mean = shape["mean"].copy()
    if expressions is not None:
        names, offsets = read_blendshapes(expressions)
        source = Path(expressions)
    else:
        source = path
    if expression_pca is not None and expressions is None:
        if expression_pca["mean"].size != dim:
            raise r.fail(f"expected an expression model of dimension {dim}, found "
                         f"{expression_pca['mean'].size}")
        mean = mean + expression_pca["mean"]
        expression_basis = (expression_pca["basis"]
                            * np.sqrt(expression_pca["eigenvalues"])).reshape(n, 3, -1)
        names = [f"expression{i:03d}" for i in range(expression_basis.shape[2])]
        expression_prior = CoefficientPrior.gaussian(np.ones(len(names)))
    elif offsets is not None and offsets.size:
        if offsets.shape[0] != dim:
            raise FileFormatError(source, f"expected blendshapes of dimension {dim} (3 x {n} "
                                          f"vertices), found {offsets.shape[0]}")
        expression_basis = offsets.reshape(n, 3, -1)
        expression_prior = CoefficientPrior.bounded(len(names))
    else:
        expression_basis = np.zeros((n, 3, 0))
        names, expression_prior = [], CoefficientPrior.bounded(0)

    model_landmarks = {}
    if landmarks is not None:
        model_landmarks["ibug68"] = read_landmark_mapping(landmarks, n)
    with blamed_on(path):
        return LinearFaceModel(
            mean.reshape(n, 3), shape["triangles"], identity_basis, expression_basis,
            identity_names=[f"shape{i:03d}" for i in range(identity_basis.shape[2])],
            expression_names=names,
            identity_prior=CoefficientPrior.gaussian(np.ones(identity_basis.shape[2])),
            expression_prior=expression_prior,
            landmarks=model_landmarks,
            # The SFM is a face mask (forehead to chin, no scalp, ears or neck).
            regions={"face": np.arange(n)},
            metadata={
                "name": f"Surrey Face Model ({n} vertices)",
                "source": f"eos MorphableModel v{version}: {path.name}",
                "license": "see the model's licence (the SFM is free for non-commercial use "
                           "only)",
                "source_units": "mm",
            },
        )
