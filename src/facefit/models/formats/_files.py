"""Reading model files so that every problem is a :class:`FileFormatError` naming the file."""

from __future__ import annotations

import contextlib
import zipfile
from collections.abc import Iterator
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError


def read_npz(path: str | PathLike) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` archive, loaded without pickle.

    Raises
    ------
    FileFormatError
        When the file is missing, not a zip archive, truncated, or holds pickled objects.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as archive:
            return {key: archive[key] for key in archive.files}
    except FileNotFoundError:
        raise FileFormatError(path, "no such file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise FileFormatError(path, f"not a readable .npz archive of plain arrays "
                                    f"({exc})") from None


@contextlib.contextmanager
def blamed_on(path: str | PathLike) -> Iterator[None]:
    """Report a model constructor's validation error (inconsistent shapes, ids out of range,
    an ``InvalidInputError``) as a problem of the file it was read from."""
    try:
        yield
    except ValueError as exc:  # InvalidInputError is a ValueError
        raise FileFormatError(path, str(exc)) from None
