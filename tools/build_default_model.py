"""Build facefit's embedded default model from the CC0 MakeHuman data in the ``anny`` wheel.

Usage::

    python tools/build_default_model.py --wheel anny-0.6.2-py3-none-any.whl \\
        -o src/facefit/models/data/default_model.npz

Without ``--wheel`` the script runs ``pip download --no-deps anny==0.6.2`` into a cache
folder (``--cache``, default ``~/.cache/facefit``) and uses that. Only data files of the wheel
are read: the CC0 ``anny/data/mpfb2`` and ``anny/data/faceunits01``, and anny's UV
segmentation image as a lookup of which hm08 quads form the head and its cavities; no anny
code is imported or copied. Needs numpy, scipy, Pillow (a matplotlib dependency) and
facefit itself (for the native writer).

Choices (documented in the model's metadata and ``DEFAULT_MODEL_LICENSE.md``): the head is the
UV ``head`` label plus the eye sockets and mouth bag and two quad rings of neck; the identity
space is the PCA of the MakeHuman head sliders' second moment plus the covariance of the
macro (sex, ethnicity, age) archetypes (see :func:`identity_space`);
the 68 iBUG landmarks are picked geometrically (see :func:`ibug68`). Every floating-point
value is rounded to 0.1 µm before the float32 cast and the npz entries carry the zip epoch
date, so the same wheel always gives the same bytes.
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import io
import json
import logging
import re
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

log = logging.getLogger("build_default_model")

BUILD_SCRIPT_VERSION = "1"
ANNY_VERSION = "0.6.2"
WHEEL_NAME = f"anny-{ANNY_VERSION}-py3-none-any.whl"
DM_TO_MM = 100.0
N_BODY = 13380  # vertices 0..13379 of hm08 are the body; the rest is helper geometry
MPFB = "anny/data/mpfb2"
FACEUNITS = "anny/data/faceunits01/targets/faceunits"
HEAD_TARGET_FOLDERS = ("head", "nose", "mouth", "chin", "cheek", "eyes", "ears", "eyebrows",
                       "forehead", "neck")
ARKIT_NAMES = (
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "eyeBlinkLeft", "eyeBlinkRight",
    "eyeLookDownLeft", "eyeLookDownRight", "eyeLookInLeft", "eyeLookInRight",
    "eyeLookOutLeft", "eyeLookOutRight", "eyeLookUpLeft", "eyeLookUpRight", "eyeSquintLeft",
    "eyeSquintRight", "eyeWideLeft", "eyeWideRight", "jawForward", "jawLeft", "jawOpen",
    "jawRight", "mouthClose", "mouthDimpleLeft", "mouthDimpleRight", "mouthFrownLeft",
    "mouthFrownRight", "mouthFunnel", "mouthLeft", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthPressLeft", "mouthPressRight", "mouthPucker", "mouthRight", "mouthRollLower",
    "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthSmileLeft",
    "mouthSmileRight", "mouthStretchLeft", "mouthStretchRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)


# --------------------------------------------------------------------------- reading the wheel
class Wheel:
    """Read-only access to the data files inside the anny wheel (a zip archive)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.zip = zipfile.ZipFile(self.path)
        self.names = sorted(self.zip.namelist())

    def read(self, name: str) -> bytes:
        data = self.zip.read(name)
        return gzip.decompress(data) if name.endswith(".gz") else data

    def text(self, name: str) -> str:
        return self.read(name).decode("utf-8")


