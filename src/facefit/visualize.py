"""A small, fast software renderer for meshes, heat maps and landmarks, plus PNG helpers.

The renderer is an orthographic, z-buffered rasteriser written entirely in vectorised numpy:
each triangle's pixel bounding box is expanded into candidate pixels (``np.repeat`` and index
arithmetic, processed in chunks of bounded memory), an edge-function test keeps the pixel
centres inside the triangle, and ``np.minimum.at`` over a packed ``(depth, face)`` integer key
resolves visibility. Shading (Lambert plus ambient from smooth per-vertex normals) and scalar
colouring are then evaluated once per covered pixel.

Conventions (model axes: +Y up, the face looks along +Z, +X is the subject's left):

- ``"front"`` puts the camera on +Z looking along -Z with +Y up, so the subject's left (+X)
  appears on the image right, as in a photograph of the person;
- ``"left"`` / ``"right"`` put the camera on the subject's left (+X) / right (-X) side;
- ``"top"`` looks down along -Y with the face (+Z) towards the image bottom;
- ``(azimuth_deg, elevation_deg)`` rotates the camera about +Y from +Z towards +X, then
  raises it towards +Y: ``"front" = (0, 0)``, ``"left" = (90, 0)``, ``"top" = (0, 90)``.
"""

from __future__ import annotations

import io
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from os import PathLike

import numpy as np

from facefit._atomic import atomic_path
from facefit.errors import InvalidInputError

__all__ = [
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
]

log = logging.getLogger(__name__)

VIEWS: dict[str, tuple[float, float]] = {
    "front": (0.0, 0.0),
    "back": (180.0, 0.0),
    "left": (90.0, 0.0),
    "right": (-90.0, 0.0),
    "top": (0.0, 90.0),
    "bottom": (0.0, -90.0),
}

# Light direction in camera coordinates (x right, y up, z towards the viewer): a key light
# from the upper left of the camera gives faces readable relief without hiding colours.
DEFAULT_LIGHT = (-0.35, 0.45, 1.0)

# Candidate pixels expanded at once; bounds the rasteriser's temporary memory (~60 MB).
_CHUNK_CANDIDATES = 1 << 20
# Depth is packed into the upper 31 bits of an int64 key, the face id into the lower 32.
_DEPTH_LEVELS = (1 << 31) - 1
_FACE_BITS = 32
# Pixel centres this far outside a triangle (in barycentric units) still count as inside,
# so that a centre lying exactly on a shared edge is never lost to float32 rounding.
_INSIDE_EPS = 1e-5
_MAX_SIZE = 16384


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


