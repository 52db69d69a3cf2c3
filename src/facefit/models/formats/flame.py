"""FLAME loader (``generic_model.pkl`` / ``.npz``), read without executing code from the file.

FLAME ships as a Python-2 pickle of a dict holding ``v_template`` ``(N, 3)`` (metres),
``shapedirs`` ``(N, 3, n_shape + n_expression)`` (300 identity + 100 expression directions in
FLAME 2020, each scaled so that coefficients are N(0, 1)), ``f`` ``(F, 3)`` triangles, plus
``posedirs``, ``J_regressor`` (a scipy sparse matrix), ``weights`` and ``kintree_table`` used
for articulation, which a shape model does not need. An instance of this loader equals
FLAME's ``v_template + shapedirs @ [β, ψ]`` with zero pose, converted to millimetres.

Pickles can run arbitrary code when loaded, so :class:`RestrictedUnpickler` resolves only
the few globals that rebuild numpy arrays, numpy dtypes/scalars and scipy sparse matrices,
and even those to facefit's own stand-ins: arrays are rebuilt from ``(shape, dtype,
bytes)`` with plain bool/integer/float dtypes only (never object dtype, never a buffer the
file supplies). Anything else (``os.system``, ``chumpy`` objects, …) is refused before it
can run.
"""

from __future__ import annotations

import functools
import io
import math
import pickle
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError, InvalidInputError
from facefit.models._files import blamed_on, read_npz
from facefit.models.coefficients import CoefficientPrior
from facefit.models.formats._binary import read_bytes
from facefit.models.linear import LinearFaceModel

M_TO_MM = 1000.0

_NUMPY_MODULES = {"numpy", "numpy.core.multiarray", "numpy._core.multiarray",
                  "numpy.core.numeric", "numpy._core.numeric"}
_SPARSE_NAMES = {"csc_matrix", "csr_matrix", "coo_matrix", "csc_array", "csr_array",
                 "coo_array"}
#: Array element kinds the unpickler rebuilds: bool, signed/unsigned integers, floats.
SAFE_KINDS = "biuf"
#: Nesting depth of lists/tuples/dicts accepted around the arrays.
MAX_DEPTH = 32


def _fail(path: Path, problem: str) -> FileFormatError:
    return FileFormatError(path, f"refused to unpickle: {problem} (the file may be corrupted "
                                 "or malicious)")


class _DtypeSpec:
    """Stands in for ``numpy.dtype(...)`` until its pickled state is checked.

    Only plain numeric/bool dtypes are accepted: never object, structured, sub-array or
    void dtypes, whose pickled state could make numpy read memory as Python objects.
    """

    def __init__(self, path: Path, spec, align=False, copy=True):
        self.path = path
        if not isinstance(spec, str):
            raise _fail(path, f"numpy.dtype({type(spec).__name__}): only dtype codes such as "
                              "'f8' are allowed")
        try:
            dtype = np.dtype(spec)
        except TypeError as exc:
            raise _fail(path, f"unknown dtype {spec!r} ({exc})") from None
        self.dtype = _check_dtype(path, dtype)

    def __setstate__(self, state):
        # (version, byte order, subdescr, names, fields, elsize, alignment, flags[, metadata])
        if not isinstance(state, tuple) or len(state) < 8 or state[0] not in (3, 4):
            raise _fail(self.path, f"unexpected numpy dtype state {state!r:.80}")
        order, subdescr, names, fields = state[1:5]
        if subdescr is not None or names is not None or fields is not None:
            raise _fail(self.path, "structured or sub-array dtypes are not allowed")
        if order not in ("<", ">", "|", "="):
            raise _fail(self.path, f"unexpected dtype byte order {order!r}")
        if order in "<>" and self.dtype.itemsize > 1:
            self.dtype = self.dtype.newbyteorder(order)


def _check_dtype(path: Path, dtype) -> np.dtype:
    if isinstance(dtype, _DtypeSpec):
        dtype = dtype.dtype
    if not isinstance(dtype, np.dtype) or dtype.kind not in SAFE_KINDS or dtype.fields \
            or dtype.subdtype is not None or dtype.hasobject:
        raise _fail(path, f"dtype {dtype!r}: only plain bool, integer and float arrays are "
                          "allowed")
    return dtype


