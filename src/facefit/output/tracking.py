"""Write a tracking result as the documented output folder of ``facefit track``.

``OUT/`` holds ``coefficients.csv`` (one row per frame: ``frame``, the pose, one column
per expression name), ``fits/<frame stem>.ply`` (each fitted mesh in its frame's own frame
and units) and ``report.json`` / ``report.html`` with ``plotly.min.js`` (see
:mod:`facefit.output.tracking_report`), assembled under a temporary name and renamed at
the end.
"""

from __future__ import annotations

import csv
from os import PathLike
from pathlib import Path

from facefit._atomic import atomic_path
from facefit._runtime import with_fitting_runtime
from facefit.animation.curves import FACEFIT_POSE_NAMES
from facefit.fitting.tracking import TrackingResult
from facefit.output.folders import check_output_folder, unique_stems, write_mesh
from facefit.output.tracking_report import write_tracking_report

__all__ = ["POSE_COLUMNS", "write_coefficients_csv", "write_tracking"]

#: Pose columns of ``coefficients.csv`` after ``frame``: the ones its reader
#: (:func:`facefit.animation.read_curves`) takes.
POSE_COLUMNS = FACEFIT_POSE_NAMES


def write_coefficients_csv(result: TrackingResult, path: str | PathLike) -> None:
    """``coefficients.csv``: frame name, pose, then one column per expression name.

    The pose maps model millimetres into the frame in the frame's own units:
    ``x_frame = scale · R(rotvec) · x_model + translation`` (rotation vector in radians).
    """
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["frame", *POSE_COLUMNS, *result.expression_names])
        for fit in result.frames:
            to_units = 1.0 / fit.scan.to_mm
            pose = fit.pose
            writer.writerow([fit.name, f"{pose.scale * to_units:.9g}",
                             *(f"{v:.9g}" for v in pose.rotvec),
                             *(f"{v * to_units:.9g}" for v in pose.translation),
                             *(f"{v:.6f}" for v in fit.expression)])


@with_fitting_runtime
def write_tracking(result: TrackingResult, out_dir: str | PathLike) -> Path:
    """Write ``OUT/coefficients.csv`` and ``OUT/fits/<frame stem>.ply`` atomically.

    Each fitted mesh is in its frame's own frame and units, to overlay on the frame.
    """
    out_dir = check_output_folder(out_dir, marker="coefficients.csv")
    with atomic_path(out_dir) as tmp:
        (tmp / "fits").mkdir(parents=True)
        write_coefficients_csv(result, tmp / "coefficients.csv")
        for fit, stem in zip(result.frames, unique_stems(result.frames), strict=True):
            write_mesh(tmp / "fits" / f"{stem}.ply", fit.vertices_in_scan_units(), result.faces)
        write_tracking_report(result, tmp)  # report.json, report.html (+ plotly.min.js)
    return out_dir
