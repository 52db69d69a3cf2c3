"""A fast, vectorised reader for the geometry of Wavefront OBJ files.

Only ``v`` and ``f`` lines matter to a face model; ``vt``/``vn`` indices after ``/`` are
dropped, polygons are fan-triangulated ``(a, b, c), (a, c, d), …`` in file order. Parsing
is done on the whole text with regular expressions and numpy, never line by line in Python,
so a 2.5 MB OBJ of 27k vertices reads in a few tens of milliseconds.
"""

from __future__ import annotations

import dataclasses
import re
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError
from facefit.models.formats._binary import read_bytes

_V_LINES = re.compile(rb"^v[ \t]+([^\r\n]*)", re.MULTILINE)
_F_LINES = re.compile(rb"^f[ \t]+([^\r\n]*)", re.MULTILINE)
_SLASH_PARTS = re.compile(rb"/[^\s]*")


@dataclasses.dataclass(frozen=True)
class ObjMesh:
    """Geometry of an OBJ file.

    Attributes
    ----------
    vertices : (N, 3) float64
        ``v`` coordinates in the file's units.
    faces : (T, 3) int64
        Fan-triangulated polygons, 0-based.
    face_to_polygon : (T,) int64
        Source polygon of each triangle.
    polygon_sizes : (P,) int64
        Corners per polygon.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_to_polygon: np.ndarray
    polygon_sizes: np.ndarray


def _parse_numbers(path: Path, text: bytes, dtype, what: str) -> np.ndarray:
    try:
        return np.array(text.split(), dtype=dtype)
    except ValueError as exc:
        raise FileFormatError(path, f"{what}: expected numbers, found {exc}") from None


def parse_obj_vertices(path: str | PathLike, data: bytes | None = None) -> np.ndarray:
    """``(N, 3)`` float64 ``v`` coordinates of an OBJ (extra columns such as colours dropped)."""
    path = Path(path)
    data = read_bytes(path) if data is None else data
    lines = _V_LINES.findall(data)
    if not lines:
        raise FileFormatError(path, "expected 'v x y z' lines of an OBJ file, found none")
    values = _parse_numbers(path, b"\n".join(lines), np.float64, "'v' lines")
    per_line = len(lines[0].split())
    if per_line < 3 or values.size != per_line * len(lines):
        raise FileFormatError(path, f"expected every 'v' line to hold {max(per_line, 3)} numbers, "
                                    f"found {values.size} numbers on {len(lines)} lines")
    return values.reshape(len(lines), per_line)[:, :3].copy()


def fan_triangulate(corners: np.ndarray, sizes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fan-triangulate polygons given as flat corner ids and corner counts.

    Parameters
    ----------
    corners : (sum(sizes),) int
        Vertex ids of all polygons, one polygon after another.
    sizes : (P,) int
        Corners per polygon, each ≥ 3.

    Returns
    -------
    faces : (T, 3) int64
        ``(c0, c_k, c_{k+1})`` for ``k = 1 … size-2``, polygons in order.
    face_to_polygon : (T,) int64
    """
    sizes = np.asarray(sizes, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    n_tri = sizes - 2
    polygon = np.repeat(np.arange(len(sizes)), n_tri)
    local = np.arange(n_tri.sum()) - np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
    first = starts[polygon]
    faces = np.stack([corners[first], corners[first + local + 1], corners[first + local + 2]], 1)
    return faces.astype(np.int64), polygon


def read_obj(path: str | PathLike) -> ObjMesh:
    """Read vertices and (triangulated) faces of an OBJ file.

    Raises
    ------
    FileFormatError
        When the file is missing, has no vertices, has malformed numbers, a polygon with
        fewer than three corners, or a face index outside the vertex list.
    """
    path = Path(path)
    data = read_bytes(path)
    vertices = parse_obj_vertices(path, data)
    lines = _F_LINES.findall(data)
    if not lines:
        raise FileFormatError(path, "expected 'f' lines of an OBJ file, found none")
    block = _SLASH_PARTS.sub(b"", b"\n".join(lines))
    # Corners per polygon from the token boundaries of the whole block at once.
    raw = np.frombuffer(block + b"\n", np.uint8)
    blank = (raw == ord(" ")) | (raw == ord("\t")) | (raw == ord("\n"))
    token_start = ~blank & np.concatenate([[True], blank[:-1]])
    line_of = np.cumsum(raw == ord("\n")) - (raw == ord("\n"))
    sizes = np.bincount(line_of[token_start], minlength=len(lines)).astype(np.int64)
    if sizes.min() < 3:
        bad = int(np.argmin(sizes))
        raise FileFormatError(path, f"face {bad}: expected at least 3 corners, found {sizes[bad]}")
    corners = _parse_numbers(path, block, np.int64, "'f' lines")
    n = len(vertices)
    if corners.size != sizes.sum():
        raise FileFormatError(path, f"expected {sizes.sum()} face indices, found {corners.size}")
    if np.any(corners == 0) or corners.max() > n or corners.min() < -n:
        raise FileFormatError(path, f"face indices must be in 1..{n} (or negative relative), "
                                    f"found {corners.min()}..{corners.max()}")
    corners = np.where(corners > 0, corners - 1, corners + n)
    faces, face_to_polygon = fan_triangulate(corners, sizes)
    return ObjMesh(vertices, faces, face_to_polygon, sizes)
