"""HTML reports of personalisation and tracking results.

A report is one HTML file: a summary table, then sections with a small metrics table,
interactive plotly figures (a 3D view of the fits over the scans, expression weights, poses,
convergence), static PNG pictures (embedded as base64 data URIs) and notes. The figures
need plotly.js, which is written once beside the report (``plotly.min.js``, see
:mod:`facefit.output.viewer`) and loaded with a relative path: the report opens offline
and from ``file://``; keep the two files together. A report without figures (as
:func:`write_html_report` writes by default) needs nothing else.

:func:`write_personalization_report` and :func:`write_tracking_report` write the reports of
``facefit personalize`` and ``facefit track``.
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
                  cmap: str = "YlOrRd", size: int = 360) -> ReportImage:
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

    Returns
    -------
    ReportImage
        One picture: the views side by side and a colour bar labelled
        "distance to scan (mm)".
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
    bar = colorbar(0.0, float(vmax_mm), cmap=cmap, label=ERROR_LABEL, height=size,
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


# ------------------------------------------------------------ personalisation and tracking
#: Colour-scale maximum of the heat maps and the 3D view (mm).
HEATMAP_MAX_MM = 2.0
#: Scan points drawn in the 3D view per scan or frame (a fixed random sample).
VIEW_POINTS = 6000
#: Frames of a tracking run shown in the 3D view at most (evenly spaced, plus the worst).
VIEW_FRAMES = 10
#: Expressions drawn in the weight charts: those that reach this weight somewhere.
ACTIVE_WEIGHT = 0.02


def _jsonable(value):
    """``value`` with numpy scalars and arrays turned into plain JSON types (NaN → None)."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, bool | np.bool_):
        return bool(value)
    if isinstance(value, numbers.Integral):
        return int(value)
    if isinstance(value, numbers.Real):
        x = float(value)
        return x if math.isfinite(x) else None
    if value is None or isinstance(value, str):
        return value
    return str(value)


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


def _landmark_points(vertices: np.ndarray, ids: np.ndarray | None) -> np.ndarray | None:
    """Fitted landmark positions ``(L, 3)``, NaN rows where a landmark is undefined."""
    if ids is None:
        return None
    ids = np.asarray(ids)
    out = np.full((len(ids), 3), np.nan)
    out[ids >= 0] = vertices[ids[ids >= 0]]
    return out


def _given_landmarks(fit, n: int) -> np.ndarray | None:
    """Landmarks given for a scan, ``(n, 3)`` mm in the scan frame, when the fit carries them.

    Read from ``fit.landmarks`` (``(n, 3)`` in the model's landmark order, NaN rows for
    missing ones) when present; ``None`` otherwise.
    """
    given = getattr(fit, "landmarks", None)
    if given is None:
        return None
    given = np.asarray(given, dtype=np.float64)
    return given if given.shape == (n, 3) else None


def attach_landmarks(result, landmarks) -> None:
    """Give each scan fit the landmarks it was given, for the report's residuals.

    Sets ``fit.landmarks`` to ``(68, 3)`` mm in the scan frame, iBUG order, NaN rows for
    landmarks a file does not have (51-point files), where ``fit`` has none yet.

    Parameters
    ----------
    result : facefit.fitting.personalize.PersonalizationResult
    landmarks : sequence or None
        Per scan, in scan order: ``None``, a landmark file or an ``(L, 3)`` array in the
        scan's units (as :func:`facefit.personalize` takes them).
    """
    from facefit.geometry.landmarks import landmark_rows, read_landmarks

    if landmarks is None:
        return
    for fit, given in zip(result.fits, landmarks, strict=True):
        if given is None or getattr(fit, "landmarks", None) is not None:
            continue
        rows = (read_landmarks(given) if isinstance(given, str | PathLike)
                else np.asarray(given, dtype=np.float64))
        full = np.full((68, 3), np.nan)
        full[landmark_rows(len(rows))] = rows * fit.scan.to_mm
        fit.landmarks = full


