"""The synthetic face models of the test suite, and the synthetic scans made from them.

Two shapes, each built in one place:

- :func:`face_model`: the front cap (looking +Z) of an ellipsoid (70 × 90 × 60 mm
  half-axes) with a nose, eye sockets and a chin, so it has no rotational symmetry and an
  automatic alignment has a unique answer. Identity modes are smooth normal displacements
  (≈3 mm per unit coefficient), expression modes localised bumps (≈6 mm at weight 1). The
  fitting, tracking and ``facefit track`` tests use it; :func:`person_detail` is a field of
  narrower bumps (≈1.5 mm) that no combination of its modes reproduces, :func:`subdivide`
  makes a scan's finer mesh of the same surface, and :func:`bilinear_samples` a truly
  bilinear data tensor for a multilinear (HOSVD) model.
- :func:`sphere_model`: a 90 mm sphere "head" with random identity modes and one smooth
  bump per expression, cheap for any number of expressions (the animation and
  fault-injection tests, whose models need a rig's names rather than a face to align).

:func:`clutter` and :func:`stray_points` add what a scanner also sees: a table and a box
beside the head, points scattered around it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh

from facefit.animation.names import ICT_NAMES
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.subdivision import midpoint_subdivision
from facefit.models import LinearFaceModel

AXES_MM = np.array([70.0, 90.0, 60.0])
#: Expression names of :func:`face_model`, one per bump centre of :data:`_EXPRESSION_CENTRES`.
FACE_EXPRESSIONS = ("jawOpen", "browsUp", "smile_L", "smile_R")
_EXPRESSION_CENTRES = [[0, -0.45, 1], [0, 0.5, 1], [0.45, -0.2, 1], [-0.45, -0.2, 1]]


def _blobs(unit: np.ndarray, centres: np.ndarray, width: float) -> np.ndarray:
    """(N, B) Gaussian bumps on the unit sphere around unit ``centres`` (B, 3)."""
    d2 = np.sum((unit[:, None, :] - centres[None]) ** 2, axis=2)
    return np.exp(-d2 / (2 * width**2))


def _unit(directions) -> np.ndarray:
    d = np.asarray(directions, dtype=float)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def bumps(unit: np.ndarray, centres, width: float) -> np.ndarray:
    """``(N, B)`` Gaussian bumps of ``width`` on the unit sphere: ``unit`` ``(N, 3)`` unit
    directions, around the directions of ``centres`` ``(B, 3)`` (normalised here)."""
    return _blobs(unit, _unit(centres), width)


def face_cap(subdivisions: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices ``(N, 3)`` (mm), faces ``(F, 3)`` and unit-sphere directions ``(N, 3)`` of
    the synthetic face surface (an icosphere's front half, ``subdivisions`` as trimesh's)."""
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