@dataclass(frozen=True)
class Rendering:
    """A rendered picture with its per-pixel buffers.

    Attributes
    ----------
    image : (H, W, 3) uint8
        The picture.
    depth : (H, W) float64
        Depth of the visible surface along the viewing direction (mesh units, smaller is
        nearer); ``inf`` where no triangle covers the pixel centre.
    face_index : (H, W) int64
        Visible triangle per pixel, ``-1`` on the background.
    camera : Camera
        The camera used.
    """

    image: np.ndarray
    depth: np.ndarray
    face_index: np.ndarray
    camera: Camera

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels covered by the mesh."""
        return self.face_index >= 0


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


def render(vertices: np.ndarray, faces: np.ndarray, *, scalars: np.ndarray | None = None,
           cmap: str = "magma", vmin: float | None = None, vmax: float | None = None,
           color: Sequence[float] = (0.8, 0.8, 0.8),
           nan_color: Sequence[float] = (0.62, 0.62, 0.62),
           points: np.ndarray | None = None, point_color: Sequence[float] | np.ndarray = (
               0.1, 0.75, 1.0), point_radius: int = 3,
           view: str | tuple[float, float] = "front", up: Sequence[float] = (0.0, 1.0, 0.0),
           width: int = 480, height: int = 480,
           background: Sequence[float] = (1.0, 1.0, 1.0),
           light: Sequence[float] = DEFAULT_LIGHT, ambient: float = 0.3,
           smooth: bool = True, camera: Camera | None = None) -> Rendering:
    """Render a triangle mesh, optionally coloured by per-vertex scalars, with points.

    Parameters
    ----------
    vertices : (N, 3) float
        Vertex positions (mesh units, e.g. mm).
    faces : (F, 3) int
        Triangles; winding only matters for which side a face's normal points to
        (both sides are lit).
    scalars : (N,) float, optional
        Per-vertex values mapped through ``cmap`` between ``vmin`` and ``vmax`` (clipped);
        NaN marks "no data" and is drawn in ``nan_color``.
    cmap : str
        Any matplotlib colormap name.
    vmin, vmax : float, optional
        Colour range; default the finite range of ``scalars``.
    color : (3,) float in [0, 1]
        Surface colour when ``scalars`` is None.
    nan_color : (3,) float in [0, 1]
        Surface colour where a pixel's dominant vertex has a NaN scalar.
    points : (P, 3) float, optional
        Points drawn as dots (e.g. landmarks); points hidden behind the surface are not
        drawn.
    point_color : (3,) or (P, 3) float in [0, 1]
        Dot colour(s); every dot gets a dark outline.
    point_radius : int
        Dot radius in pixels.
    view, up
        Viewing direction, see :func:`view_rotation` and the module docstring.
    width, height : int
        Image size in pixels.
    background : (3,) float in [0, 1]
        Background colour.
    light : (3,) float
        Direction towards the light in camera coordinates (x right, y up, z towards the
        viewer).
    ambient : float in [0, 1]
        Ambient share of the shading: intensity = ambient + (1 - ambient) * max(0, n . l).
    smooth : bool
        Interpolate area-weighted vertex normals (True) or shade each triangle flat.
    camera : Camera, optional
        Use this camera instead of one fitted (by :func:`camera_for`) to the bounds of the
        vertices that the triangles use, from ``view``, ``up``, ``width`` and ``height``.

    Returns
    -------
    Rendering
        The image and its depth / face-index buffers.
    """
    vertices = _points(vertices, "vertices", allow_empty=False)
    faces = _faces(faces, len(vertices))
    if camera is None:
        camera = camera_for(vertices, faces=faces, view=view, up=up, width=width,
                            height=height)
    background_rgb = _color(background, "background")
    light_dir = _vector3(light, "light")
    if np.linalg.norm(light_dir) == 0:
        raise InvalidInputError("light must be a non-zero direction")
    light_dir = light_dir / np.linalg.norm(light_dir)
    if not 0.0 <= ambient <= 1.0:
        raise InvalidInputError(f"ambient must be in [0, 1], got {ambient}")
    if scalars is not None:
        scalars = np.asarray(scalars, dtype=np.float64)
        if scalars.shape != (len(vertices),):
            raise InvalidInputError(f"scalars must have shape (N,) = ({len(vertices)},), "
                                    f"got {scalars.shape}")
        colormap = _colormap(cmap)
        vmin, vmax = _value_range(scalars, vmin, vmax)
    else:
        base_rgb = _color(color, "color")
    nan_rgb = _color(nan_color, "nan_color")

    w, h = camera.width, camera.height
    xy, depth_v = camera.project(vertices)
    face_of_pixel, covered, bary, pixel_depth = _rasterize(xy, depth_v, faces, w, h)
    f = face_of_pixel[covered]
    depth = np.full(w * h, np.inf)
    depth[covered] = pixel_depth

    corners = np.ascontiguousarray(faces.T)[:, f]  # (3, M) vertex ids per covered pixel
    intensity = _shading(vertices, faces, camera.rotation, f, corners, bary, light_dir,
                         ambient, smooth).astype(np.float32)
    if scalars is None:
        rgb = np.broadcast_to(base_rgb.astype(np.float32), (len(f), 3))
    else:
        values = _interpolate_scalars(scalars, corners, bary)
        # A lookup table of the colormap's own N levels, indexed as matplotlib does
        # (floor(t * N), top value included in the last level), without its per-call
        # overhead.
        lut = colormap(np.arange(colormap.N))[:, :3].astype(np.float32)
        t = np.nan_to_num((values - vmin) / (vmax - vmin))
        rgb = lut[np.clip(t * colormap.N, 0, colormap.N - 1).astype(np.int64)]
        rgb[np.isnan(values)] = nan_rgb
    image = np.empty((w * h, 3), dtype=np.uint8)
    image[:] = np.rint(background_rgb * 255.0).astype(np.uint8)
    shaded = rgb * intensity[:, None]
    shaded *= 255.0
    shaded += 0.5  # round half up; values are in [0, 255.5]
    image[covered] = shaded.astype(np.uint8)
    image = image.reshape(h, w, 3)
    depth = depth.reshape(h, w)
    if points is not None:
        _draw_points(image, depth, camera, points, point_color, point_radius)
    return Rendering(image, depth, face_of_pixel.reshape(h, w), camera)


def render_mesh(vertices: np.ndarray, faces: np.ndarray, **options) -> np.ndarray:
    """Render a mesh to an RGB picture; :func:`render` without the buffers.

    Parameters
    ----------
    vertices : (N, 3) float
        Vertex positions (mesh units).
    faces : (F, 3) int
        Triangles.
    **options
        Keyword options of :func:`render` (``scalars``, ``cmap``, ``vmin``, ``vmax``,
        ``color``, ``points``, ``point_color``, ``view``, ``up``, ``width``, ``height``,
        ``background``, ...).

    Returns
    -------
    (H, W, 3) uint8
    """
    return render(vertices, faces, **options).image


def colorbar(vmin: float, vmax: float, *, cmap: str = "magma", label: str = "",
             height: int = 480, width: int = 110, extend: str = "neither",
             nan_label: str | None = None,
             nan_color: Sequence[float] = (0.62, 0.62, 0.62)) -> np.ndarray:
    """A vertical colour-bar strip with ticks and a label.

    Parameters
    ----------
    vmin, vmax : float
        Value range (``vmin < vmax``).
    cmap : str
        Matplotlib colormap name.
    label : str
        Axis label, e.g. ``"distance to scan (mm)"``.
    height, width : int
        Strip size in pixels.
    extend : {"neither", "min", "max", "both"}
        Draw arrow ends for values clipped below ``vmin`` / above ``vmax``.
    nan_label : str, optional
        When given, a swatch of ``nan_color`` with this text is added under the bar.
    nan_color : (3,) float in [0, 1]
        Colour of that swatch.

    Returns
    -------
    (height, width, 3) uint8
    """
    # Imported here: matplotlib's text machinery is only needed for this strip.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    width, height = _image_size(width, height)
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmin < vmax):
        raise InvalidInputError(f"colorbar needs finite vmin < vmax, got {vmin}, {vmax}")
    if extend not in ("neither", "min", "max", "both"):
        raise InvalidInputError(f"extend must be neither/min/max/both, got {extend!r}")
    dpi = 100
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor="white")
    FigureCanvasAgg(fig)
    bottom = 0.06 + (0.07 if nan_label else 0.0)
    ax = fig.add_axes((0.1, bottom, 0.2, 0.94 - bottom - 0.03))
    mappable = ScalarMappable(norm=Normalize(vmin, vmax), cmap=_colormap(cmap))
    bar = fig.colorbar(mappable, cax=ax, extend=extend)
    bar.ax.tick_params(labelsize=8)
    if label:
        bar.set_label(label, fontsize=9)
    if nan_label:
        swatch = fig.add_axes((0.1, 0.025, 0.2, 0.04))
        swatch.set_facecolor(tuple(_color(nan_color, "nan_color")))
        swatch.set_xticks([])
        swatch.set_yticks([])
        fig.text(0.34, 0.045, nan_label, fontsize=8, va="center")
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[:height, :width, :3])


def hstack_images(images: Sequence[np.ndarray], *, pad: int = 8,
                  background: Sequence[int] = (255, 255, 255)) -> np.ndarray:
    """Place pictures side by side, vertically centred, with ``pad`` pixels between them.

    Parameters
    ----------
    images : sequence of (H_i, W_i, 3) uint8
        Pictures to join.
    pad : int
        Gap in pixels.
    background : (3,) int in [0, 255]
        Fill colour of gaps and of the space above/below shorter pictures.

    Returns
    -------
    (max H_i, sum W_i + pad * (n - 1), 3) uint8
    """
    images = [_image(im) for im in images]
    if not images:
        raise InvalidInputError("hstack_images needs at least one image")
    if pad < 0:
        raise InvalidInputError(f"pad must be >= 0, got {pad}")
    fill = np.asarray(background, dtype=np.int64)
    if fill.shape != (3,) or (fill < 0).any() or (fill > 255).any():
        raise InvalidInputError(f"background must be 3 integers in [0, 255], got {background}")
    height = max(im.shape[0] for im in images)
    total = sum(im.shape[1] for im in images) + pad * (len(images) - 1)
    out = np.empty((height, total, 3), dtype=np.uint8)
    out[:] = fill.astype(np.uint8)
    x = 0
    for im in images:  # a handful of pictures, not mesh elements
        y = (height - im.shape[0]) // 2
        out[y:y + im.shape[0], x:x + im.shape[1]] = im[..., :3]
        x += im.shape[1] + pad
    return out


def png_bytes(image: np.ndarray) -> bytes:
    """Encode a picture as PNG.

    Parameters
    ----------
    image : (H, W, 3) or (H, W, 4) uint8
        RGB(A) picture.

    Returns
    -------
    bytes
        The PNG file's contents.
    """
    # Pillow is a hard dependency of matplotlib, so it is always installed with facefit.
    from PIL import Image

    image = _image(image)
    buffer = io.BytesIO()
    Image.fromarray(image).save(buffer, format="PNG")
    return buffer.getvalue()


def save_png(image: np.ndarray, path: str | PathLike) -> None:
    """Write a picture to a PNG file atomically (no partial file on failure).

    Parameters
    ----------
    image : (H, W, 3) or (H, W, 4) uint8
        RGB(A) picture.
    path : str or PathLike
        Destination file; its folder is created when missing.
    """
    data = png_bytes(image)
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    log.debug("wrote %s (%d bytes)", path, len(data))


# --------------------------------------------------------------------------- internals


def _rasterize(xy: np.ndarray, depth: np.ndarray, faces: np.ndarray, width: int,
               height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Nearest triangle per pixel centre, with barycentrics and depth there.

    Parameters
    ----------
    xy : (N, 2) float64
        Projected vertices in pixel coordinates.
    depth : (N,) float64
        Vertex depths (smaller is nearer).
    faces : (F, 3) int64
        Triangles.
    width, height : int
        Image size.

    Returns
    -------
    face_of_pixel : (H * W,) int64
        Nearest triangle covering each pixel centre, -1 where none does.
    covered : (M,) int64
        Flat indices of the covered pixels.
    bary : (3, M) float64
        Barycentric coordinates of those pixel centres in their triangle.
    pixel_depth : (M,) float64
        Depth of the surface at those pixel centres.
    """
    face_of_pixel = np.full(width * height, -1, dtype=np.int64)
    nothing = (face_of_pixel, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0))
    if len(faces) == 0:
        return nothing
    if len(faces) >= 1 << _FACE_BITS:
        raise InvalidInputError(f"at most 2**{_FACE_BITS} triangles can be rendered")
    # (3, F) layouts keep the per-corner reductions contiguous.
    tx = xy[:, 0][faces.T]
    ty = xy[:, 1][faces.T]
    # Pixel centres (c + 0.5, r + 0.5) inside each triangle's bounding box; most triangles of
    # a dense mesh contain none and are dropped before any further work.
    c_lo = np.ceil(np.minimum(np.minimum(tx[0], tx[1]), tx[2]) - 0.5).clip(0, width)
    c_hi = np.floor(np.maximum(np.maximum(tx[0], tx[1]), tx[2]) - 0.5).clip(-1, width - 1)
    r_lo = np.ceil(np.minimum(np.minimum(ty[0], ty[1]), ty[2]) - 0.5).clip(0, height)
    r_hi = np.floor(np.maximum(np.maximum(ty[0], ty[1]), ty[2]) - 0.5).clip(-1, height - 1)
    box_w = (c_hi - c_lo + 1).astype(np.int64)
    box_h = (r_hi - r_lo + 1).astype(np.int64)
    tri = np.flatnonzero((box_w > 0) & (box_h > 0))
    x0, y0 = tx[0, tri], ty[0, tri]
    ex1, ey1 = tx[1, tri] - x0, ty[1, tri] - y0
    ex2, ey2 = tx[2, tri] - x0, ty[2, tri] - y0
    area2 = ex1 * ey2 - ex2 * ey1
    # Edge-on triangles (projected area below 1e-9 px^2) cover no pixel centre robustly.
    keep = np.abs(area2) > 1e-9
    tri, x0, y0, ex1, ey1, ex2, ey2, area2 = (
        a[keep] for a in (tri, x0, y0, ex1, ey1, ex2, ey2, area2))
    if len(tri) == 0:
        return nothing
    box_w, box_h = box_w[tri], box_h[tri]
    c_lo = c_lo[tri].astype(np.int64)
    r_lo = r_lo[tri].astype(np.int64)
    tz = depth[faces[tri].T]
    # Affine maps of pixel coordinates, as (step per column, step per row) and the value at
    # the box's first pixel centre; small offsets from there keep the sums accurate.
    #   b1 = ((x - x0) ey2 - ex2 (y - y0)) / A,  b2 = (ex1 (y - y0) - (x - x0) ey1) / A
    inv = 1.0 / area2
    b1_col, b1_row = ey2 * inv, -ex2 * inv
    b2_col, b2_row = -ey1 * inv, ex1 * inv
    dx, dy = c_lo + 0.5 - x0, r_lo + 0.5 - y0
    b1_first = b1_col * dx + b1_row * dy
    b2_first = b2_col * dx + b2_row * dy
    dz1, dz2 = tz[1] - tz[0], tz[2] - tz[0]
    z_col, z_row = dz1 * b1_col + dz2 * b2_col, dz1 * b1_row + dz2 * b2_row
    z_first = tz[0] + dz1 * b1_first + dz2 * b2_first

    # Depth quantised over the scene's depth range, packed above the triangle's slot so that
    # one integer minimum picks the nearest surface (ties go to the lower slot).
    z_lo = float(tz.min())
    z_scale = _DEPTH_LEVELS / max(float(tz.max()) - z_lo, 1e-12)
    zq_first, zq_col, zq_row = (z_first - z_lo) * z_scale, z_col * z_scale, z_row * z_scale
    pixel_first = r_lo * width + c_lo
    keys = np.full(width * height, np.iinfo(np.int64).max, dtype=np.int64)
    # float32 halves the memory traffic of the dense blocks; values are O(1) near the box,
    # so the rounding (~1e-7) stays far below the edge tolerance.
    first32 = np.stack([b1_first, b2_first], axis=1).astype(np.float32)
    step32 = np.stack([b1_col, b1_row, b2_col, b2_row], axis=1).astype(np.float32)

    # Triangles are grouped by their box size rounded up to powers of two, so that each
    # group evaluates a dense (T, h, w) block by broadcasting instead of gathering
    # per-candidate coefficients; the padding costs less than the gathers it saves.
    log_w = np.ceil(np.log2(box_w)).astype(np.int64)
    log_h = np.ceil(np.log2(box_h)).astype(np.int64)
    group = log_h * 64 + log_w
    order = np.argsort(group, kind="stable")
    group_ids, group_starts = np.unique(group[order], return_index=True)
    group_ends = np.append(group_starts[1:], len(order))
    for gid, g_start, g_end in zip(group_ids, group_starts, group_ends, strict=True):
        lw, lh = int(gid % 64), int(gid // 64)
        bw, bh = 1 << lw, 1 << lh
        step = max(1, _CHUNK_CANDIDATES // (bw * bh))
        dc = np.arange(bw, dtype=np.float32)[None, None, :]
        dr = np.arange(bh, dtype=np.float32)[None, :, None]
        for start in range(g_start, g_end, step):  # chunks of a group, not triangles
            sel = order[start:min(start + step, g_end)]
            c = step32[sel][:, :, None, None]
            f0 = first32[sel][:, :, None, None]
            b1 = f0[:, 0] + c[:, 0] * dc + c[:, 1] * dr
            b2 = f0[:, 1] + c[:, 2] * dc + c[:, 3] * dr
            inside = b1 >= -_INSIDE_EPS
            inside &= b2 >= -_INSIDE_EPS
            b1 += b2
            inside &= b1 <= 1.0 + _INSIDE_EPS
            if bw > 1:
                inside &= dc < box_w[sel][:, None, None]
            if bh > 1:
                inside &= dr < box_h[sel][:, None, None]
            flat = np.flatnonzero(inside)
            s = sel[flat >> (lw + lh)]
            r = (flat >> lw) & (bh - 1)
            col = flat & (bw - 1)
            zq = zq_first[s] + zq_col[s] * col + zq_row[s] * r
            key = (np.clip(zq, 0, _DEPTH_LEVELS).astype(np.int64) << _FACE_BITS) | s
            np.minimum.at(keys, pixel_first[s] + r * width + col, key)

    covered = np.flatnonzero(keys != np.iinfo(np.int64).max)
    s = keys[covered] & ((1 << _FACE_BITS) - 1)
    face_of_pixel[covered] = tri[s]
    # Exact float64 evaluation for the winners only.
    dc = covered % width - c_lo[s]
    dr = covered // width - r_lo[s]
    b1 = b1_first[s] + b1_col[s] * dc + b1_row[s] * dr
    b2 = b2_first[s] + b2_col[s] * dc + b2_row[s] * dr
    pixel_depth = z_first[s] + z_col[s] * dc + z_row[s] * dr
    # Centres within the edge tolerance outside the triangle are pulled onto it.
    np.clip(b1, 0.0, 1.0, out=b1)
    np.clip(b2, 0.0, 1.0 - b1, out=b2)
    bary = np.stack([1.0 - b1 - b2, b1, b2])
    return face_of_pixel, covered, bary, pixel_depth


def _shading(vertices: np.ndarray, faces: np.ndarray, rotation: np.ndarray, f: np.ndarray,
             corners: np.ndarray, bary: np.ndarray, light: np.ndarray, ambient: float,
             smooth: bool) -> np.ndarray:
    """Lambert + ambient intensity per covered pixel, lit on both sides.

    ``f`` (M,) are the pixels' triangles, ``corners`` (3, M) their vertex ids and ``bary``
    (3, M) the barycentric weights of those vertices.
    """
    if len(f) == 0:
        return np.zeros(0)
    # Normals are rotated into the camera frame per vertex / face, before the (many more)
    # pixels see them; column arrays avoid numpy's slow small-matrix products.
    cam = _to_camera(vertices, rotation)
    tri = cam[:, faces.T]  # (3 coordinates, 3 corners, F)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    face_normals = np.stack([e1[1] * e2[2] - e1[2] * e2[1],
                             e1[2] * e2[0] - e1[0] * e2[2],
                             e1[0] * e2[1] - e1[1] * e2[0]])  # (3, F), 2 * area * n
    # Flip by the triangle's facing so back faces of open meshes (seen from behind) are lit.
    facing = np.where(face_normals[2, f] < 0, -1.0, 1.0)
    if smooth:
        ids = faces.ravel()
        vertex_normals = np.stack([
            np.bincount(ids, weights=np.repeat(face_normals[i], 3), minlength=len(vertices))
            for i in range(3)])
        vertex_normals /= np.maximum(np.sqrt((vertex_normals ** 2).sum(axis=0)), 1e-300)
        normals = (vertex_normals[:, corners[0]] * bary[0]
                   + vertex_normals[:, corners[1]] * bary[1]
                   + vertex_normals[:, corners[2]] * bary[2])
    else:
        normals = face_normals[:, f]
    lit = light[0] * normals[0] + light[1] * normals[1] + light[2] * normals[2]
    lit *= facing / np.maximum(np.sqrt((normals ** 2).sum(axis=0)), 1e-300)
    return ambient + (1.0 - ambient) * np.clip(lit, 0.0, 1.0)


