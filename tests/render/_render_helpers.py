"""Small meshes and colour helpers shared by the renderer tests."""

from __future__ import annotations

import numpy as np
import trimesh

GREY = (0.8, 0.8, 0.8)
# Light along the viewing direction: a front-facing surface gets intensity exactly 1, so
# rendered colours can be compared with the input colours (up to uint8 rounding).
HEADLIGHT = (0.0, 0.0, 1.0)


def rgb8(color) -> np.ndarray:
    return np.rint(np.asarray(color[:3]) * 255).astype(int)


def square(x0: float, x1: float, y0: float, y1: float, z: float = 0.0):
    """Two triangles facing +Z."""
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=float)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def grid(n: int, wave: float = 0.0):
    """(n x n) vertex grid over [-1, 1]^2 facing +Z, optionally with a sine relief."""
    u = np.linspace(-1.0, 1.0, n)
    x, y = np.meshgrid(u, u)
    z = wave * np.sin(3 * x) * np.cos(2 * y)
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def unit_sphere(subdivisions: int = 4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(m.vertices), np.asarray(m.faces)
