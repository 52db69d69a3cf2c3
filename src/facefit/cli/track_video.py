"""``facefit track-video``: head pose and expression through a video (MediaPipe)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from facefit.cli._common import (
    Overwrite,
    Verbose,
    _check_model_argument,
    _Progress,
    _setup_logging,
    handle_errors,
    out,
)
from facefit.errors import FacefitError


@handle_errors
def track_video_command(
    video: Annotated[Path, typer.Argument(help="Video file (MP4, MOV, AVI, MKV ...) or a "
                                               "folder of images.")],
    model: Annotated[str, typer.Option(help="Model, e.g. OUT/personalized.npz, or default.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")],
    focal: Annotated[float | None, typer.Option(
        help="Focal length in pixels (overrides --fov).")] = None,
    fov: Annotated[float | None, typer.Option(
        help="Horizontal field of view in degrees [default: 50].")] = None,
    fps: Annotated[float | None, typer.Option(
        help="Frame rate of an image folder (default 30), or one replacing the video's.")
    ] = None,
    identity: Annotated[str, typer.Option(
        help="auto (keep a personalised model's identity, estimate a generic model's from "
             "the video), fixed or video.")] = "auto",
    preview: Annotated[bool, typer.Option(
        "--preview", help="Also write OUT/preview.mp4: the fitted mesh over the frames.")
    ] = False,
    livelink: Annotated[bool, typer.Option(
        "--livelink", help="Also write OUT/livelink.csv (Live Link Face CSV).")] = False,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Track head pose and expression through a video with MediaPipe face landmarks.

    Needs pip install "facefit[video]". Writes OUT/coefficients.csv (for facefit animate,
    with the head pose) and OUT/report.json (per frame: reprojection error, detection
    confidence, lost frames).
    """
    import numpy as np

    from facefit.fitting.video import VideoOptions, track_video
    from facefit.models import load_model
    from facefit.output.folders import check_output_folder
    from facefit.output.video import write_video_tracking
    from facefit.video.detector import import_mediapipe
    from facefit.video.source import import_av

    started = time.perf_counter()
    _setup_logging(verbose)
    if focal is not None and fov is not None:
        raise FacefitError("give --focal or --fov, not both")
    if focal is not None and not (np.isfinite(focal) and focal > 0):
        raise FacefitError(f"--focal must be a positive number of pixels, got {focal:g}")
    options = {"identity": identity}
    if focal is not None:
        options["focal"] = focal
    if fov is not None:
        options["fov_deg"] = fov
    VideoOptions.from_kwargs(**options)  # bad values fail before any work
    check_output_folder(output, marker="coefficients.csv", overwrite=overwrite)
    _check_model_argument(model)
    import_av(), import_mediapipe()  # the [video] extra, before loading anything
    face_model = load_model(model)
    with _Progress() as progress:
        result = track_video(face_model, video, fps=fps, progress=progress, **options)
        write_video_tracking(result, output, model=face_model, livelink=livelink,
                             preview=preview, options=options, progress=progress)
    summary = [f for f in result.frames if f["status"] == "fitted"]
    errors = np.array([f["reprojection_px"] for f in summary])
    t = result.timings
    n = len(result.frames)
    lost = n - len(summary)
    out.print(
        f"{n} frames ({len(summary)} fitted, {lost} without a face"
        f"{', interpolated' if lost else ''}); reprojection error per frame: median "
        f"{np.median(errors):.2f} px, p90 {np.percentile(errors, 90):.2f} px "
        f"({result.correspondence} landmarks, identity from the {result.identity_source}, "
        f"focal {result.camera.focal:.0f} px = {result.camera.fov_deg:.0f}° fov)\n"
        f"coefficients: {output / 'coefficients.csv'}\nreport:       {output / 'report.json'}"
        + (f"\nLive Link:    {output / 'livelink.csv'}" if livelink else "")
        + (f"\npreview:      {output / 'preview.mp4'}" if preview else "")
        + f"\ntime: {time.perf_counter() - started:.1f} s ({n / max(t['total'], 1e-9):.1f} "
        f"frames/s; decode {t['decode']:.1f}, landmarks {t['detector']:.1f}, identity "
        f"{t['identity']:.1f}, fit {t['fit']:.1f} s)", highlight=False)
