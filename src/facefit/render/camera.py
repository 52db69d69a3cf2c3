"""Orthographic cameras: named views, framing a mesh, projecting points.

Conventions (model axes: +Y up, the face looks along +Z, +X is the subject's left):

- ``"front"`` puts the camera on +Z looking along -Z with +Y up, so the subject's left (+X)
  appears on the image right, as in a photograph of the person;
- ``"left"`` / ``"right"`` put the camera on the subject's left (+X) / right (-X) side;
- ``"top"`` looks down along -Y with the face (+Z) towards the image bottom;
- ``(azimuth_deg, elevation_deg)`` rotates the camera about +Y from +Z towards +X, then
  raises it towards +Y: ``"front" = (0, 0)``, ``"left" = (90, 0)``, ``"top" = (0, 90)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from facefit.errors import InvalidInputError
from facefit.render._checks import _faces, _image_size, _points, _vector3

__all__ = ["VIEWS", "Camera", "camera_for", "view_rotation"]

VIEWS: dict[str, tuple[float, float]] = {
    "front": (0.0, 0.0),
    "back": (180.0, 0.0),
    "left": (90.0, 0.0),
    "right": (-90.0, 0.0),
    "top": (0.0, 90.0),
    "bottom": (0.0, -90.0),
}


@dataclass(frozen=True)
class Camera:
    """An orthographic camera.

    Attributes
    ----------
    rotation : (3, 3) float64
        Rows are the image right, image up and towards-the-viewer directions in world
        coordinates.
    center : (3,) float64
        World point imaged at the centre of the picture (mesh units).
    pixels_per_unit : float
        Image scale, pixels per mesh unit (pixels per mm for facefit meshes).
    width, height : int
        Image size in pixels.
    """

    rotation: np.ndarray
    center: np.ndarray
    pixels_per_unit: float
    width: int
    height: int

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixel coordinates.

        Parameters
        ----------
        points : (P, 3) float
            World points.

        Returns
        -------
        xy : (P, 2) float64
            Pixel coordinates, x to the right and y down; pixel ``(r, c)`` covers
            ``[c, c + 1) x [r, r + 1)``.
        depth : (P,) float64
            Distance along the viewing direction in mesh units; smaller is nearer.
        """
        cam = _to_camera(np.asarray(points, dtype=np.float64) - self.center, self.rotation)
        xy = np.empty((cam.shape[1], 2))
        xy[:, 0] = 0.5 * self.width + cam[0] * self.pixels_per_unit
        xy[:, 1] = 0.5 * self.height - cam[1] * self.pixels_per_unit
        return xy, -cam[2]


def view_rotation(view: str | tuple[float, float], up: Sequence[float] = (0.0, 1.0, 0.0)
                  ) -> np.ndarray:
    """Camera rotation for a named view or an ``(azimuth_deg, elevation_deg)`` pair.

    Parameters
    ----------
    view : str or (2,) float
        One of :data:`VIEWS` or ``(azimuth, elevation)`` in degrees (see the module doc).
    up : (3,) float
        World direction that should point up in the image; ignored (replaced by the limit
        of nearby elevations) when it is parallel to the viewing direction.

    Returns
    -------
    (3, 3) float64
        Rows: image right, image up, towards the viewer.
    """
    if isinstance(view, str):
        if view not in VIEWS:
            raise InvalidInputError(f"unknown view {view!r}; expected one of {sorted(VIEWS)} "
                                    "or an (azimuth_deg, elevation_deg) pair")
        azimuth, elevation = VIEWS[view]
    else:
        try:
            azimuth, elevation = (float(a) for a in view)
        except (TypeError, ValueError):
            raise InvalidInputError(f"view must be a name or (azimuth_deg, elevation_deg), "
                                    f"got {view!r}") from None
    up_vec = _vector3(up, "up")
    if not np.isfinite([azimuth, elevation]).all() or np.linalg.norm(up_vec) == 0:
        raise InvalidInputError(f"view {view!r} / up {up!r} must be finite and non-zero")
    az, el = np.radians(azimuth), np.radians(elevation)
    back = np.array([np.sin(az) * np.cos(el), np.sin(el), np.cos(az) * np.cos(el)])
    right = np.cross(up_vec / np.linalg.norm(up_vec), back)
    if np.linalg.norm(right) < 1e-6:
        # Looking straight along `up`: use the limit of elevations just short of it.
        right = np.array([np.cos(az), 0.0, -np.sin(az)])
        right -= (right @ back) * back
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(back, right), back])


def camera_for(vertices: np.ndarray, *, faces: np.ndarray | None = None,
               view: str | tuple[float, float] = "front",
               up: Sequence[float] = (0.0, 1.0, 0.0), width: int = 480, height: int = 480,
               margin: float = 0.05, center: Sequence[float] | None = None,
               extent: float | None = None) -> Camera:
    """Orthographic camera that fits ``vertices`` into the picture.

    Parameters
    ----------
    vertices : (N, 3) float
        Points to frame (mesh units).
    faces : (F, 3) int, optional
        When given (and not empty), only the vertices these triangles use are framed, so
        stray unreferenced vertices cannot shrink the picture.
    view, up
        See :func:`view_rotation`.
    width, height : int
        Image size in pixels.
    margin : float
        Free border on each side as a fraction of the image size.
    center : (3,) float, optional
        World point at the image centre; default the centre of the projected bounds.
    extent : float, optional
        Half the size of the region shown along the shorter image side (mesh units),
        margin included; default: fitted to the projected bounds.

    Returns
    -------
    Camera
    """
    width, height = _image_size(width, height)
    if not 0.0 <= margin < 0.5:
        raise InvalidInputError(f"margin must be in [0, 0.5), got {margin}")
    vertices = _points(vertices, "vertices", allow_empty=True)
    if faces is not None:
        faces = _faces(faces, len(vertices))
        if len(faces):
            used = np.zeros(len(vertices), dtype=bool)
            used[faces.ravel()] = True
            vertices = vertices[used]
    rotation = view_rotation(view, up)
    cam = _to_camera(vertices, rotation)
    if cam.shape[1]:
        lo, hi = cam.min(axis=1), cam.max(axis=1)
    else:
        lo, hi = np.full(3, -1.0), np.full(3, 1.0)
    if center is None:
        center_world = rotation.T @ (0.5 * (lo + hi))
        half = 0.5 * (hi - lo)
    else:
        center_world = _vector3(center, "center")
        c = rotation @ center_world
        half = np.maximum(np.abs(hi - c), np.abs(lo - c))
    if extent is None:
        size = 1.0 - 2.0 * margin
        scale = min(size * width / (2.0 * half[0]) if half[0] > 0 else np.inf,
                    size * height / (2.0 * half[1]) if half[1] > 0 else np.inf)
        if not np.isfinite(scale):  # a single point or empty mesh
            scale = size * min(width, height) / 2.0
    else:
        if not (np.isfinite(extent) and extent > 0):
            raise InvalidInputError(f"extent must be a positive number, got {extent}")
        scale = min(width, height) / (2.0 * float(extent))
    return Camera(rotation, center_world, float(scale), width, height)


def _to_camera(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(P, 3) world vectors -> (3, P) camera coordinates (columns beat tiny matmuls here)."""
    x, y, z = points.T
    return np.stack([r[0] * x + r[1] * y + r[2] * z for r in rotation])
