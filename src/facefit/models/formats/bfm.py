"""Basel Face Model 2017 loader (statismo/scalismo ``.h5``; needs the optional ``h5py``).

Layout used (every other group, e.g. ``color``, is ignored)::

    shape/model/mean            (3N,)    float, mm, interleaved xyz
    shape/model/pcaBasis        (3N, K)  orthonormal columns
    shape/model/pcaVariance     (K,)     variances, mm²
    shape/representer/cells     (3, F)   triangles (0-based)
    shape/representer/points    (3, N)   reference points (used only to check N)
    expression/model/{mean,pcaBasis,pcaVariance}   optional, same conventions

An instance is ``shape_mean + expression_mean + U_s sqrt(σ²_s) α + U_e sqrt(σ²_e) ψ`` with
``α, ψ ~ N(0, 1)``, which is how scalismo draws samples.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError
from facefit.models._files import blamed_on
from facefit.models.coefficients import CoefficientPrior
from facefit.models.linear import LinearFaceModel

HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def _import_h5py(path: Path):
    try:
        import h5py
    except ImportError:
        raise FileFormatError(path, "reading BFM .h5 models needs the optional dependency "
                                    "h5py: pip install 'facefit[bfm]'") from None
    return h5py


def _dataset(path: Path, h5, key: str, ndim: int) -> np.ndarray:
    if key not in h5:
        raise FileFormatError(path, f"expected dataset {key!r} of a BFM 2017 file, not found")
    value = np.asarray(h5[key][()])
    if value.ndim == 2 and ndim == 1 and 1 in value.shape:
        value = value.reshape(-1)
    if value.ndim != ndim:
        raise FileFormatError(path, f"expected {key!r} with {ndim} dimensions, found shape "
                                    f"{value.shape}")
    return value


def _pca(path: Path, h5, group: str, dim: int | None) -> tuple[np.ndarray, np.ndarray]:
    mean = _dataset(path, h5, f"{group}/model/mean", 1).astype(np.float64)
    basis = _dataset(path, h5, f"{group}/model/pcaBasis", 2).astype(np.float64)
    variance = _dataset(path, h5, f"{group}/model/pcaVariance", 1).astype(np.float64)
    dim = mean.size if dim is None else dim
    if mean.size != dim or basis.shape != (dim, variance.size):
        raise FileFormatError(path, f"{group}: expected mean ({dim},), pcaBasis ({dim}, K) and "
                                    f"pcaVariance (K,), found {mean.shape}, {basis.shape}, "
                                    f"{variance.shape}")
    if np.any(variance < 0) or not np.all(np.isfinite(variance)):
        raise FileFormatError(path, f"{group}: expected finite non-negative variances, found "
                                    f"min {variance.min()}")
    return mean, basis * np.sqrt(variance)


def load_bfm(path: str | PathLike) -> LinearFaceModel:
    """Load a Basel Face Model 2017 ``.h5`` as a linear model in millimetres.

    Raises
    ------
    FileFormatError
        When h5py is missing, the file is not HDF5, or datasets are missing or inconsistent.
    """
    path = Path(path)
    h5py = _import_h5py(path)
    try:
        handle = h5py.File(path, "r")
    except FileNotFoundError:
        raise FileFormatError(path, "no such file") from None
    except OSError as exc:
        raise FileFormatError(path, f"expected an HDF5 file, found unreadable data ({exc})") \
            from None
    with handle as h5:
        mean, identity = _pca(path, h5, "shape", None)
        if mean.size % 3:
            raise FileFormatError(path, f"expected a shape mean of 3N values, found {mean.size}")
        n = mean.size // 3
        cells = _dataset(path, h5, "shape/representer/cells", 2)
        if "shape/representer/points" in h5:
            points = np.asarray(h5["shape/representer/points"][()])
            if points.size != 3 * n:
                raise FileFormatError(path, f"expected {n} representer points like the mean, "
                                            f"found shape {points.shape}")
        if "expression" in h5:
            ex_mean, expression = _pca(path, h5, "expression", mean.size)
            mean = mean + ex_mean
        else:
            expression = np.zeros((mean.size, 0))
    # BFM stores (3, F); accept (F, 3) too, which some converters write.
    faces = cells.T if cells.shape[0] == 3 else cells
    if not np.issubdtype(faces.dtype, np.integer):
        faces_int = faces.astype(np.int64)
        if not np.array_equal(faces_int, faces):
            raise FileFormatError(path, "expected integer triangle indices in cells, found "
                                        "fractional values")
        faces = faces_int
    n_id, n_ex = identity.shape[1], expression.shape[1]
    with blamed_on(path):
        return LinearFaceModel(
            mean.reshape(n, 3), faces.astype(np.int64), identity.reshape(n, 3, n_id),
            expression.reshape(n, 3, n_ex),
            identity_names=[f"shape{i:03d}" for i in range(n_id)],
            expression_names=[f"expression{i:03d}" for i in range(n_ex)],
            identity_prior=CoefficientPrior.gaussian(np.ones(n_id)),
            expression_prior=CoefficientPrior.gaussian(np.ones(n_ex)),
            metadata={
                "name": f"Basel Face Model 2017 ({n} vertices)",
                "source": f"BFM 2017 file {path.name}",
                "license": "see the BFM licence (faces.dmi.unibas.ch)",
                "source_units": "mm",
            },
        )
