"""Curves as an Apple Live Link Face CSV (Epic's iOS app; the layout
:func:`facefit.animation.curves.read_curves` reads back).
"""

from __future__ import annotations

import logging
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.animation.curves import ExpressionCurves, check_fps, preview_names
from facefit.animation.names import LIVE_LINK_NAMES, LIVE_LINK_POSE_NAMES, NameMap, name_map
from facefit.errors import InvalidInputError

log = logging.getLogger(__name__)

#: ``BlendShapeCount`` of Live Link Face files: 52 blendshapes and 9 head/eye rotations.
LIVE_LINK_SHAPE_COUNT = len(LIVE_LINK_NAMES) + len(LIVE_LINK_POSE_NAMES)


def live_link_timecodes(times: np.ndarray, fps: float) -> list[str]:
    """``HH:MM:SS:FF.fff`` timecodes of ``times`` (s, ``>= 0``) at ``fps`` frames per second.

    The inverse of the reader: ``t = HH·3600 + MM·60 + SS + (FF + 0.fff) / fps``, exact to
    half a thousandth of a frame.
    """
    t = np.asarray(times, dtype=np.float64)
    seconds = np.floor(t).astype(np.int64)
    milliframes = np.round((t - seconds) * fps * 1000).astype(np.int64)
    carry = milliframes >= round(fps * 1000)  # rounded up to the next second
    seconds[carry] += 1
    milliframes[carry] = 0
    frame, sub = np.divmod(milliframes, 1000)
    return [f"{s // 3600:02d}:{s // 60 % 60:02d}:{s % 60:02d}:{f:02d}.{m:03d}"
            for s, f, m in zip(seconds.tolist(), frame.tolist(), sub.tolist(), strict=True)]


def write_live_link(curves: ExpressionCurves, path: str | PathLike, *, fps: float = 60.0,
                    overwrite: bool = False, head_rotation: np.ndarray | None = None
                    ) -> NameMap:
    """Write curves as an Apple Live Link Face CSV (the layout :func:`read_curves` reads).

    Columns ``Timecode, BlendShapeCount``, the 52 Live Link blendshapes (any spelling of the
    curve names is matched, see :func:`facefit.animation.names.name_map`; shapes without a
    curve are 0) and the 9 head and eye rotations (0 unless ``head_rotation`` gives the
    head's). Times start at ``00:00:00:00.000``; reading the file back with the same
    ``fps`` gives the same times (to a thousandth of a frame) and weights (to 1e-7).

    Parameters
    ----------
    curves : ExpressionCurves
    path : str or PathLike
        The ``.csv`` to write (atomically).
    fps : float, keyword-only
        The timecodes' frame rate.
    overwrite : bool, keyword-only
        Replace an existing file.
    head_rotation : (T, 3) array, keyword-only, optional
        ``HeadYaw, HeadPitch, HeadRoll`` per row in radians (the eye rotations stay 0).

    Returns
    -------
    NameMap
        How curve columns became Live Link columns (``unmapped``: columns left out).
    """
    from facefit._atomic import atomic_path, check_output_file

    fps = check_fps(fps)
    path = Path(path)
    mapping = name_map(curves.names, LIVE_LINK_NAMES)
    if curves.names and not mapping.pairs:
        raise InvalidInputError(f"none of the curve columns ({preview_names(curves.names)}) is an "
                                "ARKit blendshape; nothing to write to Live Link")
    check_output_file(path, overwrite=overwrite)
    weights = mapping.apply(curves.weights)
    codes = live_link_timecodes(curves.times - curves.times[0], fps)
    header = ["Timecode", "BlendShapeCount", *LIVE_LINK_NAMES, *LIVE_LINK_POSE_NAMES]
    rotations = np.zeros((curves.n_frames, len(LIVE_LINK_POSE_NAMES)))
    if head_rotation is not None:
        head = np.asarray(head_rotation, dtype=np.float64)
        if head.shape != (curves.n_frames, 3) or not np.all(np.isfinite(head)):
            raise InvalidInputError(f"head_rotation must be ({curves.n_frames}, 3) finite "
                                    f"yaw, pitch, roll; got {head.shape}")
        rotations[:, :3] = head
    # one C-level format per row instead of a Python loop over cells
    row_format = ",".join(["%.7g"] * (len(LIVE_LINK_NAMES) + len(LIVE_LINK_POSE_NAMES)))
    lines = [",".join(header)]
    lines.extend(f"{code},{LIVE_LINK_SHAPE_COUNT},{row_format % tuple(w)}"
                 for code, w in zip(codes, np.hstack([weights, rotations]).tolist(),
                                    strict=True))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    if mapping.unmapped:
        log.warning("%d curve column(s) are not ARKit blendshapes and were left out: %s",
                    len(mapping.unmapped), ", ".join(mapping.unmapped))
    return mapping
