"""FLAME loader (``generic_model.pkl`` / ``.npz``), read without executing code from the file.

FLAME ships as a Python-2 pickle of a dict holding ``v_template`` ``(N, 3)`` (metres),
``shapedirs`` ``(N, 3, n_shape + n_expression)`` (300 identity + 100 expression directions in
FLAME 2020, each scaled so that coefficients are N(0, 1)), ``f`` ``(F, 3)`` triangles, plus
``posedirs``, ``J_regressor`` (a scipy sparse matrix), ``weights`` and ``kintree_table`` used
for articulation, which a shape model does not need. An instance of this loader equals
FLAME's ``v_template + shapedirs @ [β, ψ]`` with zero pose, converted to millimetres.

Pickles can run arbitrary code when loaded, so :class:`RestrictedUnpickler` resolves only
the few globals that rebuild numpy arrays, numpy dtypes/scalars and scipy sparse matrices;
anything else (``os.system``, ``chumpy`` objects, …) is refused before it can run.
"""

from __future__ import annotations

import io
import pickle
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError, InvalidInputError
from facefit.models.base import CoefficientPrior
from facefit.models.formats._binary import read_bytes
from facefit.models.formats._files import blamed_on, read_npz
from facefit.models.linear import LinearFaceModel

M_TO_MM = 1000.0

_NUMPY_MODULES = {"numpy", "numpy.core.multiarray", "numpy._core.multiarray",
                  "numpy.core.numeric", "numpy._core.numeric"}
