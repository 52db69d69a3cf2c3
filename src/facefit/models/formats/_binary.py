"""Bounds-checked reading of little-endian binary model files.

Every read says what it expected and what it found, so a truncated or corrupted file gives
a :class:`~facefit.errors.FileFormatError` naming the file, the field and the byte offset
instead of an ``IndexError`` or a huge allocation deep inside numpy.
"""

from __future__ import annotations

from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError


def read_bytes(path: str | PathLike) -> bytes:
    """The whole file; a missing or unreadable file becomes a :class:`FileFormatError`."""
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FileFormatError(path, "no such file") from None
    except OSError as exc:
        raise FileFormatError(path, f"cannot be read ({exc.strerror or exc})") from None


class BinaryReader:
    """Sequential reader over ``data`` with checked reads.

    Parameters
    ----------
    path
        The file the bytes came from (for error messages).
    data
        The file's contents.
    """

    def __init__(self, path: str | PathLike, data: bytes):
        self.path = Path(path)
        self.data = data
        self.offset = 0

    @property
    def remaining(self) -> int:
        return len(self.data) - self.offset

    def fail(self, problem: str) -> FileFormatError:
        return FileFormatError(self.path, problem)

    def array(self, dtype: str, count: int, what: str) -> np.ndarray:
        """Read ``count`` items of ``dtype`` (a numpy format such as ``'<f4'``)."""
        dt = np.dtype(dtype)
        count = int(count)
        if count < 0:
            raise self.fail(f"{what}: expected a non-negative count at offset {self.offset}, "
                            f"found {count}")
        nbytes = count * dt.itemsize
        if nbytes > self.remaining:
            raise self.fail(
                f"truncated: expected {nbytes} bytes for {what} at offset {self.offset}, "
                f"found {self.remaining}"
            )
        out = np.frombuffer(self.data, dt, count, self.offset)
        self.offset += nbytes
        return out

    def scalar(self, dtype: str, what: str) -> int | float:
        return self.array(dtype, 1, what)[0].item()

    def string(self, what: str) -> str:
        """A cereal ``std::string``: ``uint64`` length, then UTF-8 bytes."""
        start = self.offset
        raw = self.array("u1", self.scalar("<u8", f"length of {what}"), what).tobytes()
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise self.fail(f"{what} at offset {start}: expected UTF-8 text, found "
                            f"{raw[:20]!r}") from None

    def expect_end(self, what: str) -> None:
        if self.remaining:
            raise self.fail(f"expected the file to end after {what} at offset {self.offset}, "
                            f"found {self.remaining} more bytes")
