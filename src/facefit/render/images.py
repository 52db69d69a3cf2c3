"""Pictures around the renderer: a colour-bar strip, side-by-side montages, PNG encoding."""

from __future__ import annotations

import functools
import io
import logging
from collections.abc import Sequence
from os import PathLike

import numpy as np

from facefit._atomic import atomic_path
from facefit.errors import InvalidInputError
from facefit.render._checks import _color, _colormap, _image, _image_size

__all__ = ["colorbar", "hstack_images", "png_bytes", "save_png"]

log = logging.getLogger(__name__)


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
    width, height = _image_size(width, height)
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmin < vmax):
        raise InvalidInputError(f"colorbar needs finite vmin < vmax, got {vmin}, {vmax}")
    if extend not in ("neither", "min", "max", "both"):
        raise InvalidInputError(f"extend must be neither/min/max/both, got {extend!r}")
    swatch = tuple(float(c) for c in _color(nan_color, "nan_color"))
    # A report draws the same few strips many times (one per heat map, 0.13 s each).
    return _colorbar(float(vmin), float(vmax), cmap, label, height, width, extend, nan_label,
                     swatch).copy()


@functools.lru_cache(maxsize=32)
def _colorbar(vmin: float, vmax: float, cmap, label: str, height: int, width: int,
              extend: str, nan_label: str | None, nan_color: tuple[float, ...]) -> np.ndarray:
    """:func:`colorbar` on checked arguments (read-only result: callers get copies)."""
    # Imported here: matplotlib's text machinery is only needed for this strip.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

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
        swatch.set_facecolor(nan_color)
        swatch.set_xticks([])
        swatch.set_yticks([])
        fig.text(0.34, 0.045, nan_label, fontsize=8, va="center")
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    strip = np.ascontiguousarray(rgba[:height, :width, :3])
    strip.flags.writeable = False
    return strip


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