def _weights_figure(names: list[str], labels: list[str], weights: np.ndarray,
                    div_id: str) -> str:
    """Grouped bars: per item (scan), the weight of every expression active in some item."""
    import plotly.graph_objects as go

    from facefit.output.viewer import base_layout, figure_html

    active = np.flatnonzero(np.abs(weights).max(axis=0) >= ACTIVE_WEIGHT)
    if active.size == 0:
        return f"<p>All expression weights are below {ACTIVE_WEIGHT:g}: neutral.</p>"
    x = [names[j] for j in active]
    figure = go.Figure([go.Bar(name=label, x=x, y=w[active].astype(np.float32))
                        for label, w in zip(labels, weights, strict=True)],
                       layout=base_layout(barmode="group", yaxis={"title": {"text": "weight"}},
                                          xaxis={"tickangle": -60, "automargin": True},
                                          title={"text": "Expression weights per scan"}))
    return f'<div class="plot">{figure_html(figure, div_id, height=380)}</div>'


def _history_figure(history: list[Mapping], scan_names: list[str], div_id: str) -> str:
    """Convergence: per scan the median distance of its accepted pairs per outer iteration,
    both passes in a row; the energy, when the history records one, on a second axis."""
    import plotly.graph_objects as go

    from facefit.output.viewer import base_layout, figure_html

    if not history:
        return ""
    step = np.arange(1, len(history) + 1)
    labels = [f"{r.get('pass', '')} it. {r.get('iteration', '')}" for r in history]
    traces = []
    medians = [r.get("median_distance_mm") for r in history]
    if all(isinstance(m, list | tuple) and len(m) == len(scan_names) for m in medians):
        values = np.asarray(medians, dtype=np.float64)
        traces.extend(go.Scatter(x=step, y=values[:, k], name=f"{name}: median distance",
                                 mode="lines+markers", text=labels,
                                 hovertemplate="%{text}: %{y:.3f} mm")
                      for k, name in enumerate(scan_names))
    thresholds = [r.get("threshold_mm") for r in history]
    if all(isinstance(t, numbers.Real) for t in thresholds):
        traces.append(go.Scatter(x=step, y=thresholds, name="distance threshold",
                                 mode="lines", line={"dash": "dot", "color": "#888"},
                                 text=labels, hovertemplate="%{text}: %{y:.1f} mm"))
    energies = [r.get("energy") for r in history]
    if all(isinstance(e, numbers.Real) for e in energies):
        traces.append(go.Scatter(x=step, y=energies, name="energy", yaxis="y2",
                                 mode="lines+markers", line={"color": "#000"}, text=labels,
                                 hovertemplate="%{text}: E = %{y:.4g}"))
    shapes, annotations = [], []
    passes = [str(r.get("pass", "")) for r in history]
    starts = [k for k in range(len(passes)) if k == 0 or passes[k] != passes[k - 1]]
    for k in starts:
        shapes.append({"type": "line", "xref": "x", "yref": "paper", "x0": k + 0.5,
                       "x1": k + 0.5, "y0": 0, "y1": 1, "line": {"color": "#ccc"}})
        annotations.append({"text": passes[k], "x": k + 0.6, "xref": "x", "y": 1.02,
                            "yref": "paper", "showarrow": False, "xanchor": "left"})
    layout = base_layout(
        title={"text": "Convergence", "y": 0.98}, shapes=shapes, annotations=annotations,
        xaxis={"title": {"text": "outer iteration"}},
        yaxis={"title": {"text": "mm"}, "type": "log"},
        yaxis2={"title": {"text": "energy"}, "overlaying": "y", "side": "right",
                "type": "log"} if traces and traces[-1].name == "energy" else None)
    figure = go.Figure(traces, layout={k: v for k, v in layout.items() if v is not None})
    return f'<div class="plot">{figure_html(figure, div_id, height=380)}</div>'


def _file_links(files: Mapping[str, str]) -> str:
    items = "".join(f'<li>{html.escape(label)}: <a href="{html.escape(path)}">'
                    f"{html.escape(path)}</a></li>" for label, path in files.items())
    return f'<ul class="files">{items}</ul>'