def _interpolate_scalars(scalars: np.ndarray, corners: np.ndarray, bary: np.ndarray
                         ) -> np.ndarray:
    """Barycentric interpolation over the finite corners; NaN where the nearest is NaN."""
    values = scalars[corners]  # (3, M)
    finite = np.isfinite(values)
    if finite.all():
        return values[0] * bary[0] + values[1] * bary[1] + values[2] * bary[2]
    weights = bary * finite
    total = weights.sum(axis=0)
    out = (weights * np.where(finite, values, 0.0)).sum(axis=0) / np.where(total > 0, total, 1)
    nearest = np.argmax(bary, axis=0)
    out[~finite[nearest, np.arange(values.shape[1])] | (total <= 0)] = np.nan
    return out


def _draw_points(image: np.ndarray, depth: np.ndarray, camera: Camera, points: np.ndarray,
                 point_color, radius: int) -> None:
    """Draw visible points as outlined dots into ``image`` in place."""
    points = _points(points, "points", allow_empty=True)
    colors = np.asarray(point_color, dtype=np.float64)
    if colors.shape == (3,):
        colors = np.broadcast_to(colors, (len(points), 3))
    if colors.shape != (len(points), 3) or not np.isfinite(colors).all() or (
            colors < 0).any() or (colors > 1).any():
        raise InvalidInputError(f"point_color must be (3,) or (P, 3) = ({len(points)}, 3) "
                                f"values in [0, 1], got shape {np.shape(point_color)}")
    if not isinstance(radius, int | np.integer) or not 0 <= radius <= 64:
        raise InvalidInputError(f"point_radius must be an integer in [0, 64], got {radius!r}")
    if len(points) == 0:
        return
    h, w = depth.shape
    xy, z = camera.project(points)
    col = np.floor(xy[:, 0]).astype(np.int64)
    row = np.floor(xy[:, 1]).astype(np.int64)
    on_image = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    # A point on a steep surface sits between pixel centres of different depth, so test
    # against the farthest covered depth in its 3x3 neighbourhood (plus one pixel's worth);
    # points over the background are always visible.
    r = np.clip(row, 0, h - 1)
    c = np.clip(col, 0, w - 1)
    padded = np.pad(depth, 1, constant_values=np.inf)
    around = np.stack([padded[r + 1 + dr, c + 1 + dc] for dr in (-1, 0, 1) for dc in (-1, 0, 1)])
    farthest = np.where(np.isfinite(around), around, -np.inf).max(axis=0)
    tolerance = 1.0 / camera.pixels_per_unit
    visible = on_image & (~np.isfinite(depth[r, c]) | (z <= farthest + tolerance))
    if not visible.any():
        return
    row, col, colors = row[visible], col[visible], colors[visible]
    outline = radius + 1
    dr, dc = np.mgrid[-outline:outline + 1, -outline:outline + 1]
    dist2 = (dr * dr + dc * dc).ravel()
    dr, dc = dr.ravel(), dc.ravel()
    rgb8 = np.rint(colors * 255).astype(np.uint8)
    for ring, fill in ((dist2 <= outline * outline + outline, None),
                       (dist2 <= radius * radius + radius, rgb8)):
        rr = row[:, None] + dr[ring]
        cc = col[:, None] + dc[ring]
        ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        if fill is None:
            image[rr[ok], cc[ok]] = (20, 20, 20)
        else:
            image[rr[ok], cc[ok]] = np.broadcast_to(fill[:, None, :], (*rr.shape, 3))[ok]