def _raw_bytes(path: Path, data) -> bytes:
    if isinstance(data, str):  # Python 2 str read with encoding="latin1"
        return data.encode("latin1")
    if isinstance(data, bytes | bytearray):
        return bytes(data)
    if isinstance(data, pickle.PickleBuffer):
        return bytes(data.raw())
    raise _fail(path, f"array data must be raw bytes, found {type(data).__name__} (object "
                      "arrays are not allowed)")


def _shape(path: Path, shape) -> tuple[int, ...]:
    if isinstance(shape, int) and not isinstance(shape, bool):
        shape = (shape,)
    if not isinstance(shape, tuple | list) or len(shape) > 32 or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise _fail(path, f"array shape must be non-negative integers, found {shape!r:.80}")
    return tuple(shape)


def build_array(path: Path, shape, dtype, data, *, fortran: bool = False) -> np.ndarray:
    """An array rebuilt from ``(shape, dtype, bytes)`` only, as a fresh native-order copy.

    Raises
    ------
    FileFormatError
        A dtype that is not plain bool/int/float, a shape that is not non-negative
        integers, or a byte count that does not match ``shape`` × item size.
    """
    dtype = _check_dtype(path, dtype)
    shape = _shape(path, shape)
    raw = _raw_bytes(path, data)
    count = math.prod(shape)
    if count * dtype.itemsize != len(raw):
        raise _fail(path, f"array of shape {shape} and dtype {dtype} needs "
                          f"{count * dtype.itemsize} bytes, found {len(raw)}")
    flat = np.frombuffer(raw, dtype=dtype, count=count)
    return flat.reshape(shape, order="F" if fortran else "C").astype(
        dtype.newbyteorder("="), order="C")


class _ArraySpec:
    """Returned by ``_reconstruct``; its pickled state becomes :attr:`array`."""

    def __init__(self, path: Path):
        self.path = path
        self.array: np.ndarray | None = None

    def __setstate__(self, state):
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise _fail(self.path, f"unexpected numpy array state {type(state).__name__}")
        if len(state) == 5:
            state = state[1:]  # (version, shape, dtype, is_fortran, data)
        shape, dtype, fortran, data = state
        self.array = build_array(self.path, shape, dtype, data, fortran=bool(fortran))


class _SparseSpec:
    """Stands in for a scipy sparse matrix; rebuilt from checked arrays after loading."""

    format = ""

    def __setstate__(self, state):
        self.state = state


class _NdarraySentinel:
    """What the name ``numpy.ndarray`` resolves to: usable only as ``_reconstruct``'s first
    argument, never called (``ndarray(shape, dtype, buffer)`` wraps caller-supplied memory)."""

    def __init__(self, path: Path):
        self.path = path

    def __call__(self, *args, **kwargs):
        raise _fail(self.path, "numpy.ndarray called directly (an array over a buffer taken "
                               "from the file)")