def face_model(subdivisions: int = 4, n_identity: int = 6, seed: int = 0, *,
               expression_names: Sequence[str] = FACE_EXPRESSIONS,
               name: str = "synthetic-face") -> LinearFaceModel:
    """The synthetic linear face model (see the module docstring).

    Parameters
    ----------
    subdivisions : int
        Of the icosphere: 3 gives 305 vertices, 4 gives 1,249.
    n_identity : int
        Identity modes, smooth cosine waves of random direction, frequency and phase.
    seed : int
        Of the identity modes and the landmark vertices.
    expression_names : sequence of str
        1 to 4 names, one per bump (jaw, brows, left and right smile, in that order).
    name : str
        ``metadata["name"]``.

    Returns
    -------
    LinearFaceModel
        Regions ``face`` (the front, ``z > 0.25`` on the unit sphere) and ``patch`` (a small
        disc right of the nose), 68 ``ibug68`` landmarks on distinct frontal vertices.
    """
    if not 1 <= len(expression_names) <= len(_EXPRESSION_CENTRES):
        raise ValueError(f"1 to {len(_EXPRESSION_CENTRES)} expression names, "
                         f"got {len(expression_names)}")
    rng = np.random.default_rng(seed)
    mean, faces, unit = face_cap(subdivisions)
    normals = vertex_normals(mean, faces)
    freq = rng.normal(size=(n_identity, 3))
    freq *= rng.uniform(1.2, 2.2, size=(n_identity, 1)) / np.linalg.norm(freq, axis=1,
                                                                             keepdims=True)
    phase = rng.uniform(0, 2 * np.pi, n_identity)
    identity = 3.0 * normals[:, :, None] * np.cos(unit @ freq.T + phase)[:, None, :]
    centres = _unit(_EXPRESSION_CENTRES[:len(expression_names)])
    expression = 6.0 * normals[:, :, None] * _blobs(unit, centres, 0.18)[:, None, :]
    front = np.flatnonzero(unit[:, 2] > 0.6)
    landmarks = np.sort(rng.choice(front, size=68, replace=False))
    patch = np.flatnonzero(np.linalg.norm(unit - _unit([[0.5, 0.35, 1.0]]), axis=1) < 0.18)
    return LinearFaceModel(
        mean, faces, identity, expression,
        expression_names=list(expression_names),
        landmarks={"ibug68": landmarks},
        regions={"face": np.flatnonzero(unit[:, 2] > 0.25), "patch": patch},
        metadata={"name": name},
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
    """Midpoint subdivision of a mesh (same surface, more vertices): a scan's finer mesh."""
    for _ in range(levels):
        operator, faces = midpoint_subdivision(faces, len(vertices))
        vertices = operator @ vertices
    return vertices, faces


def sphere_model(names: Sequence[str] = ICT_NAMES, *, seed: int = 0,
                 identity_scale: float = 1.0, subdivisions: int = 2, name: str | None = None,
                 **model_options) -> LinearFaceModel:
    """A 90 mm sphere 'head' (162 vertices at ``subdivisions=2``) with 3 random identity
    modes (σ 2 mm) and one smooth bump per expression.

    Each expression moves the vertices near its own centre by up to 4 mm along its own
    direction, so every target is distinct and nonzero. The identity is
    ``identity_scale * (1, -0.5, 0.25)``: nonzero by default, so that ``instance()``
    differs from the mean (a 'personalised' model); 0 gives a generic one.
    ``metadata["name"]`` is ``name`` (default ``sphere<seed>``); ``model_options``
    (landmarks, metadata, ...) go to :class:`LinearFaceModel` and take precedence.
    """
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=90.0)
    v = np.asarray(sphere.vertices)
    n = len(v)
    centres = v[rng.choice(n, size=len(names), replace=False)]
    dist = np.linalg.norm(v[:, None, :] - centres[None], axis=2)  # (N, n_ex)
    falloff = np.exp(-((dist / 30.0) ** 2))
    directions = rng.normal(size=(len(names), 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    expression_basis = 4.0 * falloff[:, None, :] * directions.T[None]
    identity_basis = rng.normal(scale=2.0, size=(n, 3, 3))
    options = dict(expression_names=list(names),
                   identity=(None if identity_scale == 0
                             else identity_scale * np.array([1.0, -0.5, 0.25])),
                   metadata={"name": f"sphere{seed}" if name is None else name})
    options.update(model_options)
    return LinearFaceModel(v, sphere.faces, identity_basis, expression_basis, **options)


def clutter(points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A 250 mm floor grid 40 mm below ``points`` ``(P, 3)`` (scan frame, +Y up, mm) and a
    60 × 120 × 60 mm box beside them: ``(vertices (V, 3), faces (F, 3))``, separate pieces
    to append to a scan."""
    g = np.linspace(-125.0, 125.0, 40)
    x, z = np.meshgrid(g, g)
    centre = points.mean(axis=0)
    floor = np.c_[x.ravel() + centre[0], np.full(x.size, points[:, 1].min() - 40.0),
                  z.ravel() + centre[2]]
    ids = np.arange(x.size).reshape(x.shape)
    a, b = ids[:-1, :-1].ravel(), ids[1:, :-1].ravel()
    c, d = ids[:-1, 1:].ravel(), ids[1:, 1:].ravel()
    box = trimesh.creation.box(extents=[60.0, 120.0, 60.0])
    box_vertices = np.asarray(box.vertices) + centre + [150.0, 0.0, -30.0] \
        + rng.uniform(-5.0, 5.0, 3)
    return (np.r_[floor, box_vertices],
            np.r_[np.c_[a, b, c], np.c_[b, d, c], np.asarray(box.faces) + len(floor)])


def stray_points(points: np.ndarray, rng: np.random.Generator, fraction: float = 0.05
                 ) -> np.ndarray:
    """``fraction`` × P points ``(S, 3)`` drawn uniformly in the bounding box of ``points``
    ``(P, 3)`` grown by 30 % on each side (a cloud's outliers)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    return rng.uniform(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo),
                       (int(fraction * len(points)), 3))
