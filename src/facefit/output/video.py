"""Write a video tracking result as the output folder of ``facefit track-video``.

``OUT/`` holds ``coefficients.csv`` (facefit's schema, with ``time``; the pose maps model
millimetres into the camera frame), ``report.json`` (per-frame records, summary, lost
frames, camera, timings) and, when asked, ``livelink.csv`` (Live Link Face CSV) and
``preview.mp4`` (the fitted mesh over the frames), assembled under a temporary name and
renamed at the end.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from os import PathLike
from pathlib import Path

import numpy as np

from facefit._atomic import atomic_path
from facefit._runtime import with_fitting_runtime
from facefit.animation.curves import ExpressionCurves
from facefit.animation.livelink import write_live_link
from facefit.errors import InvalidInputError
from facefit.fitting.video import FITTED, LOST, VideoTrackingResult, head_angles
from facefit.models.base import FaceModel
from facefit.output.folders import check_output_folder
from facefit.output.tracking import POSE_COLUMNS

__all__ = ["video_report", "write_video_coefficients", "write_video_tracking"]


def write_video_coefficients(result: VideoTrackingResult, path: str | PathLike) -> None:
    """``coefficients.csv`` in facefit's schema (``frame``, ``time``, the pose, one column per
    expression); the pose maps model millimetres into the camera frame (mm), scale 1."""
    header = ["frame", "time", *POSE_COLUMNS, *result.expression_names]
    table = np.column_stack([result.times, np.ones(len(result.times)), result.rotvecs,
                             result.translations, result.expressions])
    fmt = ",".join(["%.6f", "%.9g", "%.9g", "%.9g", "%.9g", "%.9g", "%.9g", "%.9g"]
                   + ["%.6f"] * len(result.expression_names))
    lines = [",".join(header)]
    lines.extend(f"{k:06d}," + fmt % tuple(row) for k, row in enumerate(table.tolist()))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")


def video_report(result: VideoTrackingResult, options: dict | None = None) -> dict:
    """The content of ``report.json``: per-frame records first (see
    :class:`VideoTrackingResult`), then the summary, lost frames, camera, video, timings."""
    fitted = [f["reprojection_px"] for f in result.frames if f["status"] == FITTED]
    n = len(result.frames)
    t = result.timings
    return {
        "frames": result.frames,
        "summary": {
            "frames": n, "fitted": len(fitted), "lost": n - len(fitted),
            "reprojection_px_median": float(np.median(fitted)),
            "reprojection_px_p90": float(np.percentile(fitted, 90)),
            "reprojection_px_max": float(np.max(fitted)),
            "redetected": sum(bool(f["redetected"]) for f in result.frames),
            "frames_per_second": n / max(t["total"], 1e-9),
        },
        "lost_frames": [f["frame"] for f in result.frames if f["status"] == LOST],
        "camera": {"model": "pinhole, looking along -Z, +Y up; pixels with v down",
                   "width": result.camera.width, "height": result.camera.height,
                   "focal_px": result.camera.focal, "fov_deg": result.camera.fov_deg,
                   "principal_point_px": result.camera.center.tolist()},
        "video": result.video,
        "correspondence": result.correspondence,
        "identity": {"source": result.identity_source,
                     "coefficients": [round(float(x), 6) for x in result.identity]},
        "timings_s": {k: round(float(v), 4) for k, v in t.items()},
        "options": options or {},
        "warnings": result.warnings,
    }


@with_fitting_runtime
def write_video_tracking(result: VideoTrackingResult, out_dir: str | PathLike, *,
                         model: FaceModel | None = None, livelink: bool = False,
                         preview: bool = False, options: dict | None = None,
                         progress: Callable[[str, int, int], None] | None = None) -> Path:
    """Write ``OUT/coefficients.csv``, ``OUT/report.json`` and, when asked,
    ``OUT/livelink.csv`` and ``OUT/preview.mp4`` (``model`` needed), atomically."""
    out_dir = check_output_folder(out_dir, marker="coefficients.csv")
    with atomic_path(out_dir) as tmp:
        tmp.mkdir(parents=True)
        write_video_coefficients(result, tmp / "coefficients.csv")
        (tmp / "report.json").write_text(json.dumps(video_report(result, options), indent=1),
                                         encoding="utf-8")
        if livelink:
            curves = ExpressionCurves(result.times - result.times[0], result.expression_names,
                                      result.expressions)
            fps = float(result.video["fps"])
            write_live_link(curves, tmp / "livelink.csv", fps=fps,
                            head_rotation=head_angles(result.rotvecs))
        if preview:
            if model is None:
                raise InvalidInputError("the preview needs the model")
            from facefit.video.preview import write_preview

            write_preview(result, model, tmp / "preview.mp4", progress=progress)
    return out_dir
