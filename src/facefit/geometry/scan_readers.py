"""The file parsers behind :func:`facefit.geometry.scan.load_scan`: arrays from a file,
not yet validated, cleaned or converted to mm.

``.xyz``-style point clouds are plain text; meshes and PLY clouds go through trimesh
(``process=False`` so vertex order is kept), after a check of what trimesh would trust (a
PLY header's element counts against the file size) and with non-UTF-8 text bytes read as
``?`` instead of handing them to the optional ``charset_normalizer``.
"""

from __future__ import annotations

import io
import logging
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError

__all__ = ["MAX_VERTICES", "read_with_trimesh", "read_xyz"]

log = logging.getLogger(__name__)

#: Most vertices a scan may have (a PLY header claiming more is refused before parsing).
MAX_VERTICES = 50_000_000


def read_xyz(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Points of a text point cloud, rows ``x y z [...]`` (``#`` comments).

    Parameters
    ----------
    path : Path

    Returns
    -------
    points : (V, 3) float64
        In file units.
    normals : (V, 3) float64 or None
        Columns 4-6 when a row has exactly six numbers (``x y z nx ny nz``).
    """
    try:
        data = np.loadtxt(path, dtype=np.float64, comments="#", ndmin=2)
    except ValueError as exc:
        raise FileFormatError(path, f"expected rows of numbers 'x y z [...]': {exc}") from exc
    if data.size == 0:
        raise FileFormatError(path, "no points found")
    if data.shape[1] < 3:
        raise FileFormatError(path, f"expected at least 3 columns (x y z), found {data.shape[1]}")
    # x y z nx ny nz: the scanner's normals are kept; other layouts (colours) are ignored
    normals = data[:, 3:6] if data.shape[1] == 6 else None
    return data[:, :3], normals


def read_with_trimesh(path: Path, suffix: str
                      ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """A mesh or point cloud read by trimesh (scenes concatenated, STL corners welded).

    Parameters
    ----------
    path : Path
    suffix : str
        Lower-case extension, e.g. ``".ply"``.

    Returns
    -------
    vertices : (V, 3) float64
        In file units.
    faces : (F, 3) int64 or None
        ``None`` for a point cloud.
    normals : (V, 3) float64 or None
        Per-point normals of a PLY point cloud, when the file has them.
    """
    import trimesh

    source = _checked_source(path, suffix)
    try:
        if source is None:
            loaded = trimesh.load(path, process=False, force=None)
        else:
            loaded = trimesh.load(source, file_type=suffix[1:], process=False, force=None)
    except FileFormatError:
        raise
    except Exception as exc:  # trimesh raises many unrelated types on corrupt input
        raise FileFormatError(path, f"could not parse as {suffix[1:].upper()}: {exc}") from exc
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if hasattr(g, "vertices")] if loaded.geometry else []
        meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh)]
        if meshes:
            loaded = trimesh.util.concatenate(meshes)
        elif geoms:
            loaded = geoms[0]
        else:
            raise FileFormatError(path, "expected a mesh or point cloud, found an empty scene")
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = None
    if isinstance(loaded, trimesh.Trimesh):
        faces = np.asarray(loaded.faces, dtype=np.int64).reshape(-1, 3)
    if vertices.ndim != 2 or vertices.shape[0] == 0:
        raise FileFormatError(path, "expected vertices, found none")
    if suffix == ".stl" and faces is not None and len(faces):
        # STL stores each triangle with its own three corners; weld them into a mesh.
        vertices, faces = _merge_duplicate_vertices(vertices, faces)
    normals = None
    if faces is None:
        raw = getattr(loaded, "metadata", {}).get("_ply_raw", {}).get("vertex", {}).get("data")
        # ASCII PLY: a dict of columns; binary PLY: a structured array
        names = raw.keys() if isinstance(raw, dict) else getattr(
            getattr(raw, "dtype", None), "names", None) or ()
        if all(k in names for k in ("nx", "ny", "nz")):
            normals = np.column_stack([np.asarray(raw[k], np.float64).ravel()
                                       for k in ("nx", "ny", "nz")])
    return vertices, faces, normals


#: PLY property types and their sizes in bytes.
_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2,
              "int16": 2, "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4,
              "float": 4, "float32": 4, "double": 8, "float64": 8}


_NON_ASCII = bytes(range(128)) + b"?" * 128


def _checked_source(path: Path, suffix: str) -> io.BytesIO | None:
    """Check what trimesh would trust, before it allocates: a PLY header's element counts
    against the file size. Returns the bytes to parse instead of ``path`` when the file
    is text with non-UTF-8 bytes (a cp1252 comment, say), which trimesh would hand to the
    optional ``charset_normalizer``: such bytes can only be in comments and names, so
    they become ``?``."""
    if suffix == ".ply":
        return _checked_ply(path)
    if suffix not in (".obj", ".off", ".stl"):
        return None
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(path, f"cannot be read ({exc.strerror or exc})") from None
    if suffix == ".stl" and len(data) >= 84 and \
            len(data) == 84 + 50 * int.from_bytes(data[80:84], "little"):
        return None  # binary STL: its 80-byte header is never decoded
    try:
        data.decode("utf-8")
    except UnicodeDecodeError:
        log.debug("%s: not UTF-8; reading its non-ASCII bytes as '?'", path)
        return io.BytesIO(data.translate(_NON_ASCII))
    return None


def _checked_ply(path: Path) -> io.BytesIO | None:
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(65536)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        return None  # trimesh reports what is wrong
    stop = head.find(b"\n", end)
    header_len = len(head) if stop < 0 else stop + 1
    lines = head[:header_len].translate(_NON_ASCII).decode("ascii").splitlines()
    binary = any(ln.split()[:2] in (["format", "binary_little_endian"],
                                    ["format", "binary_big_endian"]) for ln in lines)
    body = size - header_len
    need = 0
    counts = {}
    element = None
    for line in lines:
        words = line.split()
        if words[:1] == ["element"] and len(words) >= 3:
            try:
                count = int(words[2])
            except ValueError:
                raise FileFormatError(path, f"PLY header: element {words[1]!r} has count "
                                            f"{words[2]!r}, not an integer") from None
            if count < 0:
                raise FileFormatError(path, f"PLY header: element {words[1]!r} has a "
                                            f"negative count {count}")
            element = words[1]
            counts[element] = [count, 0]
        elif words[:1] == ["property"] and element is not None and len(words) >= 3:
            # smallest size of one property: its bytes (a list: its count's), or one
            # digit and a separator in ASCII
            kind = words[2] if words[1] == "list" else words[1]
            counts[element][1] += _PLY_SIZES.get(kind, 1) if binary else 2
    for name, (count, item) in counts.items():
        if name == "vertex" and count > MAX_VERTICES:
            raise FileFormatError(path, f"PLY header claims {count:,} vertices; expected at "
                                        f"most {MAX_VERTICES:,}")
        need += count * max(item, 1)
    if need > body:
        claims = ", ".join(f"{count:,} {name}" for name, (count, _) in counts.items())
        raise FileFormatError(path, f"could not parse as PLY: the header claims {claims}, "
                                    f"needing at least "
                                    f"{need:,} bytes of data, but the file holds {body:,} "
                                    "(truncated or damaged)")
    if head[:header_len].isascii():
        return None
    log.debug("%s: non-ASCII bytes in the PLY header read as '?'", path)
    data = path.read_bytes()
    return io.BytesIO(data[:header_len].translate(_NON_ASCII) + data[header_len:])


def _merge_duplicate_vertices(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    finite = np.all(np.isfinite(vertices), axis=1)
    if not finite.all():
        return vertices, faces  # reported as an error later, with the original indices
    unique, first, inverse = np.unique(vertices, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep first-occurrence order
    remap = np.empty(len(order), dtype=np.int64)
    remap[order] = np.arange(len(order))
    return unique[order], remap[inverse.reshape(-1)][faces]
