"""A small, fast software renderer for meshes, heat maps and landmarks, plus PNG helpers.

- :mod:`facefit.render.camera`: orthographic cameras, the named views and their conventions
  (model axes: +Y up, the face looks along +Z, +X is the subject's left);
- :mod:`facefit.render.rasterizer`: the vectorised z-buffered rasteriser and its shading
  (:func:`render`, :func:`render_mesh`);
- :mod:`facefit.render.images`: colour bars, side-by-side montages and PNG files.

The renderer draws the pictures of the reports (:mod:`facefit.output`) and the grey views
of scans that MediaPipe looks at (:mod:`facefit.video.scan_landmarks`); the fitting core
reaches it only through the latter, when it checks a fit by automatic landmarks
(:mod:`facefit.fitting.guidance`).
"""

from __future__ import annotations

from facefit.render.camera import VIEWS, Camera, camera_for, view_rotation
from facefit.render.images import colorbar, hstack_images, png_bytes, save_png
from facefit.render.rasterizer import DEFAULT_LIGHT, Rendering, render, render_mesh

__all__ = [
    "DEFAULT_LIGHT",
    "VIEWS",
    "Camera",
    "Rendering",
    "camera_for",
    "colorbar",
    "hstack_images",
    "png_bytes",
    "render",
    "render_mesh",
    "save_png",
    "view_rotation",
]
