"""The report of a tracking run: ``report.json``, ``report.html`` and ``plotly.min.js``.

Per frame its fit statistics, pose and weights; the fit, the pose and the expression curves
over the frames; a 3D view of up to :data:`VIEW_FRAMES` frames (evenly spaced, plus the
worst fit) over the frame's points (see :mod:`facefit.output.html` for the page).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.output.html import (
    HEATMAP_MAX_MM,
    VIEW_POINTS,
    ReportSection,
    _points_to_fit,
    _pose_row,
    _sample,
    format_value,
    write_html_report,
)

__all__ = ["VIEW_FRAMES", "tracking_report_dict", "write_tracking_report"]

#: Frames of a tracking run shown in the 3D view at most (evenly spaced, plus the worst).
VIEW_FRAMES = 10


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
    alone = [f.metrics.get("model_fit_to_scan", {}).get("rms", np.nan) for f in result.frames]
    if np.isfinite(alone).any():   # the meshes carry their detail: what the weights form
        fit_traces.append(go.Scatter(x=x, y=alone, name="rms, weights alone",
                                     mode="lines+markers", line={"dash": "dot"}, text=names,
                                     hovertemplate="%{text}: %{y:.3f} mm without detail"))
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
