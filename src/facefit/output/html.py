"""HTML reports of personalisation and tracking results.

A report is one HTML file: a summary table, then sections with a small metrics table,
interactive plotly figures (a 3D view of the fits over the scans, expression weights, poses,
convergence), static PNG pictures (embedded as base64 data URIs) and notes. The figures
need plotly.js, which is written once beside the report (``plotly.min.js``, see
:mod:`facefit.output.viewer`) and loaded with a relative path: the report opens offline
and from ``file://``; keep the two files together. A report without figures (as
:func:`write_html_report` writes by default) needs nothing else.

The reports of ``facefit personalize`` and ``facefit track`` are written by
:mod:`facefit.output.personalization_report` and :mod:`facefit.output.tracking_report`
from these pieces; what the two share (the colour scale, scan-point samples, pose rows,
point-to-fit distances) is here as well.
"""

from __future__ import annotations

import base64
import html
import logging
import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from os import PathLike
from pathlib import Path

import numpy as np

from facefit._atomic import atomic_path
from facefit.errors import InvalidInputError
from facefit.output.viewer import PLOTLY_JS, VIEWER_JS
from facefit.render import camera_for, colorbar, hstack_images, png_bytes, render

__all__ = [
    "ReportImage",
    "ReportSection",
    "error_heatmap",
    "format_value",
    "render_html",
    "write_html_report",
]

log = logging.getLogger(__name__)

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
ERROR_LABEL = "distance to scan (mm)"


