"""Intake of scans, frames and landmarks, shared by personalisation and tracking.

Everything a fit receives passes through here once, the same way: a scan given as a path is
loaded in the requested units (millimetres from then on), named after its file (or after
its position), checked against the model's size and indexed for closest-point queries; its
landmarks, a file or an array in the scan's own units, become millimetres in file row order
(68 iBUG rows or the inner 51) and are checked to lie on the scan. Fit results go back to a
scan's own frame and file units through :func:`in_scan_units`.
"""

from __future__ import annotations

import dataclasses
import glob
from collections.abc import Sequence
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FacefitError, InvalidInputError
from facefit.fitting.checks import check_landmarks_on_scan, check_scan_size
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.landmarks import landmark_rows, read_landmarks
from facefit.geometry.scan import SCAN_SUFFIXES, Scan, load_scan
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel

#: Relative weight of the 17 jaw-contour landmarks: annotators place them on the visible
#: outline, which slides over the jaw with the view; the inner 51 are surface features.
CONTOUR_LANDMARK_WEIGHT = 0.25


@dataclasses.dataclass
class ScanInput:
    """One scan or frame, ready to fit.

    Attributes
    ----------
    name : str
        File stem, or ``<prefix><position>`` for a scan given in memory.
    scan : Scan
        Vertices in mm, in the scan's own frame.
    index : ClosestPoints
        Closest-point queries on the scan.
    landmarks : (L, 3), optional
        The given landmarks in mm, scan frame, file row order (68 or 51 rows; NaN rows are
        undefined points).
    """

    name: str
    scan: Scan
    index: ClosestPoints
    landmarks: np.ndarray | None = None

    @property
    def where(self) -> str:
        """How messages name this scan: its file, else its name."""
        return str(self.scan.path or self.name)


def as_scan(source: Scan | str | PathLike, units: str) -> Scan:
    """``source`` itself when it is a :class:`Scan`, else the scan file read in ``units``."""
    return source if isinstance(source, Scan) else load_scan(source, units=units)


def scan_name(scan: Scan, position: int, *, prefix: str = "scan", digits: int = 2) -> str:
    """The scan's file stem, or ``prefix`` and ``position`` (``digits`` wide, zero-padded)
    for a scan without a file."""
    return scan.path.stem if scan.path is not None else f"{prefix}{position:0{digits}d}"


def landmarks_in_mm(scan: Scan, landmarks) -> np.ndarray:
    """Scan landmarks ``(L, 3)`` in mm, file row order, from a landmark file or an array in
    the scan's units."""
    if isinstance(landmarks, (str, PathLike)):
        return read_landmarks(landmarks) * scan.to_mm
    return np.asarray(landmarks, dtype=np.float64) * scan.to_mm


def landmark_source(landmarks, scan: Scan, name: str) -> str:
    """How to name a scan's landmarks in a message: their file, else after the scan."""
    if isinstance(landmarks, (str, PathLike)):
        return str(landmarks)
    return f"landmarks of {scan.path or name}"


def read_scan_input(source: Scan | str | PathLike, landmarks, model: FaceModel, *,
                    units: str, position: int, prefix: str = "scan", digits: int = 2
                    ) -> ScanInput:
    """Load, name, check and index one scan, with its landmarks (``None``, a file or an
    ``(L, 3)`` array in the scan's units); ``prefix`` and ``digits`` name a scan without a
    file (see :func:`scan_name`).

    Raises
    ------
    InvalidInputError
        When the scan's size does not fit the model in the given units, or landmarks are
        given for a model without the ``ibug68`` set.
    FittingError
        When the landmarks lie off the scan (the message names their file).
    """
    scan = as_scan(source, units)
    name = scan_name(scan, position, prefix=prefix, digits=digits)
    check_scan_size(scan, model, str(scan.path or name))
    index = ClosestPoints.from_scan(scan)
    points = None
    if landmarks is not None:
        require_ibug68(model)
        points = landmarks_in_mm(scan, landmarks)
        landmark_rows(len(points))   # 68 or 51 rows, else a clear error
        check_landmarks_on_scan(points, index, landmark_source(landmarks, scan, name))
    return ScanInput(name, scan, index, points)


