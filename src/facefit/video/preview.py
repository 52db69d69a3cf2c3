"""``preview.mp4``: the fitted mesh drawn over the video's frames.

Each frame shows the wireframe of the model's front-facing face triangles projected with
the tracking camera (green); frames without a face show the interpolated fit in orange.
H.264 through PyAV.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from os import PathLike

import numpy as np
from scipy.spatial.transform import Rotation

from facefit.geometry.mesh import face_cross_products
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

#: Points drawn per wireframe edge.
EDGE_SAMPLES = 8
FIT_COLOR = np.array([60, 255, 90], np.uint8)
LOST_COLOR = np.array([255, 160, 40], np.uint8)


def face_edges(model: FaceModel) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the model's ``face`` region (all when it has none) and their unique
    edges ``(E, 2)``."""
    faces = np.asarray(model.faces)
    region = model.regions.get("face")
    if region is not None and len(region):
        inside = np.zeros(model.n_vertices, bool)
        inside[region] = True
        faces = faces[inside[faces].all(axis=1)]
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]),
                    axis=1)
    return faces, np.unique(edges, axis=0)


def draw_mesh(image: np.ndarray, pixels: np.ndarray, camera_points: np.ndarray,
              faces: np.ndarray, color: np.ndarray) -> None:
    """Draw, in place, the edges of triangles facing the camera.

    Parameters
    ----------
    image : (H, W, 3) uint8
    pixels : (N, 2) projected vertices
    camera_points : (N, 3) camera-frame vertices (to find front-facing triangles)
    faces : (F, 3)
    color : (3,) uint8
    """
    a = camera_points[faces[:, 0]]
    normal = face_cross_products(camera_points, faces)
    front = np.einsum("ij,ij->i", normal, -a) > 0  # towards the camera at the origin
    tri = faces[front]
    edges = np.unique(np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]],
                                              tri[:, [2, 0]]]), axis=1), axis=0)
    s = np.linspace(0.0, 1.0, EDGE_SAMPLES)[None, :, None]
    pts = pixels[edges[:, 0], None] * (1 - s) + pixels[edges[:, 1], None] * s
    _stamp(image, pts.reshape(-1, 2), color, radius=0)


def _stamp(image: np.ndarray, points: np.ndarray, color: np.ndarray, radius: int) -> None:
    h, w = image.shape[:2]
    xy = np.round(points).astype(np.int64)
    offsets = [(dx, dy) for dx in range(-radius, radius + 1) for dy in range(-radius, radius + 1)]
    for dx, dy in offsets:  # at most 9 shifts of the whole point set
        x, y = xy[:, 0] + dx, xy[:, 1] + dy
        ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        image[y[ok], x[ok]] = color


def write_preview(result, model: FaceModel, path: str | PathLike, *,
                  progress: Callable[[str, int, int], None] | None = None) -> None:
    """Decode the video again and write the overlay of every frame to ``path`` (MP4)."""
    from facefit.video.source import import_av, open_video

    av = import_av()
    source = open_video(result.video["path"],
                        fps=None if result.video["kind"] == "video" else result.video["fps"])
    faces, _ = face_edges(model)
    names = list(model.expression_names)
    order = [names.index(n) for n in result.expression_names]
    identity = result.identity
    neutral = model.instance(identity)
    jac = model.expression_jacobian(identity)  # (N, 3, n_ex), constant for fixed identity
    fitted = result.fitted
    rotations = Rotation.from_rotvec(result.rotvecs).as_matrix()
    width, height = source.width + source.width % 2, source.height + source.height % 2
    container = av.open(str(path), mode="w", format="mp4")
    try:
        rate = max(1, round(result.video["fps"]))
        stream = container.add_stream("libx264" if "libx264" in av.codecs_available
                                      else "mpeg4", rate=rate)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        if stream.codec_context.name == "libx264":
            stream.options = {"crf": "23", "preset": "veryfast"}
        n = len(result.frames)
        for k, _, rgb in source.frames():
            if k >= n:
                break
            image = np.zeros((height, width, 3), np.uint8)
            image[:rgb.shape[0], :rgb.shape[1]] = rgb
            psi = np.zeros(len(names))
            psi[order] = result.expressions[k]
            verts = neutral + jac @ psi
            cam = verts @ rotations[k].T + result.translations[k]
            if np.all(cam[:, 2] < 0):
                pixels = result.camera.project(cam)
                draw_mesh(image, pixels, cam, faces, FIT_COLOR if fitted[k] else LOST_COLOR)
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            for packet in stream.encode(frame):
                container.mux(packet)
            if progress:
                progress("preview", k + 1, n)
        for packet in stream.encode():
            container.mux(packet)
    finally:
        container.close()
