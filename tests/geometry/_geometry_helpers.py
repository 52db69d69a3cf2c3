"""Test surfaces shared by the geometry tests."""

from __future__ import annotations

import numpy as np
import trimesh


def bumpy_half_head(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An asymmetric, head-sized open surface (front of a bumpy ellipsoid), in mm."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    v = sphere.vertices * [75.0, 100.0, 90.0]
    d = sphere.vertices
    rng = np.random.default_rng(seed)
    bumps = np.zeros(len(v))
    for _ in range(6):  # a few smooth lobes: a "nose", "brows", "cheeks"
        c = rng.normal(size=3)
        c[2] = abs(c[2]) + 0.5
        c /= np.linalg.norm(c)
        bumps += rng.uniform(15, 30) * np.exp(-np.sum((d - c) ** 2, 1) / 0.08)
    v = v + d * bumps[:, None]
    keep = sphere.triangles_center[:, 2] > -0.2
    used = np.unique(sphere.faces[keep])
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return v[used], remap[sphere.faces[keep]]


def sampled_cap(n: int = 3000, seed: int = 6) -> np.ndarray:
    """Points on a bumpy spherical cap (mm): a face-like open surface with a rim."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(n, 3))
    direction[:, 2] = np.abs(direction[:, 2]) + 0.8
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = 90.0 + 3.0 * np.sin(4 * direction[:, 0]) * np.cos(3 * direction[:, 1])
    return direction * radius[:, None]