def _personalization_viewer(result, vmax_mm: float) -> str:
    """The 3D view of every scan: generic (pass 1) and personalised (pass 2) side by side."""
    from facefit.output.viewer import ViewerItem, ViewerLayer, mesh_viewer_html

    generic_faces = result.identity_model.faces
    fine_faces = result.model.faces
    g_ids = result.identity_model.landmarks.get("ibug68")
    p_ids = result.model.landmarks.get("ibug68")
    items = []
    for fit in result.fits:
        scan_points = fit.scan.vertices[_sample(fit.scan.n_vertices, VIEW_POINTS)]
        given = _given_landmarks(fit, len(g_ids)) if g_ids is not None else None
        layers = []
        for pose, vertices, faces, errors, ids in (
                (fit.generic_pose, fit.generic_vertices, generic_faces, fit.generic_errors,
                 g_ids),
                (fit.pose, fit.personalized_vertices, fine_faces, fit.personalized_errors,
                 p_ids)):
            inverse = pose.inverse()
            in_model = inverse.apply(scan_points)
            layers.append(ViewerLayer(
                vertices=vertices,
                errors=(errors if errors is not None else np.full(len(vertices), np.nan)),
                points=in_model, point_errors=_points_to_fit(in_model, vertices, faces)
                * pose.scale,
                landmarks_fitted=_landmark_points(vertices, ids),
                landmarks_given=None if given is None else inverse.apply(given)))
        items.append(ViewerItem(fit.name, layers))
    return mesh_viewer_html(items, [generic_faces, fine_faces],
                            scene_titles=["generic (pass 1)", "personalised (pass 2)"],
                            div_id="view3d", vmax_mm=vmax_mm, label="scan")


def write_personalization_report(result, folder: str | PathLike, *, stems: list[str],
                                 vmax_mm: float = HEATMAP_MAX_MM) -> Path:
    """Write ``report.html`` (and ``plotly.min.js`` beside it) of a personalisation.

    Parameters
    ----------
    result : facefit.fitting.personalize.PersonalizationResult
    folder : str or PathLike
        The output folder (its ``fits/<stem>.{generic,personalized}.ply`` are linked).
    stems : list of str
        File stem per scan, as the fitted meshes were named.
    vmax_mm : float
        Top of the distance colour scale (mm).

    Returns
    -------
    Path
        The ``report.html`` written.
    """
    from facefit.output.viewer import write_plotly_js

    folder = Path(folder)
    names = list(result.model.expression_names)
    summary, sections = [], []
    pose_rows = {}
    for fit in result.fits:
        g = fit.metrics["generic"]["fit_to_scan"]
        p = fit.metrics["personalized"]["fit_to_scan"]
        summary.append({"scan": fit.name, "units": fit.scan.units,
                        "generic RMS (mm)": g["rms"], "personalised RMS (mm)": p["rms"],
                        "generic median (mm)": g["median"],
                        "personalised median (mm)": p["median"],
                        "personalised p95 (mm)": p["p95"]})
        pose_rows[fit.name] = {"units": fit.scan.units, "scan vertices": fit.scan.n_vertices,
                               **_pose_row(fit.pose)}
    warnings = [str(w) for w in getattr(result, "warnings", None) or []]
    overview = ReportSection(
        title="3D view",
        blocks=[_personalization_viewer(result, vmax_mm)],
        notes=("Fitted meshes coloured by their distance to the scan, in the model frame "
               "(mm); the scan's points (a sample) coloured by their distance to the fit. "
               "Click a legend entry to show or hide it (the scan starts hidden); drag to "
               "orbit, scroll to zoom; the two views turn together. Grey: no data (masked regions, "
               "scan borders and holes); hovering shows it as a negative distance."))
    sections.append(overview)
    sections.append(ReportSection(
        title="Expressions, poses and convergence",
        metrics=pose_rows,
        blocks=[_weights_figure(names, [f.name for f in result.fits],
                                np.stack([f.expression for f in result.fits]), "weights"),
                _history_figure(result.history, [f.name for f in result.fits], "history")],
        notes=("Poses map the model (mm) into each scan's frame (mm): scale, then yaw (about "
               "+Y), pitch (+X) and roll (+Z) in degrees, then the translation (mm). "
               "Scans are read in their own units (column 'units') and converted to mm."
               + ("\n\nWarnings:\n" + "\n".join(warnings) if warnings else ""))))
    for fit, stem in zip(result.fits, stems, strict=True):
        metrics = {f"{label} {direction.replace('_', ' ')}": values
                   for label in ("generic", "personalized")
                   for direction, values in fit.metrics[label].items()}
        images = [
            error_heatmap(fit.generic_vertices, result.identity_model.faces, fit.generic_errors,
                          vmax_mm=vmax_mm, title=f"{fit.name}: generic (pass 1)"),
            error_heatmap(fit.personalized_vertices, result.model.faces,
                          fit.personalized_errors, vmax_mm=vmax_mm,
                          title=f"{fit.name}: personalised (pass 2)"),
        ]
        order = np.argsort(-np.abs(fit.expression))[:6]
        top = ", ".join(f"{names[j]} {fit.expression[j]:.2f}" for j in order
                        if abs(fit.expression[j]) > 1e-3)
        files = {"generic fit": f"fits/{stem}.generic.ply",
                 "personalised fit": f"fits/{stem}.personalized.ply"}
        if fit.scan.path is not None:
            files["scan"] = Path(fit.scan.path).resolve().as_uri()
        sections.append(ReportSection(
            title=fit.name, metrics=metrics, images=images, blocks=[_file_links(files)],
            notes=f"Main expression weights: {top or 'neutral'}. The fitted meshes lie in "
                  f"the scan's own frame and units ({fit.scan.units})."))
    write_plotly_js(folder)
    path = folder / "report.html"
    write_html_report(
        path, title=f"facefit personalisation of {len(result.fits)} scan(s)",
        summary=summary, sections=sections, plotly=True,
        footer=("Distances are from each model vertex to the scan surface (mm), left out "
                "where the model is masked or the scan has a border or hole. Timings: "
                + ", ".join(f"{k} {v:.1f} s" for k, v in result.timings.items())))
    return path


