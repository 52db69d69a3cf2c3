"""The one check of point arrays ``(N, 3)`` and triangle arrays ``(F, 3)`` that the geometry
modules take as arguments (a scan file's own arrays are checked by
:mod:`facefit.geometry.scan`, whose errors name the file)."""

from __future__ import annotations

import numpy as np

from facefit.errors import InvalidInputError

__all__ = ["as_faces", "as_points"]


def as_points(points, name: str, *, rows: str = "N", min_rows: int = 0, finite: bool = False,
              contiguous: bool = False) -> np.ndarray:
    """``points`` as a float64 ``(N, 3)`` array, or an :class:`InvalidInputError`.

    Parameters
    ----------
    points : array_like, (N, 3)
        The points.
    name : str
        The argument's name, for the message.
    rows : str
        What the message calls the row count (``"P"``, ``"V"``, ...).
    min_rows : int
        Fewest rows accepted.
    finite : bool
        Refuse NaN and inf.
    contiguous : bool
        Return a C-contiguous array (for libigl and KD-trees).

    Returns
    -------
    (N, 3) float64
        ``points`` itself when it already is one (and contiguous if asked).
    """
    arr = (np.ascontiguousarray if contiguous else np.asarray)(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or len(arr) < min_rows:
        least = ("" if min_rows == 0 else f" with {rows} > 0" if min_rows == 1
                 else f" with {rows} >= {min_rows}")
        raise InvalidInputError(f"{name} must be ({rows}, 3){least}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} contain NaN or inf")
    return arr


def as_faces(faces, n_vertices: int, *, name: str = "faces") -> np.ndarray:
    """``faces`` as a C-contiguous int64 ``(F, 3)`` array of indices into ``n_vertices``
    vertices, or an :class:`InvalidInputError`.

    Parameters
    ----------
    faces : array_like, (F, 3) int
        Triangles.
    n_vertices : int
        Number of vertices the indices refer to.
    name : str
        The argument's name, for the message.

    Returns
    -------
    (F, 3) int64
    """
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise InvalidInputError(f"{name} must be (F, 3), got {f.shape}")
    if len(f) and (f.min() < 0 or f.max() >= n_vertices):
        raise InvalidInputError(f"face indices out of range (expected 0..{n_vertices - 1})")
    return f
