"""``facefit personalize``: a model personalised to scans of one person."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from facefit.cli._common import (
    SCAN_UNITS,
    NeutralScan,
    Overwrite,
    PersonalizeModel,
    PersonalizeSubdivide,
    PersonalizeUnits,
    Strict,
    Verbose,
    _check_model_argument,
    _choice,
    _landmark_list,
    _Progress,
    _setup_logging,
    console,
    handle_errors,
    out,
)
from facefit.errors import FacefitError, FittingError


def run_personalization(model_name: str, scans: list[Path], landmarks: list[Path] | None,
                        units: str, out_dir: Path, *, overwrite: bool = False,
                        started: float | None = None, neutral: str | None = "auto",
                        strict: bool = False, jobs: int | None = None, **options) -> Path:
    """Load, personalise and write ``out_dir`` (shared by ``personalize`` and ``demo``).

    ``started`` (``time.perf_counter()`` at the command's start) makes the printed time the
    command's wall time.
    """
    from facefit._options import check_subdivision
    from facefit.fitting.personalize import personalize
    from facefit.fitting.personalize_options import PersonalizeOptions
    from facefit.models import load_model
    from facefit.output.folders import check_output_folder
    from facefit.output.personalization import write_personalization

    started = time.perf_counter() if started is None else started
    _choice("--units", units, SCAN_UNITS)
    _landmark_list(landmarks, len(scans))
    opts = PersonalizeOptions.from_kwargs(**options)  # bad values fail before any work
    check_output_folder(out_dir, marker="report.json", overwrite=overwrite)
    _check_model_argument(model_name)
    model = load_model(model_name)
    check_subdivision(model, opts.subdivide)  # memory estimate before the fit
    console.print(f"model [bold]{escape(model.name)}[/]: {model.n_vertices:,} vertices, "
                  f"{model.n_identity} identity / {model.n_expression} expression components")
    from facefit.output.personalization_report import attach_landmarks

    marks = _landmark_list(landmarks, len(scans))
    with _Progress() as progress:
        result = personalize(model, [str(s) for s in scans], marks, units=units,
                             neutral=neutral, progress=progress, jobs=jobs, **options)
        if strict and result.warnings:
            raise FittingError(f"--strict: {len(result.warnings)} implausible fit(s), nothing "
                               f"written; first: {result.warnings[0]}")
        attach_landmarks(result, marks)  # the report shows their residuals
        progress("writing", 0, 1)
        write_personalization(result, out_dir)
        progress("writing", 1, 1)
    table = Table("scan", "generic RMS (mm)", "personalised RMS (mm)", "personalised median",
                  title="fit → scan distance")
    for fit in result.fits:
        g = fit.metrics["generic"]["fit_to_scan"]
        p = fit.metrics["personalized"]["fit_to_scan"]
        table.add_row(escape(fit.name), f"{g['rms']:.3f}", f"{p['rms']:.3f}",
                      f"{p['median']:.3f}")
    out.print(table)
    stages = ", ".join(f"{k} {v:.1f}" for k, v in result.timings.items())
    out.print(f"personalised model: {out_dir / 'personalized.npz'}\n"
              f"identity fit:       {out_dir / 'identity.npz'}\n"
              f"fitted meshes:      {out_dir / 'fits'}\n"
              f"report:             {out_dir / 'report.html'} (and report.json)\n"
              f"time: {time.perf_counter() - started:.1f} s ({stages} s)", highlight=False)
    return out_dir


@handle_errors
def personalize_command(
    scans: Annotated[list[Path], typer.Argument(help="Scans of one person (PLY, OBJ, STL, "
                                                     "OFF, GLB, XYZ).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")],
    model: PersonalizeModel = "default",
    landmarks: Annotated[list[Path] | None, typer.Option(
        help="Landmark file per scan, in scan order (68 iBUG or inner 51 rows; "
             ".txt/.npy/.pp).")] = None,
    units: PersonalizeUnits = "auto",
    subdivide: PersonalizeSubdivide = 1,
    neutral: NeutralScan = "auto",
    strict: Strict = False,
    auto_landmarks: Annotated[bool, typer.Option(
        "--auto-landmarks/--no-auto-landmarks",
        help="Detect landmarks on scans given without any (MediaPipe, the [video] extra) to "
             "check the fit and guide a second try where the lips are off.")] = True,
    jobs: Annotated[int | None, typer.Option(
        help="Processes for the per-scan work: alignment without landmarks, "
             "correspondences, metrics (default: $FACEFIT_JOBS, else one per core).",
        show_default=False)] = None,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Personalise a model to scans of one person (the paper's two-pass fit)."""
    started = time.perf_counter()
    _setup_logging(verbose)
    if subdivide < 0:
        raise FacefitError(f"--subdivide must be 0 or more levels, got {subdivide}")
    if jobs is not None and jobs < 1:
        raise FacefitError(f"--jobs must be 1 or more, got {jobs}")
    run_personalization(model, scans, landmarks, units, output, overwrite=overwrite,
                        started=started, subdivide=subdivide, jobs=jobs,
                        neutral=None if neutral.lower() == "none" else neutral, strict=strict,
                        auto_landmarks=auto_landmarks)