# ------------------------------------------------------------------------------ tracking
def tracking_report_dict(result, stems: list[str]) -> dict:
    """The content of a tracking run's ``report.json``.

    Per frame: name, file, units, ``fit_to_scan`` statistics (mm) and the other entries of
    the frame's metrics, the pose model → frame (scale, rotation vector in radians, 3×3
    rotation, translation in mm of the frame), every expression weight and the fitted mesh's
    file. Plus the expression names, the options, the run's seconds and its ``warnings``.
    """
    frames = []
    for fit, stem in zip(result.frames, stems, strict=True):
        frames.append({
            "name": fit.name,
            "path": str(fit.scan.path) if fit.scan.path is not None else None,
            "units": fit.scan.units,
            **_jsonable(fit.metrics),
            "pose_model_to_frame_mm": {
                "scale": fit.pose.scale, "rotvec": fit.pose.rotvec.tolist(),
                "rotation": fit.pose.rotation.tolist(),
                "translation": fit.pose.translation.tolist()},
            "expression": {n: round(float(w), 6)
                           for n, w in zip(result.expression_names, fit.expression,
                                           strict=True)},
            "file": f"fits/{stem}.ply",
            "warnings": list(getattr(fit, "warnings", []) or []),
        })
    options = {k: list(v) if isinstance(v, tuple) else v
               for k, v in vars(result.options).items()}
    return _jsonable({
        "facefit_report": 1, "kind": "tracking", "frames": frames,
        "expression_names": list(result.expression_names), "options": options,
        "seconds": result.seconds,
        "warnings": [str(w) for w in getattr(result, "warnings", None) or []],
    })


def _view_frames(result) -> list[int]:
    """Frames of the 3D view: evenly spaced, first and last included, plus the worst."""
    n = len(result.frames)
    picked = set(np.linspace(0, n - 1, min(n, VIEW_FRAMES)).round().astype(int).tolist())
    rms = np.array([f.metrics.get("fit_to_scan", {}).get("rms", np.nan) for f in result.frames],
                   dtype=np.float64)
    if np.isfinite(rms).any():
        picked.add(int(np.nanargmax(rms)))
    return sorted(picked)