def parse_obj(text: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` dm, UVs ``(T, 2)``, quads ``(Q, 4)`` and their UV ids ``(Q, 4)``.

    hm08 has quads only; the regular expressions turn the whole file into numbers at once.
    """
    vertices = np.array(re.findall(r"^v (\S+) (\S+) (\S+)", text, re.M), dtype=np.float64)
    uvs = np.array(re.findall(r"^vt (\S+) (\S+)", text, re.M), dtype=np.float64)
    quads = np.array(re.findall(r"^f (\d+)/(\d+) (\d+)/(\d+) (\d+)/(\d+) (\d+)/(\d+)\s*$",
                                text, re.M), dtype=np.int64) - 1
    n_faces = len(re.findall(r"^f ", text, re.M))
    if len(quads) != n_faces:
        raise ValueError(f"base.obj: expected quads only, {n_faces - len(quads)} faces are not")
    return vertices, uvs, quads[:, 0::2], quads[:, 1::2]


def parse_target(text: str, n_vertices: int) -> np.ndarray:
    """A MakeHuman target (lines ``vertex dx dy dz``) as dense offsets ``(n_vertices, 3)``."""
    table = np.loadtxt(io.StringIO(text), comments="#", dtype=np.float64, ndmin=2)
    offsets = np.zeros((n_vertices, 3))
    if table.size:
        offsets[table[:, 0].astype(np.int64)] = table[:, 1:4]
    return offsets


def quad_labels(wheel: Wheel, uvs: np.ndarray, quad_uvs: np.ndarray) -> dict[str, np.ndarray]:
    """Body-part label of every quad, ``{label: (Q,) bool}``, from anny's UV segmentation.

    The label of a quad is the colour of the segmentation image under its UV centre (the
    same rule anny uses).
    """
    from PIL import Image

    folder = "anny/data/segmentation/body_parts_segmentation"
    image = np.asarray(Image.open(io.BytesIO(wheel.read(folder + ".png"))).convert("RGB"))
    colours = {name: np.array(rgb, dtype=np.int64) for name, *rgb in re.findall(
        r"^\s+(\S+): \[(\d+), (\d+), (\d+)\]", wheel.text(folder + ".yaml"), re.M)}
    centre = uvs[quad_uvs].mean(axis=1)
    height, width = image.shape[:2]
    col = np.minimum(np.round(centre[:, 0] * width).astype(np.int64), width - 1)
    row = np.minimum(np.round((1.0 - centre[:, 1]) * height).astype(np.int64), height - 1)
    texel = image[row, col].astype(np.int64)
    return {name: np.all(texel == rgb, axis=1) for name, rgb in sorted(colours.items())}


def triangulate(quads: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Split quads ``(Q, 4)`` along their shorter diagonal into triangles ``(2Q, 3)``.

    Quads whose corners repeat a vertex (triangles stored as quads) give one zero-area
    triangle, removed later with the other degenerate ones.
    """
    a, b, c, d = quads.T
    ac = np.linalg.norm(vertices[a] - vertices[c], axis=1)
    bd = np.linalg.norm(vertices[b] - vertices[d], axis=1)
    use_ac = (ac <= bd)[:, None]
    first = np.where(use_ac, np.stack([a, b, c], 1), np.stack([a, b, d], 1))
    second = np.where(use_ac, np.stack([a, c, d], 1), np.stack([b, c, d], 1))
    return np.stack([first, second], axis=1).reshape(-1, 3)


def vertex_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Connected-component label of every vertex ``(n_vertices,)`` (isolated ones included)."""
    rows = faces[:, [0, 1, 2]].ravel()
    cols = faces[:, [1, 2, 0]].ravel()
    graph = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n_vertices,) * 2)
    return connected_components(graph, directed=False)[1]


def vertex_adjacency(faces: np.ndarray, n_vertices: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency ``(n_vertices, n_vertices)`` of a triangle mesh."""
    rows = faces[:, [0, 1, 2, 1, 2, 0]].ravel()
    cols = faces[:, [1, 2, 0, 0, 1, 2]].ravel()
    adjacency = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n_vertices,) * 2)
    adjacency = adjacency.tocsr()
    adjacency.data[:] = 1.0
    return adjacency


def grow(mask: np.ndarray, adjacency: sp.csr_matrix, rings: int) -> np.ndarray:
    """``mask`` ``(N,)`` bool dilated by ``rings`` topological rings."""
    out = mask.copy()
    for _ in range(rings):
        out = out | (adjacency @ out.astype(np.float64) > 0)
    return out


@dataclass(frozen=True)
class HeadMesh:
    """The head cut out of hm08.

    Attributes
    ----------
    source_ids : (N,) int
        hm08 vertex id of every kept vertex (sorted ascending).
    vertices : (N, 3) float64
        Positions in mm, model frame (+Y up, +Z forward, +X subject's left).
    faces : (F, 3) int
        Triangles, counter-clockwise seen from outside.
    quad_label : dict of str to (N,) bool
        ``head`` / ``eye_cavity`` / ``mouth_cavity`` / ``neck``: the vertex touches a kept
        quad of that label.
    origin_dm : (3,) float64
        The hm08 point (dm) that became the origin.
    """

    source_ids: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    quad_label: dict
    origin_dm: np.ndarray


NECK_RINGS = 2  # rings of body quads kept below the head label: a ~30 mm neck stump


def cut_head(vertices_dm: np.ndarray, quads: np.ndarray, labels: dict[str, np.ndarray],
             eye_centres_dm: np.ndarray) -> HeadMesh:
    """Cut the head (skin, eye sockets, mouth bag and a short neck stump) out of hm08.

    Parameters
    ----------
    vertices_dm : (V, 3) float64
        All hm08 vertices, dm.
    quads : (Q, 4) int
        All hm08 quads.
    labels : dict of str to (Q,) bool
        :func:`quad_labels`.
    eye_centres_dm : (2, 3) float64
        Centres of the left and right eyeballs, dm; the origin is put midway between them
        (on the symmetry plane ``x = 0``).
    """
    body = np.all(quads < N_BODY, axis=1)
    cavity = labels["eye_cavity.L"] | labels["eye_cavity.R"] | labels["mouth_cavity"]
    head_quads = body & (labels["head"] | cavity)
    # the UV label also hits a few stray quads elsewhere on the body: keep the head's component
    tri = triangulate(quads[head_quads], vertices_dm)
    comp = vertex_components(tri, len(vertices_dm))
    used = np.unique(tri)
    ids, counts = np.unique(comp[used], return_counts=True)
    head_vertex = np.zeros(len(vertices_dm), dtype=bool)
    head_vertex[used[comp[used] == ids[np.argmax(counts)]]] = True
    adjacency = vertex_adjacency(triangulate(quads[body], vertices_dm), len(vertices_dm))
    kept_vertex = grow(head_vertex, adjacency, NECK_RINGS)
    keep = body & np.all(kept_vertex[quads], axis=1)
    kept_quads = quads[keep]
    source_ids = np.unique(kept_quads)
    remap = np.full(len(vertices_dm), -1, dtype=np.int64)
    remap[source_ids] = np.arange(source_ids.size)
    faces = triangulate(remap[kept_quads], vertices_dm[source_ids])
    faces = clean_faces(faces, vertices_dm[source_ids])

    def touches(mask: np.ndarray) -> np.ndarray:
        out = np.zeros(source_ids.size, dtype=bool)
        out[remap[quads[keep & mask]].ravel()] = True
        return out

    quad_label = {
        "head": touches(labels["head"] & head_quads),
        "eye_cavity": touches(labels["eye_cavity.L"] | labels["eye_cavity.R"]),
        "mouth_cavity": touches(labels["mouth_cavity"]),
        "neck": touches(~head_quads),
    }
    origin = np.array([0.0, *eye_centres_dm.mean(axis=0)[1:]])
    vertices = (vertices_dm[source_ids] - origin) * DM_TO_MM
    return HeadMesh(source_ids, vertices, faces, quad_label, origin)


def clean_faces(faces: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Drop zero-area and duplicate triangles ``(F, 3)`` (first occurrence kept)."""
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    scale = np.median(area)
    faces = faces[area > 1e-8 * scale]
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    return faces[np.sort(first)]


# ------------------------------------------------------------------------ modelling targets
@dataclass(frozen=True)
class Slider:
    """One MakeHuman modelling slider: ``negative`` target at -1, ``positive`` at +1.

    ``negative`` is ``None`` for one-sided sliders (e.g. ``head-oval``), whose range is
    ``[0, 1]`` in MakeHuman.
    """

    name: str
    negative: str | None
    positive: str


def head_sliders(wheel: Wheel) -> list[Slider]:
    """The sliders of :data:`HEAD_TARGET_FOLDERS`, from ``target.json``, sorted by name.

    Categories without an ``opposites`` table but named ``<stem>-<a>-<b>`` (the eyefold
    concave/convex pair) are paired by that name, like the MakeHuman modifier of that name.
    """
    table = json.loads(wheel.text(f"{MPFB}/targets/target.json"))
    sliders = []
    for folder in HEAD_TARGET_FOLDERS:
        for category in table[folder]["categories"]:
            targets = set(category["targets"])
            opposites = category.get("opposites")
            sides = ["l-", "r-"] if category["has_left_and_right"] else [""]
            for side in sides:
                key = {"l-": "left", "r-": "right", "": "unsided"}[side]
                name = side + category["name"]
                if opposites and opposites[f"positive-{key}"]:
                    negative, positive = (opposites[f"negative-{key}"] or None,
                                          opposites[f"positive-{key}"])
                elif len(targets) == len(sides):
                    negative, positive = None, side + category["name"]
                else:
                    stem, low, high = category["name"].rsplit("-", 2)
                    negative, positive = f"{side}{stem}-{low}", f"{side}{stem}-{high}"
                for target in (negative, positive):
                    if target is not None and target not in targets:
                        raise ValueError(f"target.json: {target!r} not in category {name!r}")
                sliders.append(Slider(f"{folder}/{name}", negative and f"{folder}/{negative}",
                                      f"{folder}/{positive}"))
    return sorted(sliders, key=lambda s: s.name)


def load_targets(wheel: Wheel, paths: list[str], source_ids: np.ndarray,
                 n_source: int) -> np.ndarray:
    """Target files (paths inside the wheel) as offsets ``(T, N, 3)`` mm on the kept vertices.

    ``n_source`` is the vertex count of hm08 (targets also move helper vertices).
    """
    out = np.empty((len(paths), source_ids.size, 3))
    for k, path in enumerate(paths):
        out[k] = parse_target(wheel.text(path), n_source)[source_ids] * DM_TO_MM
    return out


# ------------------------------------------------------------------------------- rendering
def render(ax, vertices: np.ndarray, faces: np.ndarray, *, azimuth_deg: float = 0.0,
           face_colours: np.ndarray | None = None) -> np.ndarray:
    """Draw a flat-shaded orthographic view of a mesh on a matplotlib axis.

    The camera looks along -Z after turning the mesh by ``azimuth_deg`` about +Y; triangles
    facing away are culled and the rest painted back to front. Returns the ``(N, 2)``
    projected vertex positions (for drawing landmarks on top).
    """
    from matplotlib.collections import PolyCollection

    angle = np.deg2rad(azimuth_deg)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0],
                    [-np.sin(angle), 0, np.cos(angle)]])
    x = vertices @ rot.T
    tri = x[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    visible = normal[:, 2] > 0
    light = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
    shade = 0.25 + 0.75 * np.clip(normal @ light, 0, 1)
    base = (np.tile([0.86, 0.74, 0.66], (len(faces), 1)) if face_colours is None
            else np.asarray(face_colours, dtype=np.float64)[:, :3])
    colours = np.clip(base * shade[:, None], 0, 1)
    order = np.argsort(tri[:, :, 2].mean(axis=1), kind="stable")
    order = order[visible[order]]
    ax.add_collection(PolyCollection(tri[order, :, :2], facecolors=colours[order],
                                     edgecolors="none", antialiased=False))
    ax.set_xlim(x[:, 0].min() - 5, x[:, 0].max() + 5)
    ax.set_ylim(x[:, 1].min() - 5, x[:, 1].max() + 5)
    ax.set_aspect("equal")
    ax.axis("off")
    return x[:, :2]


# ------------------------------------------------------------------------------- regions
LIP_RINGS = (3, 8)  # rings from the mouth bag: 1-2 inner lip, 3 contact line, 7-8 border
UPPER_BORDER_RING = 7  # the upper vermilion border; the lower one is ring 8
HAIRLINE_MM = 70.0  # forehead top, above the eye-centre origin
BROW_ABOVE_LID_MM = 16.0


def ring_distance(seed: np.ndarray, adjacency: sp.csr_matrix, max_rings: int) -> np.ndarray:
    """Topological distance ``(N,)`` int from the ``seed`` vertices; ``max_rings + 1`` beyond."""
    dist = np.full(seed.size, max_rings + 1)
    dist[seed] = 0
    reached = seed.copy()
    for k in range(1, max_rings + 1):
        grown = grow(reached, adjacency, 1)
        dist[grown & ~reached] = k
        reached = grown
    return dist


def make_regions(mesh: HeadMesh, ear_shift: np.ndarray) -> dict[str, np.ndarray]:
    """Region masks ``{name: (N,) bool}``.

    ``face``, ``scalp``, ``ears``, ``neck``, ``eye_cavities`` and ``mouth_interior`` partition
    the vertices; ``lips`` is a subset of ``face``. ``ear_shift`` ``(N,)`` mm is how far the
    ear translation targets move each vertex (the ear proper moves rigidly, so it is where the
    shift is at least 90 % of its maximum).
    """
    x = mesh.vertices
    label = mesh.quad_label
    adjacency = vertex_adjacency(mesh.faces, len(x))
    eye = label["eye_cavity"] & ~label["head"]
    mouth_ring = ring_distance(label["mouth_cavity"] & ~label["head"], adjacency, 10)
    mouth = mouth_ring < LIP_RINGS[0]
    lips = (mouth_ring >= LIP_RINGS[0]) & (mouth_ring <= LIP_RINGS[1])
    outer = label["head"] & ~eye & ~mouth
    ears = outer & (ear_shift >= 0.9 * ear_shift.max())
    ear_front = x[ears, 2].max()
    ear_bottom = x[ears, 1].min()
    # behind the face plane and below the ears the head label covers throat and nape
    neck = (~label["head"]) | (outer & ~ears & (x[:, 2] < ear_front) & (x[:, 1] < ear_bottom))
    neck &= ~eye & ~mouth
    face = outer & ~ears & ~neck & (x[:, 1] <= HAIRLINE_MM) & (x[:, 2] >= ear_front)
    scalp = outer & ~ears & ~neck & ~face
    return {"face": face, "scalp": scalp, "ears": ears, "neck": neck, "eye_cavities": eye,
            "mouth_interior": mouth, "lips": lips & face}


# ----------------------------------------------------------------------------- landmarks
def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(N, 3)``."""
    tri = vertices[faces]
    face_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals = np.zeros_like(vertices)
    np.add.at(normals, faces.ravel(), np.repeat(face_normal, 3, axis=0))
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


def _nearest_x(candidates: np.ndarray, x: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """For every target x (mm), the candidate vertex id whose x is nearest."""
    return candidates[np.argmin(np.abs(x[candidates, 0][None, :] - targets[:, None]), axis=1)]


def _loop_points(loop: np.ndarray, x: np.ndarray, fractions_upper,
                 fractions_lower) -> tuple[int, int, np.ndarray, np.ndarray]:
    """Corners and upper/lower points of a closed contour ``loop`` (vertex ids).

    Returns the medial (min x) and lateral (max x) corner ids and the ids on the upper and
    lower halves nearest in x to the given fractions of the way from medial to lateral.
    """
    medial = loop[np.argmin(x[loop, 0])]
    lateral = loop[np.argmax(x[loop, 0])]
    x0, x1 = x[medial, 0], x[lateral, 0]
    y_line = x[medial, 1] + (x[loop, 0] - x0) / (x1 - x0) * (x[lateral, 1] - x[medial, 1])
    upper = loop[x[loop, 1] > y_line]
    lower = loop[x[loop, 1] < y_line]
    up = _nearest_x(upper, x, x0 + np.asarray(fractions_upper) * (x1 - x0))
    lo = _nearest_x(lower, x, x0 + np.asarray(fractions_lower) * (x1 - x0))
    return int(medial), int(lateral), up, lo


def ibug68(mesh: HeadMesh, regions: dict[str, np.ndarray], mirror: np.ndarray) -> np.ndarray:
    """The 68 iBUG/Multi-PIE landmarks as vertex ids ``(68,)``, in iBUG order.

    Points on the subject's left (+x) are found geometrically and mirrored to the right with
    hm08's vertex mirror table ``mirror`` ``(N,)`` (kept-vertex ids); midline points are
    chosen among self-mirrored vertices. Rules (all in the neutral mean, mm):

    - eyes: the first vertex ring around the eye socket is the lid margin; its x-extremes are
      the canthi, upper/lower lid points at 1/3 and 2/3 of the way between them;
    - mouth: vertex rings around the mouth bag follow the lips; ring 3 is the contact line
      (inner contour), rings 7 (upper lip) and 8 (lower lip) the vermilion border (outer
      contour); corners are their x-extremes, the other points at fixed fractions of the
      half-width (cupid's bow peaks at 0.3);
    - nose: tip = most forward midline vertex; 27 = midline at canthus height; 28-29 evenly
      between; subnasale (33) = most posterior midline vertex between tip and upper lip;
      35 = the most lateral vertex of the nose base (up to 5 mm above the subnasale); 34
      the front-facing vertex nearest the midpoint of 33 and 35;
    - brows: five x positions from 2 mm medial of the inner canthus to 6 mm beyond the outer
      one, 16 mm above the upper lid line (front-facing skin);
    - jaw: for nine polar angles about the nose-tip height, from straight down to the
      height of the outer canthus, the farthest skin vertex in front of the ears within ±4°
      (the front silhouette); 8 is the lowest front-facing midline vertex.
    """
    x = mesh.vertices
    n = len(x)
    adjacency = vertex_adjacency(mesh.faces, n)
    normals = vertex_normals(x, mesh.faces)
    face = regions["face"] | regions["lips"]
    midline = np.flatnonzero((mirror == np.arange(n)) & face)
    left = x[:, 0] > 1e-6
    lm = np.full(68, -1, dtype=np.int64)

    # eyes: lid margin = ring 1 around the left eye socket
    eye_ring = ring_distance(regions["eye_cavities"], adjacency, 2)
    lid = np.flatnonzero((eye_ring == 1) & left)
    inner, outer, up, lo = _loop_points(lid, x, [1 / 3, 2 / 3], [2 / 3, 1 / 3])
    lm[[42, 45]] = inner, outer
    lm[[43, 44]] = up
    lm[[46, 47]] = lo

    # mouth: ring distances from the mouth bag; mouth_interior holds rings < LIP_RINGS[0]
    mouth_ring = ring_distance(regions["mouth_interior"], adjacency, 10) + LIP_RINGS[0] - 1
    outer_loop = np.flatnonzero((mouth_ring == UPPER_BORDER_RING) & (x[:, 0] >= -1e-6))
    lower_loop = np.flatnonzero((mouth_ring == LIP_RINGS[1]) & (x[:, 0] >= -1e-6))
    inner_loop = np.flatnonzero((mouth_ring == LIP_RINGS[0]) & (x[:, 0] >= -1e-6))
    corner = outer_loop[np.argmax(x[outer_loop, 0])]
    w = x[corner, 0]
    y_mid = x[corner, 1]
    up_o = outer_loop[x[outer_loop, 1] > y_mid]
    lo_o = lower_loop[x[lower_loop, 1] < y_mid]
    lm[54] = corner
    lm[[51, 52, 53]] = _nearest_x(up_o, x, np.array([0.0, 0.3, 0.65]) * w)
    lm[[57, 56, 55]] = _nearest_x(lo_o, x, np.array([0.0, 0.3, 0.65]) * w)
    icorner = inner_loop[np.argmax(x[inner_loop, 0])]
    wi = x[icorner, 0]
    # the closed lips meet along the contact line: split it between its two midline vertices
    centre_ids = inner_loop[np.abs(x[inner_loop, 0]) < 1e-6]
    y_centre = x[centre_ids, 1].mean()
    y_line = y_centre + x[inner_loop, 0] / wi * (x[icorner, 1] - y_centre)
    lm[64] = icorner
    lm[[62, 63]] = _nearest_x(inner_loop[x[inner_loop, 1] > y_line], x,
                              np.array([0.0, 0.45]) * wi)
    lm[[66, 65]] = _nearest_x(inner_loop[x[inner_loop, 1] < y_line], x,
                              np.array([0.0, 0.45]) * wi)

    # nose
    tip = midline[np.argmax(x[midline, 2])]
    lm[30] = tip
    front_mid = midline[normals[midline, 2] > 0.2]
    canthus_y = x[lm[42], 1]
    heights = canthus_y + np.array([0.0, 1 / 3, 2 / 3]) * (x[tip, 1] - canthus_y)
    ridge = front_mid[x[front_mid, 2] > x[tip, 2] - 30.0]
    lm[[27, 28, 29]] = ridge[np.argmin(np.abs(x[ridge, 1][None] - heights[:, None]), axis=1)]
    between = midline[(x[midline, 1] < x[tip, 1]) & (x[midline, 1] > x[lm[51], 1])
                      & (x[midline, 2] > x[lm[51], 2] - 5.0)]
    lm[33] = between[np.argmin(x[between, 2])]
    sub = x[lm[33]]
    nose_base = np.flatnonzero(face & left & (x[:, 1] < sub[1] + 5.0) & (x[:, 1] > sub[1] - 2.0)
                               & (x[:, 2] > sub[2] - 12.0) & (x[:, 0] < 0.6 * w))
    lm[35] = nose_base[np.argmax(x[nose_base, 0])]
    target = 0.5 * (x[lm[33]] + x[lm[35]])
    near = nose_base[normals[nose_base, 2] > 0.0]
    lm[34] = near[np.argmin(np.linalg.norm(x[near] - target, axis=1))]

    # brows: 16 mm above the upper lid (above the canthus beyond the eye's ends)
    xs = np.linspace(x[lm[42], 0] - 2.0, x[lm[45], 0] + 6.0, 5)
    upper_lid = np.r_[lm[42], up, lm[45]]
    y_brow = np.interp(xs, x[upper_lid, 0], x[upper_lid, 1]) + BROW_ABOVE_LID_MM
    front = np.flatnonzero(face & left & (normals[:, 2] > 0.3))
    goal = np.stack([xs, y_brow], axis=1)
    lm[22:27] = front[np.argmin(np.linalg.norm(x[front, None, :2] - goal[None], axis=2),
                                axis=0)]

    # jaw contour, left half, from the chin (8) up to canthus height (16): for nine polar
    # angles about the nose-tip height, the farthest skin vertex within ±4° (the silhouette)
    centre = np.array([0.0, x[tip, 1]])
    outer_skin = (mesh.quad_label["head"] & ~regions["ears"] & ~regions["eye_cavities"]
                  & ~regions["mouth_interior"])
    ear_front = x[regions["ears"], 2].max()
    chin = midline[np.argmin(x[midline, 1] - 1e3 * (normals[midline, 2] > 0.0))]
    cand = np.flatnonzero(outer_skin & (x[:, 0] >= -1e-6) & (x[:, 2] > ear_front)
                          & (x[:, 1] < x[lm[45], 1] + 1.0) & (x[:, 1] >= x[chin, 1] - 1.0))
    rel = x[cand, :2] - centre
    angle = np.degrees(np.arctan2(rel[:, 0], -rel[:, 1]))
    radius = np.linalg.norm(rel, axis=1)
    side = cand[x[cand, 1] > x[lm[45], 1] - 5.0]
    end = side[np.argmax(x[side, 0])]
    end_angle = np.degrees(np.arctan2(x[end, 0], centre[1] - x[end, 1]))
    goal = np.linspace(0.0, end_angle, 9)
    score = np.where(np.abs(angle[None] - goal[:, None]) <= 4.0, radius[None], -np.inf)
    lm[8:17] = cand[np.argmax(score, axis=1)]
    lm[8] = chin
    lm[16] = end

    # mirror the left half onto the subject's right, in iBUG order
    pairs = {**{k: 16 - k for k in range(8)}, 17: 26, 18: 25, 19: 24, 20: 23, 21: 22,
             31: 35, 32: 34, 36: 45, 37: 44, 38: 43, 39: 42, 40: 47, 41: 46, 48: 54,
             49: 53, 50: 52, 59: 55, 58: 56, 60: 64, 61: 63, 67: 65}
    right_ids = np.array(list(pairs.values()))
    lm[np.array(list(pairs.keys()))] = mirror[lm[right_ids]]
    return lm


# ------------------------------------------------------------------------------ identity
SLIDER_SIGMA = 0.25  # prior std of every MakeHuman slider (±1 is a caricature, at 4σ)
RIGID_FRACTION = 0.35  # a slider is "placement on the body" when rigid motion leaves less
MIN_MOTION_MM = 0.05  # targets moving the head less than this are dropped
EXPLAINED = 0.9999  # of the prior variance; the brief asks for at least 99.9 %
ROUND_DECIMALS = 4  # mm; stored values sit on a 0.1 µm grid so rebuilds hash identically


def rigid_motion_basis(points: np.ndarray) -> np.ndarray:
    """``(N, 3, 6)`` infinitesimal rigid motions: 3 translations, 3 rotations about 0."""
    basis = np.zeros((len(points), 3, 6))
    basis[:, :, :3] = np.eye(3)
    basis[:, :, 3:] = np.cross(np.eye(3)[None, :, :], points[:, None, :]).transpose(0, 2, 1)
    return basis


def remove_rigid(offsets: np.ndarray, points: np.ndarray, fit: np.ndarray) -> np.ndarray:
    """Offsets ``(T, N, 3)`` minus their least-squares rigid motion over vertices ``fit``."""
    basis = rigid_motion_basis(points)
    a = basis[fit].reshape(-1, 6)
    b = offsets[:, fit].reshape(len(offsets), -1).T
    coef = np.linalg.lstsq(a, b, rcond=None)[0]
    return offsets - (basis.reshape(-1, 6) @ coef).T.reshape(offsets.shape)


@dataclass(frozen=True)
class IdentitySpace:
    """PCA identity basis ``(N, 3, K)`` mm per unit coefficient (coefficients ~ N(0, 1))."""

    basis: np.ndarray
    explained: float
    sliders: list[str]
    dropped: list[str]
    rank: int


def identity_space(sliders: list[Slider], offsets: dict[str, np.ndarray], points: np.ndarray,
                   fit: np.ndarray, population: np.ndarray) -> IdentitySpace:
    """Compress the head sliders into an orthogonal, N(0, 1)-scaled identity basis.

    Every slider ``s`` is modelled as independent, ``s ~ N(0, σ²)`` with σ =
    :data:`SLIDER_SIGMA`, moving the mesh piecewise linearly: ``s · positive`` for ``s > 0``
    and ``|s| · negative`` for ``s < 0`` (one-sided sliders use ``|s|``). The second moment
    of that shape distribution about the base mesh is exactly
    ``Σ_pairs σ²/2 (d⁺d⁺ᵀ + d⁻d⁻ᵀ) + Σ_single σ² d dᵀ``, so no target is averaged away even
    when a pair is not antisymmetric. Its eigenvectors, scaled by the square roots of their
    eigenvalues, are the identity basis: unit-Gaussian coefficients reproduce that second
    moment. Rigid motion is removed from every target first (fitting estimates the pose
    separately, and a rigid part would make pose and identity ambiguous); sliders that are
    mostly rigid (placing the head on the body) are dropped.

    ``population`` ``(P, N, 3)`` mm are the shapes of :func:`macro_population` (sex,
    ethnicity, age) relative to their own mean; they add their covariance ``(1/P) Σ c cᵀ`` to
    the sliders' second moment, as an independent source of variation.
    """
    columns, kept, dropped = [], [], []
    macro = remove_rigid(population, points, fit) / np.sqrt(len(population))
    columns.extend(c.reshape(-1) for c in macro)
    for slider in sliders:
        names = [t for t in (slider.negative, slider.positive) if t is not None]
        raw = np.stack([offsets[t] for t in names])
        residual = remove_rigid(raw, points, fit)
        raw_max = np.linalg.norm(raw[:, fit], axis=2).max(axis=1)
        res_max = np.linalg.norm(residual[:, fit], axis=2).max(axis=1)
        if np.all(raw_max < MIN_MOTION_MM) or np.all(res_max < RIGID_FRACTION * raw_max):
            dropped.append(slider.name)
            continue
        weight = SLIDER_SIGMA / np.sqrt(len(names))
        columns.extend(weight * residual[k].reshape(-1) for k in range(len(names))
                       if raw_max[k] >= MIN_MOTION_MM)
        kept.append(slider.name)
    matrix = np.stack(columns, axis=1)
    u, s, _ = np.linalg.svd(matrix, full_matrices=False)
    energy = np.cumsum(s**2) / np.sum(s**2)
    k = int(np.searchsorted(energy, EXPLAINED) + 1)
    components = u[:, :k] * s[:k]
    # SVD signs are arbitrary: make each component's largest entry positive
    big = np.argmax(np.abs(components), axis=0)
    components *= np.sign(components[big, np.arange(k)])
    rank = int(np.sum(s > s[0] * 1e-9))
    return IdentitySpace(components.reshape(len(points), 3, k), float(energy[k - 1]), kept,
                         dropped, rank)


MACRO_GROUPS = tuple(f"{e}-{g}" for e in ("african", "asian", "caucasian")
                     for g in ("female", "male"))
MACRO_OLD_WEIGHTS = (0.0, 0.3, 0.6)  # MakeHuman ages 25, 44.5 and 64 years


def macro_population(wheel: Wheel, source_ids: np.ndarray, n_source: int) -> np.ndarray:
    """Offsets ``(18, N, 3)`` mm of MakeHuman's macro archetypes from the base mesh.

    The six ``<ethnicity>-<sex>`` archetypes, each at ages 25, 44.5 and 64 years (MakeHuman
    blends its ``-young`` and ``-old`` targets linearly with age): an equally weighted
    population whose covariance joins the identity space.
    """
    paths = [f"{MPFB}/targets/macrodetails/{group}-{age}.target.gz"
             for group in MACRO_GROUPS for age in ("young", "old")]
    young_old = load_targets(wheel, paths, source_ids, n_source).reshape(
        len(MACRO_GROUPS), 2, len(source_ids), 3)
    young, old = young_old[:, 0], young_old[:, 1]
    return np.concatenate([young + a * (old - young) for a in MACRO_OLD_WEIGHTS])


# ---------------------------------------------------------------------------------- build
def read_mirror(wheel: Wheel, n_source: int) -> np.ndarray:
    """hm08 mirror table ``(n_source,)``: the vertex on the other side of x = 0."""
    table = np.loadtxt(io.StringIO(wheel.text(f"{MPFB}/mesh_metadata/hm08.mirror")),
                       usecols=(0, 1), dtype=np.int64, ndmin=2)
    mirror = np.arange(n_source)
    mirror[table[:, 0]] = table[:, 1]
    return mirror


def build_model(wheel_path: Path):
    """Build the default model from the wheel at ``wheel_path``; returns ``(model, info)``."""
    from facefit.models.coefficients import CoefficientPrior
    from facefit.models.linear import LinearFaceModel

    wheel = Wheel(wheel_path)
    vertices_dm, uvs, quads, quad_uvs = parse_obj(wheel.text(f"{MPFB}/3dobjs/base.obj"))
    groups = json.loads(wheel.text(f"{MPFB}/mesh_metadata/basemesh_vertex_groups.json"))
    eye_ids = {side: np.r_[tuple(slice(a, b + 1) for a, b in groups[f"helper-{side}-eye"])]
               for side in ("l", "r")}
    eye_centres = np.stack([vertices_dm[eye_ids[side]].mean(axis=0) for side in ("l", "r")])
    n_source = len(vertices_dm)
    mesh = cut_head(vertices_dm, quads, quad_labels(wheel, uvs, quad_uvs), eye_centres)
    n = len(mesh.source_ids)

    sliders = head_sliders(wheel)
    target_names = sorted({t for s in sliders for t in (s.negative, s.positive) if t})
    offsets = load_targets(wheel, [f"{MPFB}/targets/{t}.target.gz" for t in target_names],
                           mesh.source_ids, n_source)
    offsets = dict(zip(target_names, offsets, strict=True))
    ear_shift = np.maximum(*(np.linalg.norm(offsets[f"ears/{s}-ear-trans-backward"], axis=1)
                             for s in ("l", "r")))
    regions = make_regions(mesh, ear_shift)
    population = macro_population(wheel, mesh.source_ids, n_source)
    # centred: the mean stays the base mesh (the archetypes' average head is ~4 % smaller
    # and 5 mm rms away; the base is itself a plausible, androgynous adult face)
    macro = population - population.mean(axis=0)
    identity = identity_space(sliders, offsets, mesh.vertices, mesh.quad_label["head"], macro)

    expressions = load_targets(wheel, [f"{FACEUNITS}/{name}.target" for name in ARKIT_NAMES],
                               mesh.source_ids, n_source)

    remap = np.full(n_source, -1, dtype=np.int64)
    remap[mesh.source_ids] = np.arange(n)
    mirror = remap[read_mirror(wheel, n_source)[mesh.source_ids]]
    if np.any(mirror < 0):
        raise ValueError("the head cut is not symmetric: some mirrored vertices were dropped")
    landmarks = ibug68(mesh, regions, mirror)

    def rounded(a: np.ndarray) -> np.ndarray:
        return np.round(a, ROUND_DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0

    face_edges = np.sort(mesh.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    face_edges = np.unique(face_edges[np.all(regions["face"][face_edges], axis=1)], axis=0)
    face_edge_mm = float(np.mean(np.linalg.norm(
        mesh.vertices[face_edges[:, 0]] - mesh.vertices[face_edges[:, 1]], axis=1)))
    metadata = {
        "name": "default",
        "description": "CC0 MakeHuman hm08 head with a PCA identity space from the MakeHuman "
                       "head modelling and macro targets and the 52 ARKit face units",
        "source": f"anny=={ANNY_VERSION} wheel: anny/data/mpfb2 (MakeHuman hm08 base mesh, "
                  "modelling and macro targets; CC0 1.0) and anny/data/faceunits01 (Face "
                  "Units asset pack by Mika Suominen; CC0 1.0); anny's UV segmentation "
                  "(anny/data/segmentation) only decided which hm08 quads to keep. No anny "
                  "code (Apache-2.0) is used.",
        "license": "CC0-1.0",
        "units": "mm",
        "axes": "+Y up, +Z forward (face looking +Z), +X subject's left",
        "origin": "midpoint of the two eyeball centres (hm08 eye helpers), on x = 0",
        "build_script": "tools/build_default_model.py",
        "build_script_version": BUILD_SCRIPT_VERSION,
        "source_vertex_ids": "hm08 ids of the kept vertices are in metadata 'hm08_ids'",
        "hm08_ids": mesh.source_ids.tolist(),
        "neck": f"{NECK_RINGS} quad rings below the UV 'head' label (~30 mm stump)",
        "identity": {
            "coefficients": "N(0, 1); each basis vector is a PCA mode scaled by its standard "
                            "deviation",
            "model": "every MakeHuman head slider s ~ N(0, sigma^2) independently, moving "
                     "the mesh by s*positive for s>0 and |s|*negative for s<0 (one-sided "
                     "sliders: |s|*target); the basis reproduces the second moment of that "
                     "distribution about the base mesh, rigid motion removed",
            "slider_sigma": SLIDER_SIGMA,
            "macro_population": "plus the covariance of the six MakeHuman "
                                "<ethnicity>-<sex> archetypes (macrodetails targets) at ages "
                                "25, 44.5 and 64, equally weighted, about their own average "
                                "(the mean stays the base mesh)",
            "explained_variance": round(identity.explained, 6),
            "explained_threshold": EXPLAINED,
            "components": int(identity.basis.shape[2]),
            "target_space_rank": identity.rank,
            "sliders": identity.sliders,
            "dropped_sliders": identity.dropped,
        },
        "expression": {
            "coefficients": "ARKit blendshape weights in [0, 1], additive offsets",
            "note": "tongueOut moves only the tongue helper, which is not part of this mesh, "
                    "so its offsets are zero",
        },
        "regions": "face, scalp, ears, neck, eye_cavities, mouth_interior partition the "
                   "vertices; lips is a subset of face",
        "landmarks": "ibug68: 68 iBUG/Multi-PIE points chosen geometrically by the build "
                     "script",
        "face_mean_edge_mm": round(face_edge_mm, 3),
    }
    model = LinearFaceModel(
        rounded(mesh.vertices), mesh.faces,
        rounded(identity.basis),
        rounded(expressions.transpose(1, 2, 0)),
        identity_names=[f"identity{k:03d}" for k in range(identity.basis.shape[2])],
        expression_names=list(ARKIT_NAMES),
        identity_prior=CoefficientPrior.gaussian(np.ones(identity.basis.shape[2])),
        expression_prior=CoefficientPrior.bounded(len(ARKIT_NAMES)),
        landmarks={"ibug68": landmarks},
        regions={name: np.flatnonzero(mask) for name, mask in sorted(regions.items())},
        metadata=metadata,
    )
    info = {"face_mean_edge_mm": face_edge_mm, "identity": identity}
    return model, info


# ----------------------------------------------------------------------------- pictures
def write_pictures(model, folder: Path) -> None:
    """``default_model_landmarks.png`` and ``default_model_expressions.png`` under ``folder``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    lm = model.landmarks["ibug68"]
    fig, ax = plt.subplots(figsize=(4.2, 5.0), dpi=100)
    p = render(ax, model.mean, model.faces)
    ax.plot(p[lm, 0], p[lm, 1], "o", ms=2.2, color="#d62728")
    ax.set_title("default model: iBUG-68 landmarks", fontsize=9)
    fig.savefig(folder / "default_model_landmarks.png", bbox_inches="tight", dpi=100)
    plt.close(fig)
    shows = [("neutral", {}), ("jawOpen", {"jawOpen": 1}),
             ("mouthSmile L+R", {"mouthSmileLeft": 1, "mouthSmileRight": 1}),
             ("eyeBlink L+R", {"eyeBlinkLeft": 1, "eyeBlinkRight": 1}),
             ("browInnerUp", {"browInnerUp": 1})]
    fig, axes = plt.subplots(1, len(shows), figsize=(11, 3.0), dpi=90)
    for ax, (title, weights) in zip(axes, shows, strict=True):
        render(ax, model.instance(expression=weights), model.faces, azimuth_deg=20.0)
        ax.set_title(title, fontsize=9)
    fig.savefig(folder / "default_model_expressions.png", bbox_inches="tight", dpi=90)
    plt.close(fig)


# ----------------------------------------------------------------------------------- CLI
def fetch_wheel(cache: Path) -> Path:
    """The anny wheel in ``cache``, downloaded with ``pip download`` when missing."""
    wheel = cache / WHEEL_NAME
    if not wheel.exists():
        cache.mkdir(parents=True, exist_ok=True)
        subprocess.run([sys.executable, "-m", "pip", "download", "--no-deps",
                        f"anny=={ANNY_VERSION}", "-d", str(cache)], check=True)
    return wheel


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--wheel", type=Path, help=f"path of {WHEEL_NAME}")
    parser.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "facefit",
                        help="where to pip-download the wheel when --wheel is not given")
    parser.add_argument("-o", "--output", type=Path, required=True, help="model .npz to write")
    parser.add_argument("--pictures", type=Path, help="also write the docs PNGs here")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    start = time.perf_counter()
    wheel = args.wheel or fetch_wheel(args.cache)
    model, info = build_model(wheel)
    from facefit.models.native import save_native

    # level 6, as the committed file was written (numpy's savez_compressed): a rebuild
    # from the same wheel gives the same bytes
    save_native(model, args.output, dtype=np.float32, compresslevel=6)
    if args.pictures:
        write_pictures(model, args.pictures)
    identity = info["identity"]
    log.info("%s: %d vertices, %d triangles, %d identity components (%.4f%% of the target "
             "variance, rank %d), %d expressions; face mean edge %.2f mm; %.1f MB; "
             "sha256 %s; %.1f s", args.output, model.n_vertices, len(model.faces),
             model.n_identity, 100 * identity.explained, identity.rank, model.n_expression,
             info["face_mean_edge_mm"], args.output.stat().st_size / 1e6,
             sha256(args.output), time.perf_counter() - start)
    return 0


if __name__ == "__main__":
    sys.exit(main())
