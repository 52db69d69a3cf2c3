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
