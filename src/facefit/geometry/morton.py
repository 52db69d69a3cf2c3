"""Morton (Z-order) sorting of 3D points: nearby points end up near in the order.

Batched tree queries asked in this order walk the same branches one after another, which
keeps them in cache (:mod:`facefit.geometry.closest`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["morton_order"]


def morton_order(points: np.ndarray, *, bits: int = 10) -> np.ndarray:
    """``(Q,)`` permutation that sorts ``points`` ``(Q, 3)`` along a Morton (Z-order) curve
    over their bounding box, ``bits`` per axis: nearby points end up near in the order."""
    lo = points.min(axis=0)
    extent = np.maximum(points.max(axis=0) - lo, 1e-12)
    cells = ((points - lo) / extent * (2**bits - 1)).astype(np.uint64)
    code = np.zeros(len(points), dtype=np.uint64)
    for axis in range(3):
        spread = _spread_bits(cells[:, axis])
        code |= spread << np.uint64(axis)
    return np.argsort(code, kind="stable")


def _spread_bits(x: np.ndarray) -> np.ndarray:
    """Insert two zero bits between the low 10 bits of each ``x`` (uint64)."""
    x = x & np.uint64(0x3FF)
    x = (x | (x << np.uint64(16))) & np.uint64(0x030000FF)
    x = (x | (x << np.uint64(8))) & np.uint64(0x0300F00F)
    x = (x | (x << np.uint64(4))) & np.uint64(0x030C30C3)
    return (x | (x << np.uint64(2))) & np.uint64(0x09249249)
