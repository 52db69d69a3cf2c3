"""facefit's native model format: one ``.npz`` file, no pickle.

Layout (format version 1). Every entry is a plain numpy array; strings are stored as numpy
unicode arrays, so the file loads with ``np.load(path, allow_pickle=False)``.

==========================  ==========================  =======================================
key                         dtype, shape                meaning
==========================  ==========================  =======================================
``format``                  str scalar                  ``"facefit-model"``
``format_version``          int scalar                  ``1``
``kind``                    str scalar                  ``"linear"`` or ``"multilinear"``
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
==========================  ==========================  =======================================

Floating-point arrays keep the dtype they were saved with (the embedded default model is
float32 to stay small); they are converted to float64 on load.
"""

from __future__ import annotations

import json
import zipfile
from os import PathLike
from pathlib import Path

import numpy as np

from facefit._atomic import atomic_path
from facefit.errors import FileFormatError
from facefit.models.base import CoefficientPrior, FaceModel

FORMAT_NAME = "facefit-model"
FORMAT_VERSION = 1


def model_arrays(model: FaceModel, *, dtype=np.float64) -> dict[str, np.ndarray]:
    """The native-format arrays of ``model`` (floating-point data cast to ``dtype``)."""
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT_NAME),
        "format_version": np.array(FORMAT_VERSION),
        "kind": np.array(model.kind),
        "mean": model.mean.astype(dtype),
        "faces": model.faces.astype(np.int32 if model.n_vertices < 2**31 else np.int64),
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
    if model.kind == "linear":
        arrays["identity_basis"] = model.identity_basis.astype(dtype)
        arrays["expression_basis"] = model.expression_basis.astype(dtype)
    elif model.kind == "multilinear":
        arrays["core"] = model.core.astype(dtype)
    else:
        raise TypeError(f"cannot save a model of kind {model.kind!r}")
    for name, ids in model.landmarks.items():
        arrays[f"landmarks/{name}"] = ids.astype(np.int32)
    for name, ids in model.regions.items():
        arrays[f"regions/{name}"] = ids.astype(np.int32)
    return arrays


def save_native(model: FaceModel, path: str | PathLike, *, dtype=np.float64,
                compress: bool = True) -> None:
    """Write ``model`` to ``path`` (``.npz``) atomically.

    ``dtype=np.float32`` halves the size at ~1e-4 mm precision (used for the embedded model).
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    arrays = model_arrays(model, dtype=dtype)
    with atomic_path(path) as tmp:
        (np.savez_compressed if compress else np.savez)(tmp, **arrays)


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
    from facefit.models.formats._files import blamed_on, read_npz
    from facefit.models.linear import LinearFaceModel
    from facefit.models.multilinear import MultilinearFaceModel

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
    if kind not in ("linear", "multilinear"):
        raise FileFormatError(path, f"expected kind 'linear' or 'multilinear', found {kind!r}")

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
        if kind == "linear":
            return LinearFaceModel(mean, faces, need("identity_basis", ndim=3),
                                   need("expression_basis", ndim=3), **common)
        return MultilinearFaceModel(mean, faces, need("core", ndim=4), **common)
