"""Loaders for third-party face model formats, chosen by file content.

========================  ==========================  ========================================
format                    recognised by               loader (options)
========================  ==========================  ========================================
ICT-FaceKit OBJ folder    a folder                    :func:`ict.load_ict` (``expression_names``)
ICT light ``.npz``        its array names             :func:`ict.load_ict_npz`
eos / Surrey ``.bin``     uint32 version 1..4         :func:`sfm.load_sfm` (``expressions``,
                                                      ``landmarks``)
FLAME ``.pkl``/``.npz``   pickle opcode / array names :func:`flame.load_flame` (``n_shape``)
BFM 2017 ``.h5``          HDF5 signature              :func:`bfm.load_bfm`
FaceWarehouse ``.bin``    header matching the size    :func:`facewarehouse.load_facewarehouse`
                                                      (``faces``, ``scale``, ``identity``,
                                                      ``neutral_expression``)
========================  ==========================  ========================================
"""

from __future__ import annotations

import inspect
import zipfile
from collections.abc import Callable
from os import PathLike
from pathlib import Path

from facefit.errors import FileFormatError, InvalidInputError
from facefit.models.base import FaceModel
from facefit.models.formats import bfm, facewarehouse, flame, ict, sfm

__all__ = ["bfm", "call_loader", "facewarehouse", "flame", "ict", "load_by_sniffing", "sfm"]


def call_loader(loader: Callable[..., FaceModel], path: str | PathLike, options: dict) -> FaceModel:
    """Call ``loader(path, **options)``, rejecting options it does not take."""
    accepted = [p.name for p in inspect.signature(loader).parameters.values()
                if p.kind is inspect.Parameter.KEYWORD_ONLY]
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise InvalidInputError(
            f"unknown option(s) {unknown} for {loader.__name__} ({Path(path).name}); "
            f"accepted: {accepted or 'none'}"
        )
    return loader(path, **options)


def _npz_names(path: Path) -> list[str]:
    try:
        with zipfile.ZipFile(path) as archive:
            return [name.removesuffix(".npy") for name in archive.namelist()]
    except (OSError, zipfile.BadZipFile) as exc:
        raise FileFormatError(path, f"expected an .npz (zip) archive, found unreadable data "
                                    f"({exc})") from None


def load_by_sniffing(path: str | PathLike, **options) -> FaceModel:
    """Load a model file in any supported third-party format, recognised by its content.

    Parameters
    ----------
    path
        A model file (see the module table); facefit's own ``.npz`` is handled by
        :func:`facefit.models.registry.load_model` before this is reached.
    **options
        Passed to the format's loader; unknown options raise :class:`InvalidInputError`.

    Raises
    ------
    FileFormatError
        When the file is missing or matches no supported format.
    """
    path = Path(path)
    if path.is_dir():
        return call_loader(ict.load_ict, path, options)
    try:
        with open(path, "rb") as handle:
            head = handle.read(16)
    except FileNotFoundError:
        raise FileFormatError(path, "no such file") from None
    except OSError as exc:
        raise FileFormatError(path, f"cannot be read ({exc.strerror or exc})") from None
    suffix = path.suffix.lower()
    if head.startswith(b"PK"):
        names = _npz_names(path)
        if ict.is_ict_npz(names):
            return call_loader(ict.load_ict_npz, path, options)
        if flame.is_flame_npz(names):
            return call_loader(flame.load_flame, path, options)
        raise FileFormatError(path, f"expected a facefit, ICT light or FLAME .npz, found an "
                                    f"archive holding {sorted(names)[:8]}")
    if head.startswith(bfm.HDF5_MAGIC):
        return call_loader(bfm.load_bfm, path, options)
    if head[:1] == b"\x80" or suffix == ".pkl":
        # Pickle protocol 2+ starts with PROTO (0x80); older protocols have no magic.
        return call_loader(flame.load_flame, path, options)
    if facewarehouse.matches_header(head, path.stat().st_size):
        return call_loader(facewarehouse.load_facewarehouse, path, options)
    version = int.from_bytes(head[:4], "little") if len(head) >= 4 else 0
    # eos files continue with the shape mean's (rows, cols = 1); FaceWarehouse has 3N there.
    mean_cols = int.from_bytes(head[8:12], "little") if len(head) >= 12 else 1
    if 1 <= version <= 4 and mean_cols == 1:
        return call_loader(sfm.load_sfm, path, options)
    if suffix == ".bin" and facewarehouse.matches_header(head):
        return call_loader(facewarehouse.load_facewarehouse, path, options)  # reports the size
    if suffix == ".bin":
        raise FileFormatError(
            path, f"expected an eos MorphableModel (uint32 version 1..4) or a FaceWarehouse "
                  f"core tensor (3 int32 dims matching the file size of "
                  f"{path.stat().st_size} bytes), found first bytes "
                  f"{head[:12].hex(' ') or 'none (empty file)'}")
    raise FileFormatError(
        path, f"unknown model format: expected a facefit/ICT/FLAME .npz, an ICT folder, an eos "
              f".bin, a FLAME .pkl, a BFM .h5 or a FaceWarehouse .bin, found extension "
              f"{suffix or 'none'!r} and first bytes {head[:8].hex(' ') or 'none (empty file)'}")