class RestrictedUnpickler(pickle.Unpickler):
    """An unpickler that rebuilds plain numeric arrays, and nothing that can run code.

    The names a numpy/scipy pickle uses resolve to facefit's own stand-ins: arrays are
    rebuilt by :func:`build_array` from ``(shape, dtype, bytes)`` (bool, integer and float
    dtypes only; never object dtype, never a buffer supplied by the file), numpy scalars
    likewise, and scipy sparse matrices from such arrays with their indices checked. Any
    other global (``os.system``, ``builtins.eval``, ``chumpy`` objects, …) is refused
    before it can run. Use :func:`restricted_load`, which also resolves the stand-ins.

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
        self._ndarray = _NdarraySentinel(self.path)
        self._sparse: dict[str, type] = {}

    def find_class(self, module: str, name: str):
        if (module, name) == ("_codecs", "encode"):
            return self._latin1_encode
        if module in ("copyreg", "copy_reg") and name == "_reconstructor":
            return self._reconstructor
        if module in _NUMPY_MODULES:
            if name == "ndarray":
                return self._ndarray
            if name == "dtype":
                return functools.partial(_DtypeSpec, self.path)
            if name == "_reconstruct":
                return self._reconstruct
            if name == "scalar":
                return self._scalar
            if name == "_frombuffer":
                return self._frombuffer
        if module.startswith("scipy.sparse") and name in _SPARSE_NAMES:
            if name not in self._sparse:
                self._sparse[name] = type(name, (_SparseSpec,), {"format": name[:3]})
            return self._sparse[name]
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

    def _reconstruct(self, subtype, shape, typecode):
        if subtype is not self._ndarray:
            raise _fail(self.path, f"_reconstruct of {type(subtype).__name__}: only plain "
                                   "numpy.ndarray is allowed")
        return _ArraySpec(self.path)

    def _scalar(self, dtype, data=None):
        dtype = _check_dtype(self.path, dtype)
        if data is None:
            raise _fail(self.path, "numpy scalar without data")
        return build_array(self.path, (), dtype, data)[()]

    def _frombuffer(self, buffer, dtype, shape, order="C"):
        return build_array(self.path, shape, dtype, buffer, fortran=order == "F")

    def _reconstructor(self, cls, base, state=None):
        if not (isinstance(cls, type) and issubclass(cls, _SparseSpec)) or base is not object \
                or state is not None:
            raise _fail(self.path, "copyreg._reconstructor is allowed for scipy sparse "
                                   "matrices only")
        return cls()

    def _latin1_encode(self, text, encoding="utf-8", errors="strict"):
        # Python 3 writes bytes into protocol-2 pickles as _codecs.encode(str, "latin1");
        # allow exactly that, not arbitrary codecs.
        if encoding not in ("latin1", "latin-1") or not isinstance(text, str) \
                or errors != "strict":
            raise FileFormatError(self.path, f"refused to unpickle _codecs.encode with "
                                             f"encoding {encoding!r}")
        return text.encode("latin1")


_PLAIN = (str, bytes, int, float, complex, bool, type(None), np.generic, np.ndarray)


def _resolve(path: Path, obj, memo: dict, depth: int = 0):
    """Replace the unpickler's stand-ins by arrays and sparse matrices; refuse anything
    else that is not a plain container or value."""
    if isinstance(obj, _PLAIN):
        if isinstance(obj, np.ndarray | np.generic):  # only build_array makes these
            _check_dtype(path, obj.dtype)
        return obj
    key = id(obj)
    if key in memo:
        return memo[key]
    if depth > MAX_DEPTH:
        raise _fail(path, f"containers nested deeper than {MAX_DEPTH} levels")
    if isinstance(obj, _ArraySpec):
        if obj.array is None:
            raise _fail(path, "a numpy array without its data")
        memo[key] = obj.array
    elif isinstance(obj, _SparseSpec):
        memo[key] = _sparse_matrix(path, obj, memo, depth)
    elif isinstance(obj, dict):
        out: dict = {}
        memo[key] = out
        for k, v in obj.items():
            out[_resolve(path, k, memo, depth + 1)] = _resolve(path, v, memo, depth + 1)
    elif isinstance(obj, list):
        out_list: list = []
        memo[key] = out_list
        out_list.extend(_resolve(path, v, memo, depth + 1) for v in obj)
    elif isinstance(obj, tuple):
        memo[key] = tuple(_resolve(path, v, memo, depth + 1) for v in obj)
    else:
        raise _fail(path, f"unexpected {type(obj).__name__} object")
    return memo[key]


def _sparse_matrix(path: Path, spec: _SparseSpec, memo: dict, depth: int):
    import scipy.sparse

    state = getattr(spec, "state", None)
    if not isinstance(state, dict):
        raise _fail(path, f"a scipy {type(spec).__name__} without its arrays")
    state = {k: _resolve(path, v, memo, depth + 1) for k, v in state.items()
             if k in ("data", "indices", "indptr", "row", "col", "coords", "_shape")}
    shape = _shape(path, state.get("_shape"))
    try:
        if spec.format == "coo":
            coords = state.get("coords") or (state.get("row"), state.get("col"))
            matrix = scipy.sparse.coo_matrix((state["data"], tuple(coords)), shape=shape)
        else:
            cls = scipy.sparse.csc_matrix if spec.format == "csc" else scipy.sparse.csr_matrix
            matrix = cls((state["data"], state["indices"], state["indptr"]), shape=shape)
            matrix.check_format(full_check=True)  # indices within the shape
    except (KeyError, TypeError, ValueError) as exc:
        raise _fail(path, f"inconsistent scipy {type(spec).__name__} ({exc})") from None
    return matrix


def restricted_load(path: str | PathLike) -> object:
    """Unpickle ``path`` with :class:`RestrictedUnpickler`; errors become FileFormatError.

    Returns plain Python containers, numbers and strings, numpy arrays and scalars of
    bool/integer/float dtypes, and scipy sparse matrices; nothing else.
    """
    path = Path(path)
    data = read_bytes(path)
    try:
        loaded = RestrictedUnpickler(io.BytesIO(data), path).load()
        return _resolve(path, loaded, {})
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