@dataclass
class ReportImage:
    """A picture in a report.

    Attributes
    ----------
    caption : str
        Text shown under the picture.
    png : bytes
        The PNG file's contents.
    """

    caption: str
    png: bytes

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels, read from the PNG header."""
        if len(self.png) < 24 or not self.png.startswith(_PNG_SIGNATURE):
            raise InvalidInputError(f"image {self.caption!r} is not a PNG")
        return (int.from_bytes(self.png[16:20], "big"), int.from_bytes(self.png[20:24], "big"))


@dataclass
class ReportSection:
    """One part of a report, e.g. one scan.

    Attributes
    ----------
    title : str
        Section heading.
    metrics : dict[str, dict[str, float | str]]
        A small table: row name -> column name -> value (rows may miss columns).
    images : list[ReportImage]
        Pictures, shown in order.
    notes : str
        Free text under the pictures; blank lines separate paragraphs.
    blocks : list[str]
        Trusted HTML fragments (figures, links) shown after the metrics table, in order.
    """

    title: str
    metrics: dict[str, dict[str, float | str]] = field(default_factory=dict)
    images: list[ReportImage] = field(default_factory=list)
    notes: str = ""
    blocks: list[str] = field(default_factory=list)


def error_heatmap(vertices: np.ndarray, faces: np.ndarray, errors: np.ndarray, *,
                  vmax_mm: float, title: str,
                  views: Sequence[str | tuple[float, float]] = ("front", "left", "right"),
                  cmap: str = "YlOrRd", size: int = 360,
                  label: str = ERROR_LABEL) -> ReportImage:
    """Render a fitted mesh coloured by per-vertex error, in several views, with a colour bar.

    All views share one scale (pixels per mm), so sizes compare across views.

    Parameters
    ----------
    vertices : (N, 3) float
        The fitted mesh, mm.
    faces : (F, 3) int
        Its triangles.
    errors : (N,) float
        Per-vertex error in mm (e.g. distance to the scan); NaN where there is no data,
        drawn grey. Values above ``vmax_mm`` get the top colour.
    vmax_mm : float
        Top of the colour scale in mm (the bottom is 0); use the same value for pictures
        that should be compared.
    title : str
        Caption of the picture.
    views : sequence of str or (azimuth_deg, elevation_deg)
        Views, left to right (see :mod:`facefit.render.camera`).
    cmap : str
        Matplotlib colormap name.
    size : int
        Width and height of each view in pixels.
    label : str
        The colour bar's label.

    Returns
    -------
    ReportImage
        One picture: the views side by side and a colour bar labelled ``label``.
    """
    if not (isinstance(vmax_mm, numbers.Real) and math.isfinite(vmax_mm) and vmax_mm > 0):
        raise InvalidInputError(f"vmax_mm must be a positive number, got {vmax_mm!r}")
    if not views:
        raise InvalidInputError("error_heatmap needs at least one view")
    errors = np.asarray(errors, dtype=np.float64)
    vertices = np.asarray(vertices, dtype=np.float64)
    if errors.shape != (len(vertices),):
        raise InvalidInputError(f"errors must have shape (N,) = ({len(vertices)},), "
                                f"got {errors.shape}")
    cameras = [camera_for(vertices, faces=faces, view=view, width=size, height=size)
               for view in views]
    scale = min(c.pixels_per_unit for c in cameras)
    pictures = [
        render(vertices, faces, scalars=errors, vmin=0.0, vmax=float(vmax_mm), cmap=cmap,
               camera=replace(c, pixels_per_unit=scale), ambient=0.5).image
        for c in cameras  # a few views
    ]
    has_nan = bool(np.isnan(errors).any())
    bar = colorbar(0.0, float(vmax_mm), cmap=cmap, label=label, height=size,
                   extend="max", nan_label="no data" if has_nan else None)
    return ReportImage(caption=title, png=png_bytes(hstack_images([*pictures, bar])))


def format_value(value: object) -> str:
    """Format a table value: numbers to 3 significant digits, everything else as text.

    Integers print in full, NaN as an en dash, very large or small magnitudes in
    scientific notation (``1.23e-05``).
    """
    if isinstance(value, bool | np.bool_):
        return "yes" if value else "no"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        x = float(value)
        if math.isnan(x):
            return "–"
        if math.isinf(x):
            return "∞" if x > 0 else "−∞"
        if x == 0:
            return "0"
        magnitude = math.floor(math.log10(abs(x)))
        if magnitude < -3 or magnitude >= 6:
            return f"{x:.2e}"
        decimals = max(0, 2 - magnitude)
        return f"{x:.{decimals}f}"
    return str(value)


def write_html_report(path: str | PathLike, *, title: str,
                      summary: Sequence[Mapping[str, object]],
                      sections: Sequence[ReportSection], footer: str = "",
                      plotly: bool = False) -> None:
    """Write a self-contained HTML report atomically (no partial file on failure).

    Parameters
    ----------
    path : str or PathLike
        Destination ``.html`` file; its folder is created when missing.
    title : str
        Page title and top heading.
    summary : sequence of mapping
        Rows of the summary table; columns are the keys in order of first appearance.
    sections : sequence of ReportSection
        Sections in order.
    footer : str
        Small print at the end (e.g. version, options, timings).
    plotly : bool
        The sections hold plotly figures: load ``plotly.min.js`` from beside the report
        (write it with :func:`facefit.output.viewer.write_plotly_js`).
    """
    page = render_html(title=title, summary=summary, sections=sections, footer=footer,
                       plotly=plotly)
    with atomic_path(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
    # the name only: ``path`` is usually inside the output folder's temporary twin
    log.debug("wrote %s (%d sections, %d kB)", Path(path).name, len(sections),
              len(page) // 1024)


def render_html(*, title: str, summary: Sequence[Mapping[str, object]],
                sections: Sequence[ReportSection], footer: str = "",
                plotly: bool = False) -> str:
    """The HTML text that :func:`write_html_report` writes."""
    if not isinstance(title, str):
        raise InvalidInputError(f"title must be a string, got {type(title).__name__}")
    rows = list(summary)
    for i, row in enumerate(rows):
        if not isinstance(row, Mapping):
            raise InvalidInputError(f"summary row {i} must be a mapping, got "
                                    f"{type(row).__name__}")
    for i, section in enumerate(sections):
        if not isinstance(section, ReportSection):
            raise InvalidInputError(f"section {i} must be a ReportSection, got "
                                    f"{type(section).__name__}")
    esc = html.escape
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>{esc(title)}</title>",
        f"<style>{_CSS}</style>",
        *([f'<script src="{PLOTLY_JS}" charset="utf-8"></script>',
           f"<script>{VIEWER_JS}</script>"] if plotly else []),
        "</head><body>",
        f"<h1>{esc(title)}</h1>",
    ]
    if rows:
        parts.append(_table(rows, row_header=None, css_class="summary"))
    for number, section in enumerate(sections, start=1):
        anchor = f"section-{number}"
        parts.append(f'<section id="{anchor}"><h2>{esc(section.title)}</h2>')
        if section.metrics:
            if not isinstance(section.metrics, Mapping) or not all(
                    isinstance(v, Mapping) for v in section.metrics.values()):
                raise InvalidInputError(f"metrics of section {section.title!r} must map row "
                                        "names to {column: value} mappings")
            table_rows = [{"": name, **values} for name, values in section.metrics.items()]
            parts.append(_table(table_rows, row_header="", css_class="metrics"))
        parts.extend(section.blocks)
        if section.images:
            parts.append('<div class="figures">')
        for image in section.images:
            if not isinstance(image, ReportImage):
                raise InvalidInputError(f"images of section {section.title!r} must be "
                                        f"ReportImage, got {type(image).__name__}")
            width, height = image.size
            data = base64.b64encode(image.png).decode("ascii")
            parts.append(
                f'<figure><img src="data:image/png;base64,{data}" width="{width}" '
                f'height="{height}" alt="{esc(image.caption)}">'
                f"<figcaption>{esc(image.caption)}</figcaption></figure>"
            )
        if section.images:
            parts.append("</div>")
        if section.notes:
            parts.extend(f'<p class="notes">{esc(p.strip())}</p>'
                         for p in section.notes.split("\n\n") if p.strip())
        parts.append("</section>")
    if footer:
        parts.append(f"<footer>{esc(footer)}</footer>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


def _table(rows: list[Mapping[str, object]], *, row_header: str | None, css_class: str) -> str:
    esc = html.escape
    columns = list(dict.fromkeys(key for row in rows for key in row))
    head = "".join(f"<th>{esc(str(c))}</th>" for c in columns)
    body = []
    for row in rows:
        cells = []
        for c in columns:
            value = row.get(c, "")
            text = esc(format_value(value))
            numeric = isinstance(value, numbers.Real) and not isinstance(value, bool)
            if row_header is not None and c == row_header:
                cells.append(f'<th scope="row">{text}</th>')
            else:
                cells.append(f'<td class="num">{text}</td>' if numeric else f"<td>{text}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return (f'<table class="{css_class}"><thead><tr>{head}</tr></thead><tbody>'
            + "".join(body) + "</tbody></table>")


_CSS = (
    "body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:2em auto;"
    "max-width:1400px;padding:0 1em;color:#222}"
    "h1{font-size:1.6em}h2{font-size:1.25em;border-bottom:1px solid #ccc;padding-bottom:.2em;"
    "margin-top:2em}"
    "table{border-collapse:collapse;margin:1em 0;font-size:.92em}"
    "th,td{border:1px solid #ccc;padding:.3em .7em;text-align:left}"
    "thead th{background:#f2f2f2}td.num{text-align:right;font-variant-numeric:tabular-nums}"
    "tbody tr:nth-child(even){background:#fafafa}"
    ".figures{display:flex;flex-wrap:wrap;gap:1em}figure{margin:.5em 0}"
    "img{max-width:100%;height:auto}"
    "figcaption{color:#555;font-size:.9em}p.notes{white-space:pre-wrap}"
    "footer{margin-top:3em;color:#777;font-size:.85em;white-space:pre-wrap}"
    ".viewer{border:1px solid #ddd;margin:1em 0}.picker{display:block;margin:.5em}"
    ".plot{margin:1em 0}ul.files{font-size:.92em}"
)


# ------------------------------------------------------------ shared by the reports
#: Colour-scale maximum of the heat maps and the 3D view (mm).
HEATMAP_MAX_MM = 2.0
#: Scan points drawn in the 3D view per scan or frame (a fixed random sample).
VIEW_POINTS = 6000


def _pose_row(pose, *, to_units: float = 1.0) -> dict[str, object]:
    """A table row of a model→scan similarity: scale, yaw/pitch/roll (°), translation."""
    from scipy.spatial.transform import Rotation

    yaw, pitch, roll = Rotation.from_matrix(pose.rotation).as_euler("YXZ", degrees=True)
    t = pose.translation * to_units
    return {"scale": pose.scale * to_units, "yaw (°)": yaw, "pitch (°)": pitch,
            "roll (°)": roll, "tx": t[0], "ty": t[1], "tz": t[2]}


def _sample(count: int, limit: int) -> np.ndarray:
    """Sorted indices of a fixed random sample of at most ``limit`` of ``count`` items."""
    if count <= limit:
        return np.arange(count)
    return np.sort(np.random.default_rng(0).choice(count, limit, replace=False))


def _points_to_fit(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Distance ``(M,)`` from points to a fitted mesh; NaN where the fit does not cover them."""
    from facefit.geometry.closest import ClosestPoints

    _, _, _, on_border, distance = ClosestPoints(vertices, faces).locate(points)
    return np.where(on_border, np.nan, distance)
