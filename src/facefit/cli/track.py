"""``facefit track``: expression and pose per frame of scans, with a fixed identity."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from facefit.cli._common import (
    SCAN_UNITS,
    Overwrite,
    Strict,
    Verbose,
    _check_model_argument,
    _choice,
    _landmark_list,
    _Progress,
    _setup_logging,
    handle_errors,
    out,
)
from facefit.errors import FittingError


@handle_errors
def track_command(
    frames: Annotated[list[str], typer.Argument(help="Frame files, folders or glob patterns "
                                                     "(meshes or point clouds).")],
    model: Annotated[str, typer.Option(help="Model to track with, e.g. OUT/personalized.npz.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")],
    landmarks: Annotated[list[Path] | None, typer.Option(
        help="Landmark file per frame, in frame order.")] = None,
    units: Annotated[str, typer.Option(help="Frame units: auto, mm, cm or m.")] = "auto",
    temporal_weight: Annotated[float, typer.Option(
        help="Temporal smoothness of the expression weights (0: off).")] = 0.0,
    detail: Annotated[bool | None, typer.Option(
        "--detail/--no-detail",
        help="Give each fitted mesh the smooth offsets along its normals that take it onto "
             "the frame, beyond what the expression weights form (the weights and poses "
             "are the same either way). Default: for mesh frames, not point clouds.",
        show_default=False)] = None,
    strict: Strict = False,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Track expression and pose per frame with a fixed identity (e.g. a personalised model)."""
    import numpy as np

    from facefit.fitting.tracking import TrackOptions, expand_frames, track
    from facefit.output.folders import check_output_folder
    from facefit.output.tracking import write_tracking

    started = time.perf_counter()
    _setup_logging(verbose)
    _choice("--units", units, SCAN_UNITS)
    TrackOptions.from_kwargs(temporal_weight=temporal_weight)  # bad values fail first
    check_output_folder(output, marker="coefficients.csv", overwrite=overwrite)
    _check_model_argument(model)
    paths = expand_frames(frames)
    marks = _landmark_list(landmarks, len(paths), "frame")
    with _Progress() as progress:
        result = track(model, paths, landmarks=marks, units=units, progress=progress,
                       temporal_weight=temporal_weight, detail=detail)
        if strict and result.warnings:
            raise FittingError(f"--strict: {len(result.warnings)} implausible frame fit(s), "
                               f"nothing written; first: {result.warnings[0]}")
        progress("writing", 0, 1)
        write_tracking(result, output)
        progress("writing", 1, 1)
    with_detail = any("model_fit_to_scan" in f.metrics for f in result.frames)
    columns = ["frame", "fit→scan RMS (mm)", "median (mm)", "main expressions"]
    if with_detail:
        columns.insert(3, "weights alone")
    table = Table(*columns)
    for fit in result.frames:
        stats = fit.metrics["fit_to_scan"]
        order = np.argsort(-fit.expression)[:3]
        top = ", ".join(f"{result.expression_names[i]} {fit.expression[i]:.2f}"
                        for i in order if fit.expression[i] > 0.01)
        row = [escape(fit.name), f"{stats['rms']:.3f}", f"{stats['median']:.3f}",
               escape(top) or "neutral"]
        if with_detail:
            alone = fit.metrics.get("model_fit_to_scan", stats)
            row.insert(3, f"{alone['rms']:.3f}")
        table.add_row(*row)
    out.print(table)
    out.print(f"{len(result.frames)} frame(s) in {time.perf_counter() - started:.1f} s "
              f"(tracking {len(result.frames) / max(result.seconds, 1e-9):.1f} frames/s)\n"
              f"coefficients: {output / 'coefficients.csv'}\nfitted meshes: {output / 'fits'}\n"
              f"report:       {output / 'report.html'} (and report.json)", highlight=False)
