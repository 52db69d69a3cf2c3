"""Expression curves: per-frame blendshape weights read from CSV files.

Two layouts are recognised from the header:

facefit ``coefficients.csv`` (written by ``facefit track``)
    ``frame,scale,rotvec_x,rotvec_y,rotvec_z,translation_x,translation_y,translation_z``,
    then one column per model expression name. ``frame`` is a label (the frame's file
    stem). The pose columns may be left out altogether (``frame`` then the expression
    columns: no head pose). An optional ``time`` column gives seconds; without it frame
    ``k`` (0-based) is at ``k / fps``.

Apple Live Link Face CSV (Epic's iOS app)
    ``Timecode,BlendShapeCount``, the 52 ARKit names in PascalCase (``EyeBlinkLeft`` ...),
    then the head and eye rotations ``HeadYaw ... RightEyeRoll``. ``Timecode`` is
    ``HH:MM:SS:FF.fff``: frame ``FF`` at ``fps`` frames per second plus the sub-frame
    fraction ``.fff``. Times are shifted so that the first row is at 0 s.

Pose columns (facefit's similarity transform, Live Link's head/eye rotations) are kept
apart from the expression weights in :attr:`ExpressionCurves.pose`;
:func:`facefit.animation.gltf.head_pose` turns facefit's into a glTF head animation.
Weights outside ``[0, 1]`` are reported by column and frame (Blender clamps them). Writing
curves as a Live Link Face CSV is :func:`facefit.animation.livelink.write_live_link`.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import math
import re
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.animation.names import LIVE_LINK_NAMES, LIVE_LINK_POSE_NAMES, NameMap, name_map
from facefit.errors import FileFormatError, InvalidInputError
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

#: Pose columns of facefit's ``coefficients.csv``, after ``frame``.
FACEFIT_POSE_NAMES: tuple[str, ...] = (
    "scale", "rotvec_x", "rotvec_y", "rotvec_z",
    "translation_x", "translation_y", "translation_z",
)

#: Largest accepted |weight|: far beyond any blendshape or PCA coefficient, and small
#: enough that weight × offset stays finite in the float32 of glTF and PLY files.
MAX_ABS_WEIGHT = 1e3
#: Weights outside this range are accepted with a warning (blendshapes live in [0, 1]).
USUAL_WEIGHT_RANGE = (-1.0, 2.0)
#: Accepted frame rates (frames per second).
FPS_RANGE = (1e-3, 1e6)
#: Largest accepted |time| (s, about 116 days): keyframe times stay exact to a
#: millisecond in glTF's float32.
MAX_TIME_S = 1e7

_TIMECODE = re.compile(r"^\s*(\d+):(\d{1,2}):(\d{1,2})[:;](\d+)(\.\d+)?\s*$")


@dataclasses.dataclass(frozen=True)
class ExpressionCurves:
    """Expression weights over time.

    Attributes
    ----------
    times : (T,) float64
        Seconds, strictly increasing, starting where the file starts (0 for Live Link).
    names : list of str
        One name per weight column, spelled as in the file.
    weights : (T, n) float64
        Blendshape weights (usually in ``[0, 1]``).
    pose_names : list of str
        Names of the pose columns (not blendshapes).
    pose : (T, k) float64
        Pose values (facefit: scale, rotation vector in radians, translation in the frame's
        units; Live Link: head/eye yaw, pitch, roll).
    frames : list of str
        A label per row: facefit's ``frame`` column or Live Link's timecode.
    source : str
        The file read ("" when built in memory).
    fmt : str
        ``"facefit"``, ``"live_link"`` or ``"array"``.
    """

    times: np.ndarray
    names: list[str]
    weights: np.ndarray
    pose_names: list[str] = dataclasses.field(default_factory=list)
    pose: np.ndarray | None = None
    frames: list[str] = dataclasses.field(default_factory=list)
    source: str = ""
    fmt: str = "array"

    def __post_init__(self):
        times = np.asarray(self.times, dtype=np.float64).reshape(-1)
        weights = np.asarray(self.weights, dtype=np.float64)
        names = [str(n) for n in self.names]
        if weights.ndim != 2 or weights.shape != (times.size, len(names)):
            raise InvalidInputError(f"weights must have shape (T, n) = ({times.size}, "
                                    f"{len(names)}), got {weights.shape}")
        pose = (np.zeros((times.size, 0)) if self.pose is None
                else np.asarray(self.pose, dtype=np.float64))
        if pose.shape != (times.size, len(self.pose_names)):
            raise InvalidInputError(f"pose must have shape ({times.size}, "
                                    f"{len(self.pose_names)}), got {pose.shape}")
        check_times(times)
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "weights", weights)
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "pose", pose)
        object.__setattr__(self, "pose_names", [str(n) for n in self.pose_names])
        object.__setattr__(self, "frames", [str(f) for f in self.frames]
                           or [str(k) for k in range(times.size)])

    @property
    def n_frames(self) -> int:
        return self.times.size

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return float(self.times[-1] - self.times[0]) if self.times.size else 0.0


def check_fps(fps) -> float:
    """``fps`` as a float; :class:`InvalidInputError` unless it is a number in
    :data:`FPS_RANGE`."""
    if isinstance(fps, bool) or not isinstance(fps, int | float | np.integer | np.floating) \
            or not math.isfinite(fps) or not FPS_RANGE[0] <= fps <= FPS_RANGE[1]:
        raise InvalidInputError(f"fps must be a number from {FPS_RANGE[0]:g} to "
                                f"{FPS_RANGE[1]:g} frames per second, got {fps!r}")
    return float(fps)


def check_weights(weights: np.ndarray, where: str = "") -> None:
    """Raise :class:`InvalidInputError` unless every weight ``(T, n)`` is finite and within
    ±:data:`MAX_ABS_WEIGHT`; log a warning for weights outside :data:`USUAL_WEIGHT_RANGE`.

    ``where`` prefixes the messages (e.g. the file name).
    """
    weights = np.asarray(weights, dtype=np.float64)
    prefix = f"{where}: " if where else ""
    bad = ~np.isfinite(weights) | (np.abs(weights) > MAX_ABS_WEIGHT)
    if bad.any():
        t, j = (int(i) for i in np.argwhere(bad)[0])
        kind = "NaN or inf" if not np.isfinite(weights[t, j]) else f"{weights[t, j]:g}"
        raise InvalidInputError(f"{prefix}weights contain {kind} (frame {t}, curve {j}); "
                                f"expected finite weights within ±{MAX_ABS_WEIGHT:g}")
    lo, hi = USUAL_WEIGHT_RANGE
    unusual = (weights < lo) | (weights > hi)
    if unusual.any():
        log.warning("%s%d weight(s) outside [%g, %g] (from %.4g to %.4g); blendshapes usually "
                    "stay in [0, 1]", prefix, int(unusual.sum()), lo, hi,
                    float(weights.min()), float(weights.max()))


def check_times(times: np.ndarray) -> None:
    """Raise :class:`InvalidInputError` unless ``times`` is finite, within
    ±:data:`MAX_TIME_S` and strictly increasing."""
    if not np.all(np.isfinite(times)):
        raise InvalidInputError("times contain NaN or inf")
    if times.size and np.abs(times).max() > MAX_TIME_S:
        raise InvalidInputError(f"times must lie within ±{MAX_TIME_S:g} s, found "
                                f"{np.abs(times).max():.6g} s (is the frame rate right?)")
    steps = np.diff(times)
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0])
        raise InvalidInputError(f"times must increase strictly, but frame {k + 1} is at "
                                f"{times[k + 1]:.6g} s after frame {k} at {times[k]:.6g} s")


@dataclasses.dataclass(frozen=True)
class MappedCurves:
    """Curves mapped onto a model's expressions (see :func:`map_curves_to_model`).

    Attributes
    ----------
    weights : (T, n_ex) float64
        Weights in the model's expression order; zero where no column drives one.
    times : (T,) float64
        Seconds.
    expression_names : list of str
        The model's expression names.
    unmapped : list of str
        Curve columns that matched no model expression (reported, not used).
    missing : list of str
        Model expressions that no column drives (kept at zero).
    mapping : NameMap
        The full name matching.
    """

    weights: np.ndarray
    times: np.ndarray
    expression_names: list[str]
    unmapped: list[str]
    missing: list[str]
    mapping: NameMap


def map_curves_to_model(curves: ExpressionCurves, model: FaceModel) -> MappedCurves:
    """Map curve columns onto ``model``'s expressions by name (any spelling).

    ARKit camelCase, Live Link PascalCase and ICT ``_L``/``_R`` names are matched with
    :func:`facefit.animation.names.name_map`. Columns that match nothing are logged as a
    warning and returned in :attr:`MappedCurves.unmapped`.

    Raises
    ------
    InvalidInputError
        When not a single column matches a model expression.
    """
    mapping = name_map(curves.names, model.expression_names)
    where = f"{curves.source}: " if curves.source else ""
    if curves.names and not mapping.pairs:
        raise InvalidInputError(
            f"{where}none of the {len(curves.names)} curve columns "
            f"({preview_names(curves.names)}) matches an expression of model "
            f"{model.name!r} ({preview_names(model.expression_names)})"
        )
    if mapping.unmapped:
        log.warning("%s%d curve column(s) match no expression of %s and are ignored: %s",
                    where, len(mapping.unmapped), model.name, ", ".join(mapping.unmapped))
    if mapping.missing:
        log.info("%d model expression(s) have no curve and stay at 0: %s",
                 len(mapping.missing), ", ".join(mapping.missing))
    return MappedCurves(mapping.apply(curves.weights), curves.times.copy(),
                        list(model.expression_names), mapping.unmapped, mapping.missing,
                        mapping)


def preview_names(names, n: int = 6) -> str:
    """The first ``n`` of ``names``, comma-separated, with ", ..." when there are more."""
    names = list(names)
    return ", ".join(names[:n]) + (", ..." if len(names) > n else "")


# --------------------------------------------------------------------------- reading
def read_curves(path: str | PathLike, *, fps: float = 30.0) -> ExpressionCurves:
    """Read a facefit ``coefficients.csv`` or a Live Link Face CSV.

    Parameters
    ----------
    path
        The CSV file.
    fps : float, keyword-only
        Frames per second: the rate of facefit rows without a ``time`` column, and the
        timecode frame rate of a Live Link file.

    Raises
    ------
    FileFormatError
        Unknown layout, missing columns, empty file, a cell that is not a finite number, a
        weight beyond ±:data:`MAX_ABS_WEIGHT`, a malformed timecode or times that do not
        increase or lie beyond :data:`MAX_TIME_S`; the message names the file, row and
        column. Weights outside :data:`USUAL_WEIGHT_RANGE` are logged as a warning.
    InvalidInputError
        ``fps`` outside :data:`FPS_RANGE`.
    """
    path = Path(path)
    fps = check_fps(fps)
    header, rows, lines = _read_table(path)
    try:
        if "Timecode" in header and "BlendShapeCount" in header:
            curves = _live_link(path, header, rows, lines, fps)
        elif header[0].strip().lower() == "frame":
            curves = _facefit(path, header, rows, lines, fps)
        else:
            raise FileFormatError(
                path, "expected a facefit coefficients.csv (first column 'frame') or a Live "
                      "Link Face CSV (columns 'Timecode', 'BlendShapeCount'), found columns "
                      f"{preview_names(header)}")
    except InvalidInputError as exc:  # e.g. times beyond MAX_TIME_S
        raise FileFormatError(path, str(exc)) from None
    weights = curves.weights
    bad = ~np.isfinite(weights) | (np.abs(weights) > MAX_ABS_WEIGHT)
    if bad.any():
        r, c = (int(i) for i in np.argwhere(bad)[0])
        raise FileFormatError(path, f"row {r + 1} (frame {curves.frames[r]!r}), column "
                                    f"{curves.names[c]!r}: expected a weight within "
                                    f"±{MAX_ABS_WEIGHT:g}, found {weights[r, c]:g}")
    warn_outside_unit_range(curves)
    return curves


def _runs(rows: np.ndarray, labels: list[str], limit: int = 3) -> str:
    """``rows`` (sorted indices) as frame ranges ``'f3–f7, f9'`` (first ``limit`` runs)."""
    breaks = np.flatnonzero(np.diff(rows) > 1)
    starts = np.r_[rows[0], rows[breaks + 1]]
    ends = np.r_[rows[breaks], rows[-1]]
    text = [labels[a] if a == b else f"{labels[a]}–{labels[b]}"
            for a, b in zip(starts[:limit], ends[:limit], strict=True)]
    return ", ".join(text) + (", …" if len(starts) > limit else "")


def outside_unit_range(curves: ExpressionCurves, *, limit: int = 6) -> str | None:
    """A description of the weights outside ``[0, 1]``, by column and frames, or ``None``.

    E.g. ``"jawOpen (12 frames: 3–7, 20–26; 1.31 max), mouthClose (1 frame: 4; -0.02
    min)"``; frames are the rows' labels (facefit's ``frame`` column, Live Link timecodes).
    At most ``limit`` columns are named, the worst first.
    """
    w = curves.weights
    outside = (w < 0.0) | (w > 1.0)
    columns = np.flatnonzero(outside.any(axis=0))
    if columns.size == 0:
        return None
    excess = np.maximum(w - 1.0, -w).max(axis=0)
    columns = columns[np.argsort(-excess[columns], kind="stable")]
    parts = []
    for j in columns[:limit]:
        rows = np.flatnonzero(outside[:, j])
        low, high = w[:, j].min(), w[:, j].max()
        extreme = f"{high:.3g} max" if high - 1.0 >= -low else f"{low:.3g} min"
        parts.append(f"{curves.names[j]} ({len(rows)} frame{'s' if len(rows) > 1 else ''}: "
                     f"{_runs(rows, curves.frames)}; {extreme})")
    more = f", and {columns.size - limit} more column(s)" if columns.size > limit else ""
    return ", ".join(parts) + more


def warn_outside_unit_range(curves: ExpressionCurves) -> None:
    """Log a warning naming the columns and frames whose weights leave ``[0, 1]``.

    Blender clamps morph-target (shape key) weights to ``[0, 1]`` on import, three.js and
    most engines do not, so such a rig plays differently in different tools.
    """
    text = outside_unit_range(curves)
    if text:
        where = f"{curves.source}: " if curves.source else ""
        log.warning("%sweights outside [0, 1] in %s; Blender clamps them to [0, 1], three.js "
                    "does not", where, text)


def _read_table(path: Path) -> tuple[list[str], list[list[str]], list[int]]:
    try:
        with path.open(newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f)
            header = next(reader, None)
            rows, lines = [], []
            for row in reader:
                if row and any(cell.strip() for cell in row):
                    rows.append(row)
                    lines.append(reader.line_num)
    except FileNotFoundError:
        raise FileFormatError(path, "no such file") from None
    except IsADirectoryError:
        raise FileFormatError(path, "expected a CSV file, found a folder") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise FileFormatError(path, f"not a readable UTF-8 CSV file ({exc})") from None
    if not header or not any(h.strip() for h in header):
        raise FileFormatError(path, "empty file: expected a header row and at least one data row")
    header = [h.strip() for h in header]
    # Some exporters end every line with a comma: an empty last column everywhere.
    if header[-1] == "" and all(len(r) == len(header) and not r[-1].strip() for r in rows):
        header = header[:-1]
        rows = [r[:-1] for r in rows]
    blank = [i for i, h in enumerate(header) if not h]
    if blank:
        raise FileFormatError(path, f"line 1: column {blank[0] + 1} has an empty name")
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise FileFormatError(path, f"line 1: duplicate column name(s) {dupes}")
    if not rows:
        raise FileFormatError(path, "no data rows: expected at least one row after the header")
    for k, (row, line) in enumerate(zip(rows, lines, strict=True)):
        if len(row) != len(header):
            raise FileFormatError(path, f"row {k + 1} (line {line}): expected {len(header)} "
                                        f"fields like the header, found {len(row)}")
    return header, rows, lines


def _numbers(path: Path, header: list[str], rows: list[list[str]], lines: list[int],
             columns: list[str]) -> np.ndarray:
    """The named columns as a ``(T, len(columns))`` float64 array of finite values."""
    index = [header.index(c) for c in columns]
    cells = np.array(rows, dtype=object)[:, index] if index else np.zeros((len(rows), 0), object)
    try:
        values = cells.astype(np.float64)
    except (TypeError, ValueError):
        values = None
    if values is not None:
        bad = ~np.isfinite(values)
    else:
        # Only on the error path: find the first cell that is not a number.
        def is_number(cell: str) -> bool:
            try:
                float(cell)
            except ValueError:
                return False
            return True

        bad = ~np.vectorize(is_number, otypes=[bool])(cells)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        kind = "a finite number" if values is not None else "a number"
        raise FileFormatError(path, f"row {r + 1} (line {lines[r]}), column {columns[c]!r}: "
                                    f"expected {kind}, found {rows[r][index[c]]!r}")
    return values


def _check_increasing(path: Path, times: np.ndarray, lines: list[int], column: str) -> None:
    steps = np.diff(times)
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise FileFormatError(
            path, f"row {k + 1} (line {lines[k]}), column {column!r}: time must increase, "
                  f"but {times[k]:.6g} s follows {times[k - 1]:.6g} s")


def _facefit(path: Path, header: list[str], rows: list[list[str]], lines: list[int],
             fps: float) -> ExpressionCurves:
    missing = [c for c in FACEFIT_POSE_NAMES if c not in header]
    pose_names = [] if len(missing) == len(FACEFIT_POSE_NAMES) else list(FACEFIT_POSE_NAMES)
    if missing and pose_names:
        raise FileFormatError(path, f"line 1: missing column(s) {missing}; a facefit "
                                    f"coefficients.csv has frame,{','.join(FACEFIT_POSE_NAMES)},"
                                    "<expression names> (or frame,<expression names> without "
                                    "a pose)")
    reserved = {header[0], "time", *FACEFIT_POSE_NAMES}
    names = [h for h in header if h not in reserved]
    if not names:
        raise FileFormatError(path, "line 1: no expression columns after the "
                                    + ("pose columns" if pose_names else "frame column"))
    weights = _numbers(path, header, rows, lines, names)
    pose = _numbers(path, header, rows, lines, pose_names)
    if "time" in header:
        times = _numbers(path, header, rows, lines, ["time"])[:, 0]
        _check_increasing(path, times, lines, "time")
    else:
        times = np.arange(len(rows)) / fps
    frames = [row[0] for row in rows]
    return ExpressionCurves(times, names, weights, pose_names, pose, frames, str(path),
                            "facefit")


def _live_link(path: Path, header: list[str], rows: list[list[str]], lines: list[int],
               fps: float) -> ExpressionCurves:
    missing = [c for c in LIVE_LINK_NAMES if c not in header]
    if missing:
        raise FileFormatError(path, f"line 1: missing Live Link Face blendshape column(s) "
                                    f"{preview_names(missing, 8)} ({len(missing)} of 52)")
    pose_names = [c for c in LIVE_LINK_POSE_NAMES if c in header]
    reserved = {"Timecode", "BlendShapeCount", *pose_names}
    # Extra columns are kept as curves so that map_curves_to_model reports them.
    names = [h for h in header if h not in reserved]
    weights = _numbers(path, header, rows, lines, names)
    pose = _numbers(path, header, rows, lines, pose_names)
    _numbers(path, header, rows, lines, ["BlendShapeCount"])
    column = header.index("Timecode")
    frames = [row[column].strip() for row in rows]
    times = np.empty(len(rows))
    frame_limit = math.ceil(fps)
    for k, code in enumerate(frames):
        match = _TIMECODE.match(code)
        if match is None:
            raise FileFormatError(path, f"row {k + 1} (line {lines[k]}), column 'Timecode': "
                                        f"expected HH:MM:SS:FF.fff, found {code!r}")
        hours, minutes, seconds, frame = (int(g) for g in match.groups()[:4])
        if minutes > 59 or seconds > 59 or frame >= frame_limit:
            raise FileFormatError(
                path, f"row {k + 1} (line {lines[k]}), column 'Timecode': {code!r} is not a "
                      f"valid timecode at {fps:g} fps (frame must be < {frame_limit}; pass the "
                      "recording's frame rate as fps)")
        subframe = float(match.group(5) or 0.0)
        times[k] = hours * 3600 + minutes * 60 + seconds + (frame + subframe) / fps
    _check_increasing(path, times, lines, "Timecode")
    return ExpressionCurves(times - times[0], names, weights, pose_names, pose, frames,
                            str(path), "live_link")
