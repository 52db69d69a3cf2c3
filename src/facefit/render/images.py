"""Pictures around the renderer: a colour-bar strip, side-by-side montages, PNG encoding."""

from __future__ import annotations

import functools
import io
import logging
from collections.abc import Sequence
from os import PathLike
from pathlib import Path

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
    # A report draws the same few strips many times (one per heat map).
    return _colorbar(float(vmin), float(vmax), cmap, label, height, width, extend, nan_label,
                     swatch).copy()


def _rgb(colour) -> tuple[int, ...]:
    """Pillow's ``(r, g, b)`` in 0–255 of a colour with components in [0, 1]."""
    return tuple(np.rint(np.asarray(colour, dtype=np.float64)[:3] * 255).astype(int).tolist())


def _font(size: int):
    """matplotlib's DejaVu Sans at ``size`` pixels (Pillow's own font if it is missing)."""
    import matplotlib
    from PIL import ImageFont

    path = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    try:
        return ImageFont.truetype(str(path), size)
    except OSError:
        return ImageFont.load_default(size=size)


@functools.lru_cache(maxsize=32)
def _colorbar(vmin: float, vmax: float, cmap, label: str, height: int, width: int,
              extend: str, nan_label: str | None, nan_color: tuple[float, ...]) -> np.ndarray:
    """:func:`colorbar` on checked arguments (read-only result: callers get copies).

    Drawn with Pillow: matplotlib's figure machinery would take about 1 s to load, in every
    process that draws one (a report's forked workers); its tick locator is kept.
    """
    from matplotlib.ticker import MaxNLocator
    from PIL import Image, ImageDraw

    colours = _colormap(cmap)
    font = _font(max(8, round(height / 36)))
    left, right = round(0.1 * width), round(0.3 * width)
    top = round(0.03 * height)
    bottom = round((1.0 - 0.06 - (0.07 if nan_label else 0.0)) * height)
    tip = max(3, (right - left) // 2)           # an extended end's triangle
    y0 = top + (tip if extend in ("max", "both") else 0)
    y1 = bottom - (tip if extend in ("min", "both") else 0)
    # the body, top row = vmax, one colour per row sampled at the row's centre
    t = (y1 - np.arange(y0, y1) - 0.5) / (y1 - y0)
    pixels = np.full((height, width, 3), 255, dtype=np.uint8)
    pixels[y0:y1, left:right] = np.rint(colours(t)[:, None, :3] * 255).astype(np.uint8)
    image = Image.fromarray(pixels)
    draw = ImageDraw.Draw(image)
    ends = []
    if extend in ("max", "both"):
        ends.append(([(left, y0), (right - 1, y0), ((left + right - 1) / 2, top)], 1.0))
    if extend in ("min", "both"):
        ends.append(([(left, y1), (right - 1, y1), ((left + right - 1) / 2, bottom)], 0.0))
    for corners, end in ends:
        draw.polygon(corners, fill=_rgb(colours(end)[:3]),
                     outline="black")
    draw.rectangle((left, y0, right - 1, y1 - 1), outline="black")
    ticks = [v for v in MaxNLocator(nbins=6).tick_values(vmin, vmax)
             if vmin - 1e-9 * (vmax - vmin) <= v <= vmax + 1e-9 * (vmax - vmin)]
    text_right = right + 4
    for value in ticks:
        y = y1 - 0.5 - (value - vmin) / (vmax - vmin) * (y1 - y0 - 1)
        draw.line((right, y, right + 3, y), fill="black")
        text = f"{value:g}"
        draw.text((right + 5, y), text, fill="black", font=font, anchor="lm")
        text_right = max(text_right, right + 5 + draw.textlength(text, font=font))
    if label:
        size = (round(draw.textlength(label, font=font)) + 2, font.size + 4)
        strip = Image.new("RGB", size, "white")
        ImageDraw.Draw(strip).text((1, size[1] / 2), label, fill="black", font=font,
                                   anchor="lm")
        strip = strip.rotate(90, expand=True)
        x = min(round(text_right) + 4, width - strip.width)
        image.paste(strip, (x, max(0, round((y0 + y1 - strip.height) / 2))))
    if nan_label:
        swatch_top = round((1.0 - 0.065) * height)
        draw.rectangle((left, swatch_top, right - 1, swatch_top + round(0.04 * height)),
                       fill=_rgb(nan_color), outline="black")
        draw.text((right + 5, swatch_top + 0.02 * height), nan_label, fill="black",
                  font=font, anchor="lm")
    strip = np.ascontiguousarray(np.asarray(image))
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
