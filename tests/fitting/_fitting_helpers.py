"""Small synthetic face-like models and scans for the fitting tests.

The "face" is the front cap (looking +Z) of an ellipsoid (70 × 90 × 60 mm half-axes) with a
nose, eye sockets and a chin, so it has no rotational symmetry and an automatic alignment has a
unique answer. Identity modes are smooth normal displacements (≈3 mm per unit coefficient),
expression modes are localised bumps (≈6 mm at weight 1), and the "person detail" is a field
of narrower bumps (≈1.5 mm) that no combination of modes reproduces.
"""

from __future__ import annotations

import numpy as np
import trimesh

from facefit.geometry.scan import vertex_normals
from facefit.geometry.subdivision import midpoint_subdivision
from facefit.geometry.transforms import Similarity
from facefit.models import LinearFaceModel

AXES_MM = np.array([70.0, 90.0, 60.0])


def _blobs(unit: np.ndarray, centres: np.ndarray, width: float) -> np.ndarray:
    """(N, B) Gaussian bumps on the unit sphere around unit ``centres`` (B, 3)."""
    d2 = np.sum((unit[:, None, :] - centres[None]) ** 2, axis=2)
    return np.exp(-d2 / (2 * width**2))


def _unit(directions) -> np.ndarray:
    d = np.asarray(directions, dtype=float)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def face_cap(subdivisions: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (mm), faces and unit-sphere directions of the synthetic face surface."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    unit = np.asarray(sphere.vertices)
    faces = np.asarray(sphere.faces)
    keep = unit[:, 2] > 0.0
    faces = faces[keep[faces].all(1)]
    used = np.unique(faces)
    remap = np.full(len(unit), -1)
    remap[used] = np.arange(len(used))
    unit, faces = unit[used], remap[faces]
    # Nose, eye sockets, chin: features that pin down every rotation, as a real face does.
    features = _blobs(unit, _unit([[0.0, 0.0, 1.0], [0.35, 0.3, 1.0], [-0.35, 0.3, 1.0],
                                   [0.0, -0.65, 1.0]]), 0.1) @ np.array([22.0, -8.0, -8.0, 6.0])
    vertices = unit * AXES_MM + np.c_[np.zeros((len(unit), 2)), features]
    return vertices, faces.astype(np.int64), unit


def face_model(subdivisions: int = 4, n_identity: int = 6, seed: int = 0) -> LinearFaceModel:
    """The synthetic linear model with regions ``face``/``patch`` and 68 ``ibug68`` landmarks."""
    rng = np.random.default_rng(seed)
    mean, faces, unit = face_cap(subdivisions)
    normals = vertex_normals(mean, faces)
    freq = rng.normal(size=(n_identity, 3))
    freq *= rng.uniform(1.2, 2.2, size=(n_identity, 1)) / np.linalg.norm(freq, axis=1,
                                                                             keepdims=True)
    phase = rng.uniform(0, 2 * np.pi, n_identity)
    identity = 3.0 * normals[:, :, None] * np.cos(unit @ freq.T + phase)[:, None, :]
    expression_centres = _unit([[0, -0.45, 1], [0, 0.5, 1], [0.45, -0.2, 1], [-0.45, -0.2, 1]])
    expression = 6.0 * normals[:, :, None] * _blobs(unit, expression_centres, 0.18)[:, None, :]
    front = np.flatnonzero(unit[:, 2] > 0.6)
    landmarks = np.sort(rng.choice(front, size=68, replace=False))
    patch = np.flatnonzero(np.linalg.norm(unit - _unit([[0.5, 0.35, 1.0]]), axis=1) < 0.18)
    return LinearFaceModel(
        mean, faces, identity, expression,
        expression_names=["jawOpen", "browsUp", "smile_L", "smile_R"],
        landmarks={"ibug68": landmarks},
        regions={"face": np.flatnonzero(unit[:, 2] > 0.25), "patch": patch},
        metadata={"name": "synthetic-face"},
    )


def bilinear_samples(base: LinearFaceModel, rng: np.random.Generator) -> np.ndarray:
    """``(N, 3, 6, 5)`` meshes of a truly bilinear data tensor (6 identities × 5 expressions,
    the first expression neutral) mixed from ``base``'s bases; an additive tensor would make
    the Tucker model degenerate."""
    mix = rng.normal(size=(base.n_identity + base.n_expression, 4, 3))
    basis = np.concatenate([base.identity_basis, base.expression_basis], axis=2)
    core = np.einsum("vck,kie->vcie", basis, mix) / 2
    thetas = rng.normal(size=(6, 4))
    psis = np.vstack([[1.0, 0.0, 0.0], rng.normal(size=(4, 3))])
    return base.mean[:, :, None, None] + np.einsum("vcie,ai,be->vcab", core, thetas, psis)


def person_detail(model: LinearFaceModel, amplitude: float = 1.5) -> np.ndarray:
    """(N, 3) smooth offsets (mm) along the normals that the model's modes cannot reach."""
    # Directions from the centre: smooth on the surface (the nose only bends them a little).
    unit = _unit(model.mean / AXES_MM)
    centres = _unit([[0.25, 0.1, 1], [-0.3, 0.3, 1], [0.1, -0.3, 1], [-0.2, -0.5, 1],
                     [0.35, -0.4, 1]])
    signs = np.array([1.0, -1.0, 1.0, -0.7, 0.8])
    field = _blobs(unit, centres, 0.09) @ signs
    return amplitude * vertex_normals(model.mean, model.faces) * field[:, None]


def subdivide(vertices: np.ndarray, faces: np.ndarray, levels: int = 1):
    """Midpoint subdivision of a mesh (same surface, more vertices)."""
    for _ in range(levels):
        operator, faces = midpoint_subdivision(faces, len(vertices))
        vertices = operator @ vertices
    return vertices, faces


POSES = [
    Similarity.from_rotvec(1.0, [0.05, 0.35, -0.1], [120.0, -40.0, 300.0]),
    Similarity.from_rotvec(1.0, [-0.2, -0.3, 0.15], [-200.0, 60.0, -150.0]),
    Similarity.from_rotvec(1.0, [0.1, 0.0, 0.25], [30.0, 250.0, 80.0]),
]
EXPRESSIONS = np.array([[0.0, 0.0, 0.0, 0.0], [0.7, 0.0, 0.3, 0.0], [0.0, 0.8, 0.0, 0.5]])


def rotation_angle_deg(a: Similarity, b: Similarity) -> float:
    """Angle (degrees) of the rotation between two similarities."""
    cos = (np.trace(a.rotation.T @ b.rotation) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