_NUMPY_NAMES = {"_reconstruct", "ndarray", "dtype", "scalar", "_frombuffer"}
_SPARSE_NAMES = {"csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array",
                 "coo_array"}


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that resolves only numpy array/dtype helpers and scipy sparse classes.

    Parameters
    ----------
    file
        Binary file object holding the pickle.
    path
        The file's name, for error messages.
    """

    def __init__(self, file, path: str | PathLike):
        # latin1: FLAME was pickled by Python 2, whose str holds raw array bytes.
        super().__init__(file, encoding="latin1")
        self.path = Path(path)

    def find_class(self, module: str, name: str):
        if (module, name) == ("_codecs", "encode"):
            return self._latin1_encode
        if module in _NUMPY_MODULES and name in _NUMPY_NAMES:
            if name in ("ndarray", "dtype"):
                return getattr(np, name)
            if name == "_frombuffer":
                from numpy._core.numeric import _frombuffer

                return _frombuffer
            from numpy._core import multiarray

            return getattr(multiarray, name)
        if module.startswith("scipy.sparse") and name in _SPARSE_NAMES:
            import scipy.sparse

            return getattr(scipy.sparse, name)
        if module.startswith("chumpy"):
            raise FileFormatError(
                self.path,
                f"holds chumpy objects ({module}.{name}), which facefit does not unpickle; "
                "convert the file to plain numpy arrays first (load it where chumpy is "
                "installed and save each array with np.asarray(...), e.g. to a FLAME .npz)",
            )
        raise FileFormatError(
            self.path,
            f"refused to unpickle {module}.{name}: only numpy arrays and scipy sparse "
            "matrices are allowed (the file may be corrupted or malicious)",
        )


    def _latin1_encode(self, text, encoding="utf-8", errors="strict"):
        # Python 3 writes bytes into protocol-2 pickles as _codecs.encode(str, "latin1");
        # allow exactly that, not arbitrary codecs.
        if encoding not in ("latin1", "latin-1") or not isinstance(text, str):
            raise FileFormatError(self.path, f"refused to unpickle _codecs.encode with "
                                             f"encoding {encoding!r}")
        return text.encode("latin1", errors)


def restricted_load(path: str | PathLike) -> object:
    """Unpickle ``path`` with :class:`RestrictedUnpickler`; errors become FileFormatError."""
    path = Path(path)
    data = read_bytes(path)
    try:
        return RestrictedUnpickler(io.BytesIO(data), path).load()
    except FileFormatError:
        raise
    except Exception as exc:  # any unpickling failure on untrusted bytes means a bad file
        raise FileFormatError(path, f"expected a pickle of numpy arrays, found unreadable data "
                                    f"({type(exc).__name__}: {exc})") from None


def _flame_arrays(path: Path, table) -> dict[str, np.ndarray]:
    if not hasattr(table, "keys"):
        raise FileFormatError(path, f"expected a dict of FLAME arrays, found "
                                    f"{type(table).__name__}")
    missing = [k for k in ("v_template", "shapedirs", "f") if k not in table]
    if missing:
        raise FileFormatError(path, f"expected FLAME arrays v_template, shapedirs and f; "
                                    f"missing {missing}, found {sorted(map(str, table.keys()))}")
    out = {}
    for key in ("v_template", "shapedirs", "f"):
        value = table[key]
        if not isinstance(value, np.ndarray):
            raise FileFormatError(path, f"expected {key} to be a numpy array, found "
                                        f"{type(value).__name__}")
        out[key] = value
    return out


def is_flame_npz(keys) -> bool:
    return all(k in keys for k in ("v_template", "shapedirs", "f"))


def load_flame(path: str | PathLike, *, n_shape: int = 300) -> LinearFaceModel:
    """Load a FLAME model (``.pkl`` or ``.npz``) as a linear model in millimetres.

    Parameters
    ----------
    path
        ``generic_model.pkl`` (pickle, read with :class:`RestrictedUnpickler`) or an
        ``.npz`` with the same array names (read with ``allow_pickle=False``).
    n_shape : int
        Leading ``shapedirs`` columns that are identity; the rest are expression (300 for
        FLAME 2020's 300 + 100).

    Returns
    -------
    LinearFaceModel
        Unit-Gaussian priors on both identity and expression (both are PCA spaces).

    Raises
    ------
    FileFormatError
        Not a FLAME file, chumpy content, disallowed pickle globals, inconsistent shapes.
    """
    path = Path(path)
    if path.suffix.lower() == ".npz":
        table = read_npz(path)
    else:
        table = restricted_load(path)
    arrays = _flame_arrays(path, table)
    template, shapedirs = arrays["v_template"], arrays["shapedirs"]
    if template.ndim != 2 or template.shape[1] != 3:
        raise FileFormatError(path, f"expected v_template of shape (N, 3), found {template.shape}")
    n = len(template)
    if shapedirs.ndim != 3 or shapedirs.shape[:2] != (n, 3):
        raise FileFormatError(path, f"expected shapedirs of shape ({n}, 3, K), found "
                                    f"{shapedirs.shape}")
    n_total = shapedirs.shape[2]
    if int(n_shape) != n_shape or not 0 <= n_shape <= n_total:
        raise InvalidInputError(f"n_shape must be an integer in 0..{n_total} (shapedirs has "
                                f"{n_total} columns), got {n_shape!r}")
    n_shape = int(n_shape)
    faces = arrays["f"]
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise FileFormatError(path, f"expected f as (F, 3) integers, found {faces.shape} "
                                    f"{faces.dtype}")
    dirs = shapedirs.astype(np.float64) * M_TO_MM
    n_ex = n_total - n_shape
    with blamed_on(path):
        return LinearFaceModel(
            template.astype(np.float64) * M_TO_MM, faces.astype(np.int64),
            dirs[:, :, :n_shape], dirs[:, :, n_shape:],
            identity_names=[f"shape{i:03d}" for i in range(n_shape)],
            expression_names=[f"expression{i:03d}" for i in range(n_ex)],
            identity_prior=CoefficientPrior.gaussian(np.ones(n_shape)),
            expression_prior=CoefficientPrior.gaussian(np.ones(n_ex)),
            metadata={
                "name": f"FLAME ({n} vertices)",
                "source": f"FLAME model file {path.name}",
                "license": "see the FLAME model licence (flame.is.tue.mpg.de)",
                "source_units": "m",
            },
        )
