"""An orthographic, z-buffered rasteriser written entirely in vectorised numpy.

Each triangle's pixel bounding box is expanded into candidate pixels (``np.repeat`` and index
arithmetic, processed in chunks of bounded memory), an edge-function test keeps the pixel
centres inside the triangle, and ``np.minimum.at`` over a packed ``(depth, face)`` integer key
resolves visibility. Shading (Lambert plus ambient from smooth per-vertex normals) and scalar
colouring are then evaluated once per covered pixel.

The views and cameras are those of :mod:`facefit.render.camera`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from facefit.errors import InvalidInputError
from facefit.geometry.mesh import face_cross_products
from facefit.render._checks import _color, _colormap, _faces, _points, _vector3
from facefit.render.camera import Camera, _to_camera, camera_for

__all__ = ["DEFAULT_LIGHT", "Rendering", "render", "render_mesh"]

log = logging.getLogger(__name__)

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
    # The mesh's face cross products (2 * area * n), rotated into the camera frame per face,
    # before the (many more) pixels see them; column arrays avoid numpy's slow small-matrix
    # products.
    face_normals = _to_camera(face_cross_products(vertices, faces), rotation)  # (3, F)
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
