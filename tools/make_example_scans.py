"""Make the bundled example scan set (``src/facefit/examples``) used by ``facefit demo``.

Usage::

    python tools/make_example_scans.py [-o src/facefit/examples]

One synthetic person is made from the embedded CC0 default model, so the examples are CC0 too
and no real data is shipped:

1. **Identity**: ``θ ~ N(0, 0.8²)`` per component (seeded).
2. **Person-specific detail the model cannot reach**: eight asymmetric Gaussian bumps and
   dents (1–2 mm high, σ 5–12 mm, on cheeks, nose, brow, chin, jaw, temple and forehead)
   displaced along the neutral face's normals on the once-subdivided mesh; the same offsets
   in every expression, as the personalised ``U*`` of the paper.
3. **Expressions**: neutral; smile (``mouthSmileLeft/Right`` 0.7, ``cheekSquintLeft/Right``
   0.3); open jaw (``jawOpen`` 0.5, ``mouthFunnel`` 0.2).
4. **Re-tessellation as a scanner does it**: the subdivided instance is ray-cast
   orthographically (a vectorised z-buffer) onto a regular 2 mm grid from a virtual camera in
   front of the face (a few degrees of random yaw/pitch per scan), and the valid pixels are
   triangulated as a range image. The scan therefore shares no vertices or triangles with the
   model. Pixels whose first hit is an eye socket or mouth cavity of the model are dropped
   (scanners see dark, shiny eyes and mouths as holes), and so are grid triangles facing more
   than 75° away from the camera (the sides of the head, and bridges across occlusions).
   Only the largest connected piece is kept (the neck, cut off below the chin, and ear
   fragments are dropped), so each scan is one piece of face and front scalp.
5. **Noise and holes**: 0.1 mm Gaussian noise along the vertex normals; two round holes
   (cheek and forehead).
6. **Pose and units**: a random rotation (up to 25° about a random axis) and translation (up to
   100 mm per axis); ``smile`` is stored in metres, the others in millimetres.

Written per scan: ``<name>.ply`` (binary little-endian PLY, float32 ``x y z``, int32
triangles), ``<name>.lmk68.txt`` (the model's 68 iBUG landmark vertices on the detailed
instance plus 1 mm RMS noise, in the scan's frame and units, one ``x y z`` row each), and for
the set ``truth.json`` (seed, identity, expressions, bumps, cameras, poses, units), so tests
can check what the demo recovers. Everything is seeded and written by this script's own PLY
writer, so a run gives the same bytes every time (``tests/test_examples.py`` checks it).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

log = logging.getLogger("make_example_scans")

SEED = 20240517
IDENTITY_SIGMA = 0.8
GRID_SPACING_MM = 2.0
MAX_VIEW_ANGLE_DEG = 75.0
NOISE_MM = 0.1
LANDMARK_NOISE_MM = 1.0  # RMS of the 3-D landmark error
MAX_ROTATION_DEG = 25.0
MAX_TRANSLATION_MM = 100.0
MAX_CAMERA_TILT_DEG = 8.0
DEFAULT_OUT = Path(__file__).resolve().parents[1] / "src" / "facefit" / "examples"
UNIT_TO_MM = {"mm": 1.0, "m": 1000.0}

#: (name, expression weights, file units)
SCANS = (
    ("neutral", {}, "mm"),
    ("smile", {"mouthSmileLeft": 0.7, "mouthSmileRight": 0.7,
               "cheekSquintLeft": 0.3, "cheekSquintRight": 0.3}, "m"),
    ("jaw_open", {"jawOpen": 0.5, "mouthFunnel": 0.2}, "mm"),
)

#: Detail bumps: (where, iBUG landmark rows whose mean is the anchor, offset of the centre
#: from the anchor in mm (model frame: +X subject's left, +Y up, +Z forward), height in mm
#: along the normal (negative: a dent), σ in mm). Deliberately asymmetric.
BUMPS = (
    ("left cheek", (45, 54, 13), (4.0, 2.0, 0.0), 1.8, 9.0),
    ("nose bridge hump", (28, 29), (-2.5, 0.0, 0.0), 1.5, 5.0),
    ("right brow dent", (19,), (0.0, 7.0, 0.0), -1.2, 7.0),
    ("chin dent", (8,), (6.0, 9.0, 0.0), -1.5, 6.0),
    ("left forehead", (24,), (5.0, 30.0, 0.0), 1.0, 12.0),
    ("right cheek dent", (36, 48, 3), (-3.0, 0.0, 0.0), -1.6, 8.0),
    ("left jaw bump", (11, 57), (8.0, 4.0, 0.0), 1.4, 9.0),
    ("right temple", (17,), (2.0, 18.0, 0.0), 1.5, 10.0),
)

#: Holes: (iBUG landmark rows of the anchor, offset in mm, radius in mm).
HOLES = (
    ((3, 31), (-6.0, 0.0, 0.0), 6.0),
    ((21, 22), (0.0, 40.0, 0.0), 4.0),
)


# ------------------------------------------------------------------------------ the person
def detail_offsets(vertices: np.ndarray, normals: np.ndarray, landmarks: np.ndarray
                   ) -> np.ndarray:
    """Sum of the :data:`BUMPS` along ``normals``.

    Parameters
    ----------
    vertices, normals : (N, 3) float64
        Neutral mesh (mm) and its unit vertex normals.
    landmarks : (68, 3) float64
        The neutral mesh's iBUG landmarks (mm).

    Returns
    -------
    (N, 3) float64
        Offsets in mm.
    """
    height = np.zeros(len(vertices))
    for _, rows, offset, amplitude, sigma in BUMPS:
        centre = nearest(vertices, landmarks[list(rows)].mean(0) + np.asarray(offset))
        d2 = np.sum((vertices - centre) ** 2, axis=1)
        height += amplitude * np.exp(-0.5 * d2 / sigma**2)
    return height[:, None] * normals


def nearest(points: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The frontmost point of ``points (N, 3)`` within 3 mm of ``target (3,)`` in X/Y.

    Anchors built from landmark means lie inside the head; this puts them on the face
    (model frame: the face looks +Z).
    """
    d2 = np.sum((points[:, :2] - target[:2]) ** 2, axis=1)
    near = d2 < 9.0
    if not near.any():
        return points[np.argmin(d2)]
    return points[np.flatnonzero(near)[np.argmax(points[near, 2])]]


