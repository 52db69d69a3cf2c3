"""Argument checks shared by the renderer and the picture helpers (one error line each)."""

from __future__ import annotations

import numpy as np

from facefit.errors import InvalidInputError

_MAX_SIZE = 16384


def _colormap(name: str):
    import matplotlib

    try:
        return matplotlib.colormaps[name]
    except (KeyError, TypeError):
        raise InvalidInputError(f"unknown matplotlib colormap {name!r}") from None


def _points(array, name: str, *, allow_empty: bool) -> np.ndarray:
    try:
        out = np.asarray(array, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a numeric (N, 3) array") from None
    if out.ndim != 2 or out.shape[1] != 3:
        raise InvalidInputError(f"{name} must have shape (N, 3), got {out.shape}")
    if not allow_empty and len(out) == 0:
        raise InvalidInputError(f"{name} is empty")
    if not np.isfinite(out).all():
        raise InvalidInputError(f"{name} contains NaN or infinite coordinates")
    return out


def _faces(faces, n_vertices: int) -> np.ndarray:
    out = np.asarray(faces)
    if out.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if out.ndim != 2 or out.shape[1] != 3 or not np.issubdtype(out.dtype, np.integer):
        raise InvalidInputError(f"faces must be an (F, 3) integer array, got {out.shape} "
                                f"{out.dtype}")
    out = out.astype(np.int64, copy=False)
    if out.min() < 0 or out.max() >= n_vertices:
        raise InvalidInputError(f"face indices must be in [0, {n_vertices}), got "
                                f"[{out.min()}, {out.max()}]")
    return out


def _vector3(value, name: str) -> np.ndarray:
    out = np.asarray(value, dtype=np.float64)
    if out.shape != (3,) or not np.isfinite(out).all():
        raise InvalidInputError(f"{name} must be 3 finite numbers, got {value!r}")
    return out


def _color(value, name: str) -> np.ndarray:
    out = _vector3(value, name)
    if (out < 0).any() or (out > 1).any():
        raise InvalidInputError(f"{name} must be an RGB triple in [0, 1], got {value!r}")
    return out


def _image_size(width, height) -> tuple[int, int]:
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, int | np.integer) or not 1 <= v <= _MAX_SIZE:
            raise InvalidInputError(f"{name} must be an integer in [1, {_MAX_SIZE}], got {v!r}")
    return int(width), int(height)


def _image(image) -> np.ndarray:
    out = np.asarray(image)
    if out.dtype != np.uint8 or out.ndim != 3 or out.shape[2] not in (3, 4) or 0 in out.shape:
        raise InvalidInputError(f"expected an (H, W, 3) or (H, W, 4) uint8 image, got "
                                f"{out.shape} {out.dtype}")
    return np.ascontiguousarray(out)
