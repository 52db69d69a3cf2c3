"""Reading model files so that every problem is a :class:`FileFormatError` naming the file."""

from __future__ import annotations

import contextlib
import math
import zipfile
import zlib
from collections.abc import Iterator
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError

#: Largest total uncompressed size of an ``.npz`` model (bytes). Face models are far
#: smaller (ICT-FaceKit in float64: ~100 MB); a zip bomb claiming more is refused before
#: anything is decompressed.
MAX_NPZ_BYTES = 4 * 2**30


def _check_members(path: Path, archive: zipfile.ZipFile) -> None:
    """Refuse an archive whose members claim more data than :data:`MAX_NPZ_BYTES`, or whose
    ``.npy`` headers claim more array bytes than the member holds (checked from the
    headers alone, so neither allocates)."""
    members = archive.infolist()
    total = sum(info.file_size for info in members)
    if total > MAX_NPZ_BYTES:
        raise FileFormatError(path, f"archive claims {total / 2**30:.1f} GiB of uncompressed "
                                    f"data, more than the {MAX_NPZ_BYTES / 2**30:.0f} GiB a "
                                    "face model can need (a damaged file or a zip bomb)")
    for info in members:
        if not info.filename.endswith(".npy"):
            continue
        with archive.open(info) as member:
            try:
                version = np.lib.format.read_magic(member)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                shape, _, dtype = read_header(member)
            except (ValueError, EOFError, OSError) as exc:
                raise FileFormatError(path, f"member {info.filename!r}: not a readable .npy "
                                            f"array ({exc})") from None
        if dtype.hasobject:
            raise FileFormatError(path, f"member {info.filename!r} holds Python objects, "
                                        "which facefit does not unpickle")
        if math.prod(shape) * dtype.itemsize > info.file_size:
            raise FileFormatError(path, f"member {info.filename!r} claims shape {shape} of "
                                        f"{dtype}, more than its {info.file_size} bytes hold")


def read_npz(path: str | PathLike) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` archive, loaded without pickle.

    Raises
    ------
    FileFormatError
        When the file is missing, not a zip archive, truncated or corrupted, claims more
        data than :data:`MAX_NPZ_BYTES` or than its members hold, or holds pickled objects.
    """
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            _check_members(path, archive)
        with np.load(path, allow_pickle=False) as archive:
            return {key: archive[key] for key in archive.files}
    except FileNotFoundError:
        raise FileFormatError(path, "no such file") from None
    except IsADirectoryError:
        raise FileFormatError(path, "expected an .npz file, found a folder") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error,
            NotImplementedError, MemoryError) as exc:
        raise FileFormatError(path, f"not a readable .npz archive of plain arrays "
                                    f"({type(exc).__name__}: {exc})") from None


@contextlib.contextmanager
def blamed_on(path: str | PathLike) -> Iterator[None]:
    """Report a model constructor's validation error (inconsistent shapes, ids out of range,
    an ``InvalidInputError``) as a problem of the file it was read from."""
    try:
        yield
    except FileFormatError:
        raise
    except (ValueError, TypeError) as exc:  # InvalidInputError is a ValueError
        raise FileFormatError(path, str(exc)) from None
