"""Helpers for the animation tests: generated CSVs, reading glTF back.

The sphere-head model they animate lives in ``tests/_synthetic.py`` (:func:`sphere_model`).
"""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np
import pygltflib

from facefit.animation.names import LIVE_LINK_NAMES, LIVE_LINK_POSE_NAMES


def live_link_csv(path: Path, weights: np.ndarray, *, start: str = "19:29:39:08",
                  fps: int = 60, subframes: np.ndarray | None = None) -> Path:
    """Write a Live Link Face CSV with the app's full column set.

    ``weights`` is ``(T, 52)`` in :data:`LIVE_LINK_NAMES` order; row ``t`` is at frame
    ``start + t`` plus ``subframes[t]`` (default 0.25).
    """
    h, m, s, f = (int(x) for x in start.split(":"))
    t = len(weights)
    subframes = np.full(t, 0.25) if subframes is None else subframes
    header = ["Timecode", "BlendShapeCount", *LIVE_LINK_NAMES, *LIVE_LINK_POSE_NAMES]
    lines = [",".join(header)]
    pose = np.linspace(-0.2, 0.2, t)
    for k in range(t):
        total = ((h * 60 + m) * 60 + s) * fps + f + k
        frame = total % fps
        sec = total // fps
        code = (f"{sec // 3600:02d}:{sec // 60 % 60:02d}:{sec % 60:02d}:{frame:02d}"
                f".{round(subframes[k] * 1000):03d}")
        row = [code, "61", *(f"{w:.6f}" for w in weights[k]),
               *(f"{pose[k]:.6f}" for _ in LIVE_LINK_POSE_NAMES)]
        lines.append(",".join(row))
    path.write_text("\n".join(lines) + "\n")
    return path


def coefficients_csv(path: Path, names, weights: np.ndarray) -> Path:
    """Write a facefit ``coefficients.csv`` (the layout ``facefit track`` writes)."""
    header = ["frame", "scale", "rotvec_x", "rotvec_y", "rotvec_z", "translation_x",
              "translation_y", "translation_z", *names]
    lines = [",".join(header)]
    for k, w in enumerate(weights):
        lines.append(",".join([f"scan{k:03d}", "1.0", "0.01", "0.0", "0.0", "1.5", "-2", "3",
                               *(f"{x:.6f}" for x in w)]))
    path.write_text("\n".join(lines) + "\n")
    return path


# ----------------------------------------------------------------------- glTF reading
def load_gltf(path: Path) -> tuple[pygltflib.GLTF2, bytes]:
    """The document and its (single) buffer's bytes, for .glb, .gltf + .bin or data URI."""
    gltf = pygltflib.GLTF2.load(str(path))
    uri = gltf.buffers[0].uri
    if uri is None:
        blob = gltf.binary_blob()
    elif uri.startswith("data:"):
        blob = base64.b64decode(uri.split(",", 1)[1])
    else:
        blob = (path.parent / uri).read_bytes()
    return gltf, blob


def accessor(gltf: pygltflib.GLTF2, blob: bytes, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = {pygltflib.FLOAT: np.float32, pygltflib.UNSIGNED_INT: np.uint32,
             pygltflib.UNSIGNED_SHORT: np.uint16}[acc.componentType]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc.type]
    data = np.frombuffer(blob, dtype=dtype, count=acc.count * width,
                         offset=(view.byteOffset or 0) + (acc.byteOffset or 0))
    return data.reshape(acc.count, width)