def _tracking_viewer(result, vmax_mm: float) -> str:
    from facefit.fitting.metrics import fit_to_scan_distances
    from facefit.geometry.closest import ClosestPoints
    from facefit.output.viewer import ViewerItem, ViewerLayer, mesh_viewer_html

    faces = result.faces
    # model vertices that take part in the fit (masked regions drawn grey), when the result
    # says which; otherwise every vertex is measured
    n = len(result.frames[0].vertices)
    mask = getattr(result, "candidates", None)
    mask = (np.asarray(mask, dtype=bool) if mask is not None and np.shape(mask) == (n,)
            else np.ones(n, dtype=bool))
    items = []
    for k in _view_frames(result):
        fit = result.frames[k]
        in_scan = fit.pose.apply(fit.vertices)
        errors = fit_to_scan_distances(ClosestPoints.from_scan(fit.scan), in_scan, mask)
        points = fit.scan.vertices[_sample(fit.scan.n_vertices, VIEW_POINTS)]
        point_errors = _points_to_fit(points, in_scan, faces)
        rms = fit.metrics.get("fit_to_scan", {}).get("rms", float("nan"))
        items.append(ViewerItem(f"{k + 1}: {fit.name} (RMS {format_value(rms)} mm)", [
            ViewerLayer(fit.vertices, errors, fit.pose.inverse().apply(points),
                        point_errors)]))
    return mesh_viewer_html(items, [faces], scene_titles=["fitted model"], div_id="view3d",
                            vmax_mm=vmax_mm, label="frame")


