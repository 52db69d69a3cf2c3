"""The HTML report of a personalisation: ``report.html`` with ``plotly.min.js`` beside it.

A 3D view of every scan (generic and personalised fit side by side, coloured by their
distance to the scan, the scan's points and the landmarks with their residuals), charts of
the expression weights and of the convergence, poses, and per scan its distances, error
heat maps and the links to its fitted meshes (see :mod:`facefit.output.html` for the page).
"""

from __future__ import annotations

import html
import numbers
from collections.abc import Mapping
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.output.html import (
    HEATMAP_MAX_MM,
    VIEW_POINTS,
    ReportImage,
    ReportSection,
    _points_to_fit,
    _pose_row,
    _sample,
    error_heatmap,
    write_html_report,
)

__all__ = ["attach_landmarks", "scan_heatmaps", "write_personalization_report"]

#: Expressions drawn in the weight charts: those that reach this weight somewhere.
ACTIVE_WEIGHT = 0.02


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


def scan_heatmaps(result, *, vmax_mm: float = HEATMAP_MAX_MM,
                  jobs: int | None = None) -> list[list[ReportImage]]:
    """Per scan, the error heat maps of its generic and its personalised fit.

    Each scan's pictures are rendered in a forked worker process (``jobs``, default one
    per core; the rasteriser holds the GIL): ICT person011_0's eight pictures took 1.6–1.7
    s on two cores against 1.9–2.5 s in one process (a busy machine).
    """
    from facefit._parallel import fork_map

    def pictures(fit) -> list[ReportImage]:
        return [
            error_heatmap(fit.generic_vertices, result.identity_model.faces,
                          fit.generic_errors, vmax_mm=vmax_mm,
                          title=f"{fit.name}: generic (pass 1)"),
            error_heatmap(fit.personalized_vertices, result.model.faces,
                          fit.personalized_errors, vmax_mm=vmax_mm,
                          title=f"{fit.name}: personalised (pass 2)"),
        ]

    return fork_map(pictures, result.fits, jobs=jobs)


def write_personalization_report(result, folder: str | PathLike, *, stems: list[str],
                                 vmax_mm: float = HEATMAP_MAX_MM,
                                 heatmaps: list[list[ReportImage]] | None = None) -> Path:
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
    heatmaps : list of list of ReportImage, optional
        :func:`scan_heatmaps` of ``result`` at ``vmax_mm``, when already rendered.

    Returns
    -------
    Path
        The ``report.html`` written.
    """
    from facefit.output.viewer import write_plotly_js

    if heatmaps is None:
        heatmaps = scan_heatmaps(result, vmax_mm=vmax_mm, jobs=1)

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
    for fit, stem, images in zip(result.fits, stems, heatmaps, strict=True):
        metrics = {f"{label} {direction.replace('_', ' ')}": values
                   for label in ("generic", "personalized")
                   for direction, values in fit.metrics[label].items()}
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