def _to_camera(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(P, 3) world vectors -> (3, P) camera coordinates (columns beat tiny matmuls here)."""
    x, y, z = points.T
    return np.stack([r[0] * x + r[1] * y + r[2] * z for r in rotation])


def _colormap(name: str):
    import matplotlib

    try:
        return matplotlib.colormaps[name]
    except (KeyError, TypeError):
        raise InvalidInputError(f"unknown matplotlib colormap {name!r}") from None


def _value_range(scalars: np.ndarray, vmin: float | None, vmax: float | None
                 ) -> tuple[float, float]:
    finite = scalars[np.isfinite(scalars)]
    lo = float(finite.min()) if vmin is None and len(finite) else vmin
    hi = float(finite.max()) if vmax is None and len(finite) else vmax
    lo = 0.0 if lo is None else float(lo)
    hi = 1.0 if hi is None else float(hi)
    if not (np.isfinite(lo) and np.isfinite(hi)) or hi < lo:
        raise InvalidInputError(f"need finite vmin <= vmax, got {lo}, {hi}")
    if hi == lo:  # a constant field: show it at the bottom of the colormap
        hi = lo + max(abs(lo), 1.0) * 1e-9
    return lo, hi


def _points(array, name: str, *, allow_empty: bool) -> np.ndarray:
    try:
        out = np.asarray(array, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a numeric (N, 3) array") from None
    if out.ndim != 2 or out.shape[1] != 3:
        raise InvalidInputError(f"{name} must have shape (N, 3), got {out.shape}")
    if not allow_empty and len(out) == 0:
        raise InvalidInputError(f"{name} is empty")
    if not np.isfinite(out).all():
        raise InvalidInputError(f"{name} contains NaN or infinite coordinates")
    return out


def _faces(faces, n_vertices: int) -> np.ndarray:
    out = np.asarray(faces)
    if out.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if out.ndim != 2 or out.shape[1] != 3 or not np.issubdtype(out.dtype, np.integer):
        raise InvalidInputError(f"faces must be an (F, 3) integer array, got {out.shape} "
                                f"{out.dtype}")
    out = out.astype(np.int64, copy=False)
    if out.min() < 0 or out.max() >= n_vertices:
        raise InvalidInputError(f"face indices must be in [0, {n_vertices}), got "
                                f"[{out.min()}, {out.max()}]")
    return out


def _vector3(value, name: str) -> np.ndarray:
    out = np.asarray(value, dtype=np.float64)
    if out.shape != (3,) or not np.isfinite(out).all():
        raise InvalidInputError(f"{name} must be 3 finite numbers, got {value!r}")
    return out


def _color(value, name: str) -> np.ndarray:
    out = _vector3(value, name)
    if (out < 0).any() or (out > 1).any():
        raise InvalidInputError(f"{name} must be an RGB triple in [0, 1], got {value!r}")
    return out


def _image_size(width, height) -> tuple[int, int]:
    for name, v in (("width", width), ("height", height)):
        if not isinstance(v, int | np.integer) or not 1 <= v <= _MAX_SIZE:
            raise InvalidInputError(f"{name} must be an integer in [1, {_MAX_SIZE}], got {v!r}")
    return int(width), int(height)


def _image(image) -> np.ndarray:
    out = np.asarray(image)
    if out.dtype != np.uint8 or out.ndim != 3 or out.shape[2] not in (3, 4) or 0 in out.shape:
        raise InvalidInputError(f"expected an (H, W, 3) or (H, W, 4) uint8 image, got "
                                f"{out.shape} {out.dtype}")
    return np.ascontiguousarray(out)