# ---------------------------------------------------------------------------- the scanner
def range_scan(vertices: np.ndarray, faces: np.ndarray, dropped_faces: np.ndarray,
               camera: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic range image of a mesh, triangulated.

    Parameters
    ----------
    vertices : (N, 3) float64
        Mesh in mm (model frame).
    faces : (F, 3) int64
        Triangles.
    dropped_faces : (F,) bool
        Faces that give no depth (cavities): a pixel whose first hit is one stays empty.
    camera : (3, 3) float64
        Rotation model → camera frame; the camera looks along −Z of its frame.
    spacing : float
        Pixel pitch in mm.

    Returns
    -------
    points : (V, 3) float64
        Grid samples on the surface, model frame, mm.
    triangles : (T, 3) int64
        Range-image triangles facing the camera within :data:`MAX_VIEW_ANGLE_DEG`.
    """
    p = vertices @ camera.T
    tri = p[faces]  # (F, 3, 3)
    # Back faces are never the first hit of a closed front surface; culling them halves the
    # rasterisation work.
    front = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2] > 0
    tri, drop = tri[front], dropped_faces[front]
    origin = p[:, :2].min(0) - spacing
    uv = (tri[..., :2] - origin) / spacing  # pixel coordinates, pixel centres at integers
    lo = np.ceil(uv.min(1)).astype(np.int64)
    hi = np.floor(uv.max(1)).astype(np.int64)
    size = np.maximum(hi - lo + 1, 0)
    count = size[:, 0] * size[:, 1]
    owner = np.repeat(np.arange(len(tri)), count)
    local = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    px = lo[owner, 0] + local % size[owner, 0]
    py = lo[owner, 1] + local // size[owner, 0]
    # barycentric coordinates of each candidate pixel centre
    a, b, c = uv[owner, 0], uv[owner, 1], uv[owner, 2]
    e1, e2, q = b - a, c - a, np.stack([px, py], 1) - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    w1 = (q[:, 0] * e2[:, 1] - q[:, 1] * e2[:, 0]) / det
    w2 = (e1[:, 0] * q[:, 1] - e1[:, 1] * q[:, 0]) / det
    w0 = 1.0 - w1 - w2
    inside = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    owner, px, py = owner[inside], px[inside], py[inside]
    bary = np.stack([w0[inside], w1[inside], w2[inside]], 1)
    depth = np.einsum("ij,ij->i", bary, tri[owner, :, 2])
    width = int(px.max()) + 2
    pixel = py * width + px
    # z-buffer: per pixel the hit nearest the camera (largest z); ties break by triangle order
    order = np.lexsort((owner, -depth, pixel))
    first = order[np.r_[True, pixel[order][1:] != pixel[order][:-1]]]
    first = first[~drop[owner[first]]]
    hits = np.einsum("ij,ijk->ik", bary[first], tri[owner[first]])
    height = int(py.max()) + 2
    index = np.full(height * width, -1, dtype=np.int64)
    index[pixel[first]] = np.arange(len(first))
    grid = index.reshape(height, width)
    a, b = grid[:-1, :-1].ravel(), grid[:-1, 1:].ravel()
    c, d = grid[1:, :-1].ravel(), grid[1:, 1:].ravel()
    triangles = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    triangles = triangles[(triangles >= 0).all(1)]
    t = hits[triangles]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    cos = n[:, 2] / np.linalg.norm(n, axis=1)
    triangles = triangles[cos >= np.cos(np.radians(MAX_VIEW_ANGLE_DEG))]
    return hits @ camera, triangles


def compact(points: np.ndarray, triangles: np.ndarray, keep: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop triangles touching a vertex outside ``keep``, then unreferenced vertices.

    Returns the new points, triangles and the old index of each kept point.
    """
    triangles = triangles[keep[triangles].all(1)]
    used = np.unique(triangles)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return points[used], remap[triangles], used


def largest_piece(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """``(V,)`` bool: vertices of the largest edge-connected piece."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(points)
    edges = coo_matrix((np.ones(triangles.size), (triangles.ravel(),
                                                  np.roll(triangles, 1, axis=1).ravel())),
                       shape=(n, n))
    _, label = connected_components(edges, directed=False)
    return label == np.argmax(np.bincount(label))


def normals_of(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)``."""
    t = points[triangles]
    cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    n = np.zeros_like(points)
    for k in range(3):  # three corners, not a loop over faces
        np.add.at(n, triangles[:, k], cross)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


# ------------------------------------------------------------------------------- writing
def ply_bytes(points: np.ndarray, triangles: np.ndarray, comment: str) -> bytes:
    """Binary little-endian PLY of float32 ``(V, 3)`` points and int32 ``(T, 3)`` triangles."""
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"comment {comment}\n"
              f"element vertex {len(points)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(triangles)}\n"
              "property list uchar int vertex_indices\nend_header\n")
    face = np.zeros(len(triangles), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"] = 3
    face["v"] = triangles
    return (header.encode("ascii") + np.ascontiguousarray(points, dtype="<f4").tobytes()
            + face.tobytes())


def landmark_text(points: np.ndarray, units: str) -> str:
    digits = 9 if units == "m" else 6
    rows = "\n".join(" ".join(f"{v:.{digits}f}" for v in row) for row in points)
    return f"# 68 iBUG landmarks (x y z, {units}), facefit example scan\n{rows}\n"


def _rounded(array: np.ndarray, digits: int = 9) -> list:
    return np.round(np.asarray(array, dtype=np.float64), digits).tolist()


# -------------------------------------------------------------------------------- driver
def make_examples(out_dir: Path) -> list[Path]:
    """Write the example set into ``out_dir`` (created); returns the files written."""
    from facefit.geometry.subdivision import midpoint_subdivision
    from facefit.models import load_model

    model = load_model("default")
    rng = np.random.default_rng(SEED)
    identity = np.round(rng.normal(0.0, IDENTITY_SIGMA, model.n_identity), 6)
    operator, fine_faces = midpoint_subdivision(model.faces, model.n_vertices)
    lm_ids = model.landmarks["ibug68"]  # old vertex ids survive subdivision

    neutral = operator @ model.instance(identity)
    offsets = detail_offsets(neutral, normals_of(neutral, fine_faces), neutral[lm_ids])
    cavity = np.zeros(len(neutral), dtype=bool)
    for name in ("eye_cavities", "mouth_interior"):
        member = np.zeros(model.n_vertices)
        member[model.regions.get(name, [])] = 1.0
        cavity |= operator @ member > 0.999
    dropped = cavity[fine_faces].all(1)

    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    truth: dict = {
        "description": "Ground truth of the facefit example scans (tools/make_example_scans.py)",
        "model": "default", "seed": SEED,
        "seed_use": "identity: default_rng(seed); scan k (from 1): default_rng([seed, k])",
        "identity_sigma": IDENTITY_SIGMA,
        "identity": identity.tolist(),
        "detail_bumps": [{"where": w, "anchor_ibug_rows": list(r), "offset_mm": list(o),
                          "height_mm": h, "sigma_mm": s} for w, r, o, h, s in BUMPS],
        "grid_spacing_mm": GRID_SPACING_MM, "noise_mm": NOISE_MM,
        "landmark_noise_mm": LANDMARK_NOISE_MM,
        "pose_convention": "x_scan_mm = rotation @ x_model_mm + translation_mm; file "
                           "coordinates = x_scan_mm / to_mm",
        "scans": [],
    }
    for k, (name, expression, units) in enumerate(SCANS):
        # one stream per scan, so changing one scan leaves the others as they are
        rng = np.random.default_rng([SEED, k + 1])
        shape = operator @ model.instance(identity, expression) + offsets
        tilt = rng.uniform(-1.0, 1.0, 2) * MAX_CAMERA_TILT_DEG
        camera = Rotation.from_euler("yx", tilt, degrees=True).as_matrix()
        points, triangles = range_scan(shape, fine_faces, dropped, camera, GRID_SPACING_MM)
        keep = np.ones(len(points), dtype=bool)
        for rows, offset, radius in HOLES:
            centre = nearest(points, shape[lm_ids[list(rows)]].mean(0) + np.asarray(offset))
            keep &= np.linalg.norm(points - centre, axis=1) > radius
        points, triangles, _ = compact(points, triangles, keep)
        points, triangles, _ = compact(points, triangles, largest_piece(points, triangles))
        points = points + rng.normal(0.0, NOISE_MM, len(points))[:, None] * normals_of(
            points, triangles)
        landmarks = shape[lm_ids] + rng.normal(0.0, LANDMARK_NOISE_MM / np.sqrt(3), (68, 3))

        axis = rng.normal(size=3)
        angle = np.radians(rng.uniform(-MAX_ROTATION_DEG, MAX_ROTATION_DEG))
        rotation = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
        translation = rng.uniform(-MAX_TRANSLATION_MM, MAX_TRANSLATION_MM, 3)
        to_mm = UNIT_TO_MM[units]
        scan_points = (points @ rotation.T + translation) / to_mm
        scan_landmarks = (landmarks @ rotation.T + translation) / to_mm

        ply = out_dir / f"{name}.ply"
        ply.write_bytes(ply_bytes(scan_points, triangles,
                                  f"facefit example scan '{name}', synthetic, CC0, {units}"))
        lmk = out_dir / f"{name}.lmk68.txt"
        lmk.write_text(landmark_text(scan_landmarks, units))
        written += [ply, lmk]
        truth["scans"].append({
            "name": name, "file": ply.name, "landmarks": lmk.name, "units": units,
            "to_mm": to_mm, "expression": expression,
            "camera_tilt_deg": {"yaw": round(float(tilt[0]), 6),
                                "pitch": round(float(tilt[1]), 6)},
            "rotation": _rounded(rotation), "translation_mm": _rounded(translation),
            "vertices": len(scan_points), "triangles": len(triangles),
        })
        log.info("%s: %d vertices, %d triangles, %s", name, len(scan_points), len(triangles),
                 units)
    path = out_dir / "truth.json"
    path.write_text(json.dumps(truth, indent=1) + "\n")
    written.append(path)
    return written


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-o", "--out", type=Path, default=DEFAULT_OUT,
                        help=f"output folder (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    for path in make_examples(args.out):
        log.info("wrote %s (%d bytes)", path, path.stat().st_size)


if __name__ == "__main__":
    main()