def landmark_pairs(model: FaceModel, points: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The defined scan landmarks ``(L', 3)``, their model vertex ids ``(L',)`` and their
    relative weights ``(L',)`` (:data:`CONTOUR_LANDMARK_WEIGHT` on the jaw contour).

    Raises
    ------
    InvalidInputError
        When the model has no ``ibug68`` landmark set.
    """
    require_ibug68(model)
    rows = landmark_rows(len(points))
    ids = model.landmarks["ibug68"][rows]
    defined = (ids >= 0) & np.all(np.isfinite(points), axis=1)  # inactive .pp points are NaN
    weights = np.where(rows < 17, CONTOUR_LANDMARK_WEIGHT, 1.0)
    return points[defined], ids[defined], weights[defined]


def require_ibug68(model: FaceModel) -> None:
    """Raise :class:`InvalidInputError` unless ``model`` has the ``ibug68`` landmark set."""
    if "ibug68" not in model.landmarks:
        raise InvalidInputError(f"landmarks were given but model {model.name!r} has no "
                                f"'ibug68' landmark set")


def full_landmarks(points: np.ndarray) -> np.ndarray:
    """Landmarks in file row order ``(L, 3)`` as all 68 iBUG rows ``(68, 3)``, NaN where
    undefined."""
    full = np.full((68, 3), np.nan)
    full[landmark_rows(len(points))] = points
    return full


def neutral_index(neutral, scans: Sequence[Scan], names: Sequence[str]) -> int | None:
    """The index of the designated neutral scan, or ``None``.

    ``neutral`` is an index, a scan file or name, ``"auto"`` (the one scan whose name
    contains "neutral"; none when no name or several do) or ``None``.

    Raises
    ------
    InvalidInputError
        For an index out of range or a file or name that is not one of the scans.
    """
    if neutral is None:
        return None
    if isinstance(neutral, (int, np.integer)) and not isinstance(neutral, bool):
        if not 0 <= neutral < len(scans):
            raise InvalidInputError(f"neutral scan index {neutral} is out of range for "
                                    f"{len(scans)} scans")
        return int(neutral)
    if neutral == "auto":
        matches = [k for k, n in enumerate(names) if "neutral" in n.lower()]
        return matches[0] if len(matches) == 1 else None
    wanted = Path(neutral)
    for k, scan in enumerate(scans):
        if scan.path is not None and Path(scan.path).resolve() == wanted.resolve():
            return k
    matches = [k for k, n in enumerate(names) if n in (str(neutral), wanted.stem)]
    if len(matches) == 1:
        return matches[0]
    raise InvalidInputError(f"--neutral {neutral}: not one of the given scans "
                            f"({', '.join(names)})")


def expand_frames(items: Sequence[str | PathLike]) -> list[Path]:
    """Frame files from files, folders (their scan files) and glob patterns, in name order.

    Raises
    ------
    FacefitError
        When an item matches nothing.
    """
    paths: list[Path] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.suffix.lower() in SCAN_SUFFIXES)
            if not found:
                raise FacefitError(f"{path}: folder holds no scan files "
                                   f"({', '.join(SCAN_SUFFIXES)})")
            paths.extend(found)
        elif path.exists():
            paths.append(path)
        else:
            matches = sorted(Path(p) for p in glob.glob(str(item)))
            if not matches:
                raise FacefitError(f"{item}: no such file, folder or matching pattern")
            paths.extend(matches)
    return paths


def in_scan_units(scan: Scan, pose: Similarity, vertices: np.ndarray) -> np.ndarray:
    """Model-frame vertices ``(N, 3)`` (mm) in ``scan``'s own frame and file units."""
    return pose.apply(vertices) / scan.to_mm