def _tracking_figures(result) -> list[str]:
    """Fit statistics, pose and expression-weight curves over the frames."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    from facefit.output.viewer import base_layout, figure_html

    names = [f.name for f in result.frames]
    x = np.arange(1, len(names) + 1)
    frame_axis = {"title": {"text": "frame"}, "tick0": 1, "dtick": max(1, round(len(x) / 10))}
    stats = [f.metrics.get("fit_to_scan", {}) for f in result.frames]
    fit_traces = [go.Scatter(x=x, y=[s.get(key, np.nan) for s in stats], name=key,
                             mode="lines+markers", text=names,
                             hovertemplate="%{text}: %{y:.3f} mm")
                  for key in ("rms", "median", "p95")]
    fresh = [k for k, f in enumerate(result.frames) if f.metrics.get("reinitialised")]
    if fresh:
        fit_traces.append(go.Scatter(
            x=x[fresh], y=[stats[k].get("rms", np.nan) for k in fresh], mode="markers",
            name="aligned afresh", marker={"symbol": "x", "size": 9, "color": "#000"},
            text=[names[k] for k in fresh], hovertemplate="%{text}: aligned afresh"))
    fit_figure = go.Figure(fit_traces, layout=base_layout(
        title={"text": "Fit to each frame (mm)"}, xaxis=frame_axis,
        yaxis={"title": {"text": "fit → frame distance (mm)"}}))

    rows = [_pose_row(f.pose) for f in result.frames]
    pose_figure = make_subplots(rows=1, cols=2, subplot_titles=(
        "head rotation (°)", "head translation (mm, frame)"))
    for key in ("yaw (°)", "pitch (°)", "roll (°)"):
        pose_figure.add_trace(go.Scatter(x=x, y=[r[key] for r in rows], name=key[:-4],
                                         mode="lines", text=names,
                                         hovertemplate="%{text}: %{y:.2f}°"), row=1, col=1)
    for key in ("tx", "ty", "tz"):
        pose_figure.add_trace(go.Scatter(x=x, y=[r[key] for r in rows], name=key,
                                         mode="lines", text=names,
                                         hovertemplate="%{text}: %{y:.1f} mm"), row=1, col=2)
    pose_figure.update_layout(**base_layout(title={"text": "Pose over the frames",
                                                   "y": 0.98}))
    pose_figure.update_xaxes(**frame_axis)

    weights = result.expressions
    curve_figure = go.Figure(layout=base_layout(
        title={"text": "Expression weights over the frames (click a name to show or hide it)"},
        xaxis=frame_axis, yaxis={"title": {"text": "weight"}},
        legend={"orientation": "v", "x": 1.02, "y": 1}))
    for j, name in enumerate(result.expression_names):
        peak = float(np.abs(weights[:, j]).max()) if len(weights) else 0.0
        curve_figure.add_trace(go.Scatter(
            x=x, y=weights[:, j].astype(np.float32), name=name, mode="lines", text=names,
            visible=True if peak >= 0.05 else "legendonly",
            hovertemplate=f"%{{text}}: {name} %{{y:.3f}}<extra></extra>"))
    return [f'<div class="plot">{figure_html(fit_figure, "fitstats", height=360)}</div>',
            f'<div class="plot">{figure_html(pose_figure, "pose", height=360)}</div>',
            f'<div class="plot">{figure_html(curve_figure, "curves", height=460)}</div>']


def write_tracking_report(result, folder: str | PathLike,
                          vmax_mm: float = HEATMAP_MAX_MM) -> Path:
    """Write ``report.json``, ``report.html`` and ``plotly.min.js`` of a tracking run.

    Parameters
    ----------
    result : facefit.fitting.tracking.TrackingResult
    folder : str or PathLike
        The output folder; the fitted meshes are linked as ``fits/<stem>.ply``.
    vmax_mm : float
        Top of the distance colour scale (mm).

    Returns
    -------
    Path
        The ``report.html`` written.
    """
    import json

    from facefit.output.folders import unique_stems
    from facefit.output.viewer import write_plotly_js

    folder = Path(folder)
    stems = unique_stems(result.frames)
    report = tracking_report_dict(result, stems)
    (folder / "report.json").write_text(json.dumps(report, indent=1), encoding="utf-8")
    names = list(result.expression_names)
    rows = {}
    for fit, stem in zip(result.frames, stems, strict=True):
        stats = fit.metrics.get("fit_to_scan", {})
        order = np.argsort(-fit.expression)[:3]
        top = ", ".join(f"{names[j]} {fit.expression[j]:.2f}" for j in order
                        if fit.expression[j] > 0.01)
        rows[fit.name] = {"RMS (mm)": stats.get("rms", np.nan),
                          "median (mm)": stats.get("median", np.nan),
                          "p95 (mm)": stats.get("p95", np.nan),
                          "aligned afresh": bool(fit.metrics.get("reinitialised", False)),
                          "seconds": fit.metrics.get("seconds", np.nan),
                          "units": fit.scan.units, "main expressions": top or "neutral",
                          "fit": f"fits/{stem}.ply"}
    rms = np.array([r["RMS (mm)"] for r in rows.values()], dtype=np.float64)
    summary = [{"frames": len(result.frames),
                "median RMS (mm)": float(np.nanmedian(rms)) if np.isfinite(rms).any()
                else float("nan"),
                "worst RMS (mm)": float(np.nanmax(rms)) if np.isfinite(rms).any()
                else float("nan"),
                "aligned afresh": sum(r["aligned afresh"] for r in rows.values()),
                "seconds": result.seconds}]
    warnings = report["warnings"]
    sections = [
        ReportSection(title="3D view", blocks=[_tracking_viewer(result, vmax_mm)], notes=(
            f"Up to {VIEW_FRAMES} frames (evenly spaced, plus the worst fit): the fitted "
            "model in the model frame (mm) coloured by its distance to the frame, with the "
            "frame's points (a sample) coloured by their distance to the fit. Click a "
            "legend entry to hide or show it. Grey: no data.")),
        ReportSection(title="Over the frames", blocks=_tracking_figures(result), notes=(
            "Poses map the model (mm) into each frame (mm): yaw about +Y, pitch about +X, "
            "roll about +Z (degrees); translations in mm of the frame."
            + ("\n\nWarnings:\n" + "\n".join(warnings) if warnings else ""))),
        ReportSection(title="Frames", metrics=rows),
    ]
    write_plotly_js(folder)
    path = folder / "report.html"
    write_html_report(path, title=f"facefit tracking of {len(result.frames)} frame(s)",
                      summary=summary, sections=sections, plotly=True,
                      footer="coefficients.csv holds the pose and weights of every frame; "
                             "report.json the same with the fit statistics.")
    return path
