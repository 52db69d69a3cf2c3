"""Landmark files and the iBUG-68 row conventions.

facefit's landmarks are the 68 iBUG / Multi-PIE points (or the "inner 51", iBUG 18-68,
that FLAME-based tools use), one ``x y z`` row each, in the frame and units of their scan.
This module reads such files (:func:`read_landmarks`) and says which iBUG rows a file's
rows are (:func:`landmark_rows`) and how much each row moves with expression
(:data:`IBUG_STABILITY_WEIGHTS`). It needs nothing but numpy: the fitting of a pose to
landmarks lives with the other alignments in :mod:`facefit.geometry.alignment`.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError, InvalidInputError

__all__ = [
    "IBUG_STABILITY_WEIGHTS",
    "INNER51_ROWS",
    "MAX_LANDMARK_FILE_BYTES",
    "landmark_rows",
    "read_landmarks",
]

#: Rows of the 68 iBUG landmarks that make up the "inner 51" set (iBUG 18-68, 1-based), the
#: one FLAME-based tools use: eyebrows, nose, eyes and mouth without the jaw contour.
INNER51_ROWS = np.arange(17, 68)


def _ibug_stability_weights() -> np.ndarray:
    """(68,) default landmark weights: how little each iBUG point moves with expression.

    Eye corners and the nose (rows 27-47) are nearly rigid; brows (17-26) move with brow
    raises, the mouth (48-67) and the jaw contour (0-16, also ill-defined on a 3D surface)
    move with speech and smiles.
    """
    w = np.empty(68)
    w[0:17] = 0.1
    w[17:27] = 0.3
    w[27:48] = 1.0
    w[48:68] = 0.2
    return w


IBUG_STABILITY_WEIGHTS = _ibug_stability_weights()


#: Largest landmark file read (bytes): 68 rows of text take about 3 kB.
MAX_LANDMARK_FILE_BYTES = 10_000_000


def read_landmarks(path: str | PathLike) -> np.ndarray:
    """Read 3D landmarks from ``.txt`` (rows ``x y z``), ``.npy`` or MeshLab ``.pp``.

    Parameters
    ----------
    path : path
        The file. ``.txt``/``.csv`` may use whitespace or commas; ``.pp`` is MeshLab's picked
        points XML (``<point x= y= z= name= active=/>``, in file order; inactive points are
        returned as NaN so row positions keep their meaning).

    Returns
    -------
    (L, 3) float64
        Landmarks in the file's frame and units.

    Raises
    ------
    FileFormatError
        Missing, empty, oversized or malformed file; not 68 or 51 rows; fewer than 4
        defined landmarks, or landmarks that coincide or lie on a line; entity declarations
        in a ``.pp`` file. The message names the landmark file.
    """
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(p, "landmark file not found")
    if p.stat().st_size > MAX_LANDMARK_FILE_BYTES:
        raise FileFormatError(p, f"{p.stat().st_size:,} bytes is far too large for a landmark "
                                 f"file (at most {MAX_LANDMARK_FILE_BYTES:,})")
    suffix = p.suffix.lower()
    if suffix == ".npy":
        try:
            arr = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise FileFormatError(p, f"expected a numeric .npy array: {exc}") from exc
    elif suffix == ".pp":
        arr = _read_pp(p)
    elif suffix in {".txt", ".csv", ".lmk", ".xyz"}:
        try:
            text = p.read_text().replace(",", " ")
            rows = [ln.split() for ln in text.splitlines() if ln.strip() and ln[0] != "#"]
            arr = np.array(rows, dtype=np.float64) if rows else np.zeros((0, 3))
        except (ValueError, UnicodeDecodeError) as exc:
            raise FileFormatError(p, f"expected rows of three numbers 'x y z': {exc}") from exc
    else:
        raise FileFormatError(p, f"unsupported landmark extension {suffix!r}; "
                                 "expected .txt, .npy or .pp")
    arr = np.asarray(arr, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise FileFormatError(p, f"expected (L, 3) landmarks, found shape {arr.shape}")
    if len(arr) == 0:
        raise FileFormatError(p, "no landmarks in file")
    if np.isinf(arr).any():
        raise FileFormatError(p, "expected finite coordinates, found inf")
    if len(arr) not in (68, 51):
        raise FileFormatError(p, f"expected 68 (iBUG) or 51 (inner iBUG 18-68) landmarks, "
                                 f"found {len(arr)} rows")
    defined = arr[np.all(np.isfinite(arr), axis=1)]
    if len(defined) < 4:
        raise FileFormatError(p, f"only {len(defined)} of {len(arr)} landmarks are defined "
                                 "(not NaN or inactive); need at least 4")
    spread = np.linalg.svd(defined - defined.mean(0), compute_uv=False)
    if spread[0] == 0 or spread[1] <= 1e-6 * spread[0]:
        raise FileFormatError(p, "the landmarks coincide or lie on one line; expected points "
                                 "spread over a face")
    return arr


def _read_pp(path: Path) -> np.ndarray:
    data = path.read_bytes()
    if b"<!ENTITY" in data.upper():
        raise FileFormatError(path, "XML entity declarations are not allowed in a .pp file "
                                    "(MeshLab writes none)")
    try:
        root = ET.fromstring(data)
    except ET.ParseError as exc:
        raise FileFormatError(path, f"expected MeshLab .pp XML: {exc}") from exc
    points = root.findall(".//point")
    if not points:
        raise FileFormatError(path, "expected <point x= y= z=> elements, found none")
    out = np.full((len(points), 3), np.nan)
    for i, pt in enumerate(points):  # a handful of XML elements, not mesh data
        try:
            xyz = [float(pt.attrib[k]) for k in ("x", "y", "z")]
        except (KeyError, ValueError) as exc:
            raise FileFormatError(path, f"point {i} lacks numeric x/y/z: {exc}") from exc
        if pt.attrib.get("active", "1") != "0":
            out[i] = xyz
    return out


def landmark_rows(n: int) -> np.ndarray:
    """Indices into the 68 iBUG landmarks of a file with ``n`` rows.

    Parameters
    ----------
    n : int
        68 (full iBUG/Multi-PIE) or 51 (inner 51: iBUG 18-68, 1-based).

    Returns
    -------
    (n,) int64

    Raises
    ------
    InvalidInputError
        Any other count.
    """
    if n == 68:
        return np.arange(68, dtype=np.int64)
    if n == 51:
        return INNER51_ROWS.astype(np.int64)
    raise InvalidInputError(
        f"expected 68 (iBUG) or 51 (inner iBUG 18-68) landmarks, got {n}"
    )
