"""FaceWarehouse bilinear core tensor loader (``core.bin`` of the FaceWarehouse toolkit).

Layout: a header of three int32 ``(n_exp, n_id, 3N)`` (47, 50, 34530 for the released core),
then ``n_exp * n_id * 3N`` float32 in that order (C order: the vertex coordinate varies
fastest, interleaved ``xyz``). A face is ``Cr ×₂ w_id ×₃ w_exp`` with no separate mean, so
the model's mean is zero and the core is used as it is. The topology is not in the file:
pass ``faces=`` (an ``(F, 3)`` array or an OBJ of the FaceWarehouse mesh); without it the
model has no triangles and fitting code that needs a surface cannot use it.

Since the instance is bilinear, zero coefficients give a zero mesh: pass ``identity=`` and
``neutral_expression=`` (e.g. the coefficients of a neutral training face) to get a usable
default instance. The released core is in the toolkit's own units; ``scale=`` converts to mm.
"""

from __future__ import annotations

import logging
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError, InvalidInputError
from facefit.models.coefficients import CoefficientPrior
from facefit.models.formats._binary import BinaryReader, read_bytes
from facefit.models.formats.obj import read_obj
from facefit.models.multilinear import MultilinearFaceModel

log = logging.getLogger(__name__)


def matches_header(head: bytes, size: int | None = None) -> bool:
    """True when ``head`` (the first bytes) is a plausible core-tensor header.

    With ``size`` (the file's byte count), the header must also predict that size exactly.
    """
    if len(head) < 12:
        return False
    n_exp, n_id, dim = (int(d) for d in np.frombuffer(head, "<i4", 3))
    if not (n_exp > 0 and n_id > 0 and dim > 0 and dim % 3 == 0 and n_exp * n_id * dim < 2**34):
        return False
    return size is None or 12 + 4 * n_exp * n_id * dim == size


def _faces(faces, n_vertices: int) -> np.ndarray:
    if faces is None:
        log.warning("FaceWarehouse core tensor loaded without faces: the model has no "
                    "triangles; pass faces= (array or OBJ path) for surface fitting")
        return np.zeros((0, 3), dtype=np.int64)
    if isinstance(faces, str | PathLike):
        mesh = read_obj(faces)
        if len(mesh.vertices) != n_vertices:
            raise FileFormatError(faces, f"expected a mesh of {n_vertices} vertices like the "
                                         f"core tensor, found {len(mesh.vertices)}")
        return mesh.faces
    arr = np.asarray(faces)
    if arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.integer):
        raise InvalidInputError(f"faces must be an (F, 3) integer array or an OBJ path, got "
                                f"{arr.shape} {arr.dtype}")
    return arr.astype(np.int64)


def load_facewarehouse(path: str | PathLike, *, faces=None, scale: float = 1.0, identity=None,
                       neutral_expression=None) -> MultilinearFaceModel:
    """Load a FaceWarehouse core tensor as a :class:`MultilinearFaceModel`.

    Parameters
    ----------
    path
        ``core.bin``.
    faces : (F, 3) int array or path to an OBJ, optional
        The mesh topology (not stored in the file).
    scale : float
        Factor from the file's units to mm.
    identity : (n_id,) array_like, optional
        Default identity coefficients (zeros when omitted).
    neutral_expression : (n_exp,) array_like, optional
        Expression coefficients of the neutral face (zeros when omitted).

    Raises
    ------
    FileFormatError
        When the header is implausible or the data size disagrees with it.
    """
    path = Path(path)
    data = read_bytes(path)
    r = BinaryReader(path, data)
    dims = r.array("<i4", 3, "header (n_exp, n_id, 3N)").astype(np.int64)
    n_exp, n_id, dim = (int(d) for d in dims)
    if min(dims) <= 0 or dim % 3:
        raise r.fail(f"expected a header of positive (n_exp, n_id, 3N) with 3N divisible by 3, "
                     f"found {tuple(dims.tolist())}")
    values = r.array("<f4", n_exp * n_id * dim, f"a {n_exp} x {n_id} x {dim} float32 core")
    r.expect_end("the core tensor")
    if not np.all(np.isfinite(values)):
        raise r.fail("expected finite core values, found NaN or inf")
    if not np.isfinite(scale) or scale <= 0:
        raise InvalidInputError(f"scale must be a positive number, got {scale!r}")
    n = dim // 3
    core = (values.astype(np.float64) * scale).reshape(n_exp, n_id, n, 3).transpose(2, 3, 1, 0)
    kwargs = {"identity": identity} if identity is not None else {}
    triangles = _faces(faces, n)
    # The file was checked above; errors from here on are about the caller's options.
    return MultilinearFaceModel(
        np.zeros((n, 3)), triangles, core, neutral_expression=neutral_expression,
        identity_names=[f"identity{i:03d}" for i in range(n_id)],
        expression_names=[f"expression{i:03d}" for i in range(n_exp)],
        # The file holds no training coefficients, hence no spread to set a prior from.
        identity_prior=CoefficientPrior.gaussian(np.full(n_id, np.inf)),
        expression_prior=CoefficientPrior.gaussian(np.full(n_exp, np.inf)),
        metadata={
            "name": f"FaceWarehouse bilinear model ({n} vertices)",
            "source": f"FaceWarehouse core tensor {path.name}",
            "license": "see the FaceWarehouse licence (non-commercial research use)",
            "scale_to_mm": float(scale),
        },
        **kwargs,
    )
