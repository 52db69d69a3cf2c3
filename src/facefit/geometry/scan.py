"""Loading and validating 3D scans (meshes and point clouds) in millimetres.

Parsing is delegated to trimesh (``process=False`` so vertex order is kept) except for
``.xyz`` point clouds, which are plain text. Everything is then validated and cleaned with
vectorised numpy/scipy code: non-finite coordinates and bad indices are errors; degenerate and
duplicate triangles and small disconnected pieces are dropped (and logged with counts); the
unit is inferred or checked against the size of a human head.
"""

from __future__ import annotations

import io
import logging
import threading
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from facefit.errors import FileFormatError, InvalidInputError

__all__ = [
    "UNIT_TO_MM",
    "CloudNeighbourhoods",
    "Scan",
    "boundary_vertex_mask",
    "estimate_point_normals",
    "infer_units",
    "load_scan",
    "vertex_normals",
]

log = logging.getLogger(__name__)

UNIT_TO_MM: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
#: Largest bounding-box side (mm) that a scan of a head, a face, or a head with shoulders
#: can plausibly have. Outside it the unit is probably wrong.
PLAUSIBLE_EXTENT_MM = (60.0, 1200.0)
#: Typical largest side of a head scan (mm); "auto" picks the unit closest to it (log scale).
TYPICAL_EXTENT_MM = 220.0
MAX_VERTICES = 50_000_000
#: Largest |coordinate| in file units: 10 km in mm, far beyond any scan of a person.
MAX_ABS_COORDINATE = 1e7
#: A connected piece is kept when it has at least this fraction of the largest piece's area.
KEEP_COMPONENT_FRACTION = 0.1
#: ... or at least this fraction when it lies inside the largest piece's bounding box.
KEEP_INSIDE_FRACTION = 5e-4
MESH_SUFFIXES = {".ply", ".obj", ".stl", ".off", ".glb", ".gltf"}
CLOUD_SUFFIXES = {".xyz", ".pts", ".txt"}
#: What a folder of scans or frames is searched for: every file type :func:`load_scan` reads
#: but ``.txt``, which in such a folder is a landmark file (``<scan>.lmk68.txt``); a
#: ``.txt`` point cloud is read when it is named.
SCAN_SUFFIXES = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf", ".xyz", ".pts")


class _CloudAttribute:
    """``Scan.normals`` / ``Scan.boundary_vertices``: the array given, or for a point cloud
    built with :class:`CloudNeighbourhoods` and none given, computed from it on first use
    (so tracking, which needs them only where the model lands, never computes them all)."""

    def __init__(self, kind: str, *, required: bool):
        self.kind, self.required = kind, required

    def __set_name__(self, owner, name: str) -> None:
        self.private = "_" + name

    def __get__(self, scan, owner=None):
        if scan is None:  # the dataclass asks for the field's default
            if self.required:
                raise AttributeError(self.private[1:])
            return None
        value = scan.__dict__.get(self.private)
        if value is None:
            cloud = scan.__dict__.get("neighbourhoods")
            if cloud is not None:
                value = cloud.normals if self.kind == "normals" else cloud.rim
                scan.__dict__[self.private] = value
            elif not self.required:  # no border known
                value = scan.__dict__[self.private] = np.zeros(0, dtype=bool)
        return value

    def __set__(self, scan, value) -> None:
        scan.__dict__[self.private] = value


@dataclass
class Scan:
    """A scan in millimetres.

    Attributes
    ----------
    vertices : (V, 3) float64
        Positions in mm (already multiplied by ``to_mm``).
    faces : (F, 3) int64
        Triangles; ``(0, 3)`` for a point cloud.
    normals : (V, 3) float64
        Unit vertex normals, oriented outwards (away from the scan's interior / towards the
        cameras). Area-weighted face normals for meshes, PCA of neighbours for clouds.
    path : Path or None
        The file it came from.
    units : str
        Unit of the file: ``"mm"``, ``"cm"`` or ``"m"``.
    to_mm : float
        Factor that was applied to the file's coordinates (divide by it to write back).
    boundary_vertices : (V,) bool
        Vertices on a border or hole edge (for clouds: points at the rim of the sampled area).
    source_indices : (V,) int64
        Index of each vertex in the file (vertices of dropped pieces are removed).
    neighbourhoods : CloudNeighbourhoods or None
        Point clouds read by :func:`load_scan` / :meth:`from_arrays`: the neighbour search
        behind their normals and rim flags, which are computed per point on first use
        (reading ``normals`` or ``boundary_vertices`` computes all of them; a
        :class:`facefit.geometry.closest.ClosestPoints` index asks only for the points it
        returns).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray = _CloudAttribute("normals", required=True)
    path: Path | None = None
    units: str = "mm"
    to_mm: float = 1.0
    boundary_vertices: np.ndarray = _CloudAttribute("rim", required=False)
    source_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    neighbourhoods: CloudNeighbourhoods | None = field(default=None, repr=False,
                                                       compare=False)

    @property
    def is_point_cloud(self) -> bool:
        """True when the scan has no triangles."""
        return len(self.faces) == 0

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def own_neighbourhoods(self) -> CloudNeighbourhoods | None:
        """:attr:`neighbourhoods` while they still describe this scan (its vertices, and
        normals and borders not replaced since), else ``None``."""
        cloud = self.neighbourhoods
        if cloud is None or cloud.points is not self.vertices:
            return None
        normals, rim = self.__dict__.get("_normals"), self.__dict__.get("_boundary_vertices")
        if normals is not None and normals is not cloud.given_normals and \
                normals is not cloud._normals:
            return None
        if rim is not None and rim is not cloud._rim:
            return None
        return cloud

    @classmethod
    def from_arrays(
        cls,
        vertices: np.ndarray,
        faces: np.ndarray | None = None,
        *,
        units: str = "mm",
        path: str | PathLike | None = None,
        normals: np.ndarray | None = None,
    ) -> Scan:
        """Validate and clean arrays into a scan.

        Parameters
        ----------
        vertices : (V, 3) float
            Positions in ``units``.
        faces : (F, 3) int, optional
            Triangles; ``None`` or empty for a point cloud.
        units : {"mm", "cm", "m", "auto"}
            Unit of ``vertices``; ``"auto"`` infers it from the size.
        path : path, optional
            Only used in messages and stored on the scan.
        normals : (V, 3) float, optional
            Point-cloud normals (e.g. from the scanner); estimated when absent. Ignored for
            meshes, whose normals follow the triangles.
        """
        where = path if path is not None else "<arrays>"
        return _build_scan(vertices, faces, units=units, path=path, where=str(where),
                           normals=normals)


def load_scan(path: str | PathLike, *, units: str = "auto") -> Scan:
    """Read a scan from PLY, OBJ, STL, OFF, GLB/GLTF (mesh or points) or XYZ (points).

    Parameters
    ----------
    path : path
        The file.
    units : {"auto", "mm", "cm", "m"}
        Unit of the file's coordinates. ``"auto"`` picks the one that makes the scan
        head-sized and logs it; an explicit unit that makes it implausible logs a warning.

    Returns
    -------
    Scan
        In millimetres, cleaned (see :func:`Scan.from_arrays`).

    Raises
    ------
    FileFormatError
        Missing, empty, unreadable or invalid file.
    InvalidInputError
        Unknown ``units``.
    """
    p = Path(path)
    _check_units_arg(units)
    if not p.exists():
        raise FileFormatError(p, "file not found")
    if not p.is_file():
        raise FileFormatError(p, "expected a file, found a directory or special file")
    if p.stat().st_size == 0:
        raise FileFormatError(p, "file is empty")
    suffix = p.suffix.lower()
    if suffix in CLOUD_SUFFIXES:
        (vertices, normals), faces = _read_xyz(p), None
    elif suffix in MESH_SUFFIXES:
        vertices, faces, normals = _read_with_trimesh(p, suffix)
    else:
        raise FileFormatError(
            p, f"unsupported extension {suffix!r}; expected one of "
            f"{sorted(MESH_SUFFIXES | CLOUD_SUFFIXES)}"
        )
    if normals is not None and (normals.shape != vertices.shape
                                or not np.all(np.isfinite(normals))
                                or np.any(np.linalg.norm(normals, axis=1) == 0)):
        normals = None  # unusable normals: estimate them instead
    return _build_scan(vertices, faces, units=units, path=p, where=str(p), normals=normals)


def _check_units_arg(units: str) -> None:
    if units != "auto" and units not in UNIT_TO_MM:
        raise InvalidInputError(f"units must be 'auto', 'mm', 'cm' or 'm', got {units!r}")


def _read_xyz(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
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


def _read_with_trimesh(path: Path, suffix: str
                       ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``(vertices, faces or None, point normals or None)``; normals only for PLY clouds."""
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


def infer_units(extent: float) -> str:
    """Pick the unit in which ``extent`` (the largest bounding-box side) is head-sized.

    Parameters
    ----------
    extent : float
        Largest side of the bounding box in file units.

    Returns
    -------
    str
        ``"mm"``, ``"cm"`` or ``"m"``: the one whose mm size is closest to
        ``TYPICAL_EXTENT_MM`` on a log scale (the candidates are a factor 10 apart, so the
        choice is unambiguous for anything from a face to a head with shoulders).
    """
    names = list(UNIT_TO_MM)
    sizes = np.array([extent * UNIT_TO_MM[n] for n in names])
    return names[int(np.argmin(np.abs(np.log(sizes / TYPICAL_EXTENT_MM))))]


def _build_scan(
    vertices: np.ndarray,
    faces: np.ndarray | None,
    *,
    units: str,
    path: str | PathLike | None,
    where: str,
    normals: np.ndarray | None = None,
) -> Scan:
    _check_units_arg(units)
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise FileFormatError(where, f"expected vertices of shape (V, 3), found {v.shape}")
    if len(v) == 0:
        raise FileFormatError(where, "expected vertices, found none")
    if len(v) > MAX_VERTICES:
        raise FileFormatError(where, f"expected at most {MAX_VERTICES} vertices, found {len(v)}")
    bad = ~np.all(np.isfinite(v), axis=1)
    if bad.any():
        raise FileFormatError(
            where, f"expected finite coordinates, found NaN/inf in {int(bad.sum())} vertices "
            f"(first: {int(np.flatnonzero(bad)[0])})"
        )
    huge = np.abs(v).max(axis=1) > MAX_ABS_COORDINATE
    if huge.any():
        first = int(np.flatnonzero(huge)[0])
        raise FileFormatError(
            where, f"{int(huge.sum())} vertices lie implausibly far out (first: vertex "
            f"{first} at {np.abs(v[first]).max():.3g}); expected coordinates within "
            f"±{MAX_ABS_COORDINATE:g} in any unit (a damaged file?)"
        )
    f = np.zeros((0, 3), dtype=np.int64) if faces is None else np.asarray(faces)
    if f.size and (f.ndim != 2 or f.shape[1] != 3):
        raise FileFormatError(where, f"expected triangles of shape (F, 3), found {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        if not np.all(np.isfinite(f)) or np.any(f != np.round(f)):
            raise FileFormatError(where, "expected integer face indices")
    f = f.astype(np.int64).reshape(-1, 3)
    if len(f):
        out = (f < 0) | (f >= len(v))
        if out.any():
            raise FileFormatError(
                where, f"expected face indices in [0, {len(v) - 1}], found {int(out.any(1).sum())}"
                f" faces out of range (e.g. index {int(f[out][0])})"
            )
    source = np.arange(len(v), dtype=np.int64)
    if len(f):
        f = _drop_bad_faces(v, f, where)
        if len(f) == 0:
            raise FileFormatError(where, "every triangle is degenerate or duplicate")
        v, f, source = _keep_main_components(v, f, where)
    elif len(v) < 10:
        raise FileFormatError(
            where, f"expected at least 10 points in a point cloud, found {len(v)}"
        )

    extent = float(np.max(v.max(0) - v.min(0)))
    if extent <= 0:
        raise FileFormatError(where, "all vertices coincide (zero extent)")
    if units == "auto":
        units = infer_units(extent)
        log.info(
            "%s: assuming units %r (largest extent %.4g in file units = %.0f mm)",
            where, units, extent, extent * UNIT_TO_MM[units],
        )
    to_mm = UNIT_TO_MM[units]
    size_mm = extent * to_mm
    if not PLAUSIBLE_EXTENT_MM[0] <= size_mm <= PLAUSIBLE_EXTENT_MM[1]:
        log.warning(
            "%s: with units %r the scan is %.0f mm across, implausible for a head (expected "
            "%.0f-%.0f mm); is the unit right? (auto would pick %r)",
            where, units, size_mm, *PLAUSIBLE_EXTENT_MM, infer_units(extent),
        )
    v = v * to_mm
    if len(f):
        f = _orient_outwards(v, f, where)
        normals = vertex_normals(v, f)
        boundary = boundary_vertex_mask(f, len(v))
        cloud = None
    else:
        if normals is not None:
            normals = np.asarray(normals, dtype=np.float64)
            if normals.shape != v.shape:
                raise InvalidInputError(f"{where}: normals must have shape {v.shape}, got "
                                        f"{normals.shape}")
        # one neighbour query per point serves both its normal and its rim test, made when
        # the point is first asked for
        cloud = CloudNeighbourhoods(v, normals=normals)
        v, normals, boundary = cloud.points, cloud.given_normals, None
    return Scan(
        vertices=v,
        faces=f,
        normals=normals,
        path=Path(path) if path is not None else None,
        units=units,
        to_mm=to_mm,
        boundary_vertices=boundary,
        source_indices=source,
        neighbourhoods=cloud,
    )


def _drop_bad_faces(v: np.ndarray, f: np.ndarray, where: str) -> np.ndarray:
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area2 = np.linalg.norm(cross, axis=1)
    scale = float(np.max(v.max(0) - v.min(0)))
    # Zero area relative to the scan size: float64 cross products of distinct collinear
    # points are ~1e-16·size², well below this threshold.
    degenerate = repeated | (area2 <= 1e-14 * scale * scale)
    unique_mask = _first_occurrence(np.sort(f, axis=1))
    duplicate = ~unique_mask & ~degenerate
    keep = unique_mask & ~degenerate
    if degenerate.any() or duplicate.any():
        log.info(
            "%s: dropped %d degenerate and %d duplicate triangles (of %d)",
            where, int(degenerate.sum()), int(duplicate.sum()), len(f),
        )
    return f[keep]


def _keep_main_components(
    v: np.ndarray, f: np.ndarray, where: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = len(v)
    rows = np.repeat(np.arange(len(f)), 3)
    incidence = sp.csr_matrix((np.ones(len(rows)), (rows, f.reshape(-1))), shape=(len(f), n))
    # Vertices connected through shared triangles: components of the vertex graph.
    adjacency = incidence.T @ incidence
    n_comp, labels = connected_components(adjacency, directed=False)
    used = np.zeros(n, dtype=bool)
    used[f.reshape(-1)] = True
    area = triangle_areas(v, f)
    comp_area = np.bincount(labels[f[:, 0]], weights=area, minlength=n_comp)
    main = int(np.argmax(comp_area))
    lo, hi = v[labels == main].min(0), v[labels == main].max(0)
    comp_centre = np.stack(
        [np.bincount(labels, weights=v[:, k], minlength=n_comp) for k in range(3)], 1
    ) / np.maximum(np.bincount(labels, minlength=n_comp), 1)[:, None]
    inside = np.all((comp_centre >= lo) & (comp_centre <= hi), axis=1)
    # Large pieces are kept anywhere (e.g. a separately meshed torso); small ones only when
    # they sit inside the main piece's box (eyeballs, teeth) and are not scanner specks.
    keep_comp = (comp_area >= KEEP_COMPONENT_FRACTION * comp_area.max()) | (
        inside & (comp_area >= KEEP_INSIDE_FRACTION * comp_area.max())
    )
    keep_v = used & keep_comp[labels]
    n_unused = int((~used).sum())
    dropped_comp = int(np.count_nonzero((comp_area > 0) & ~keep_comp))
    if dropped_comp or n_unused:
        log.info(
            "%s: kept %d of %d connected pieces (%.1f%% of the area); dropped %d small pieces "
            "(%d triangles) and %d unreferenced vertices",
            where, int(keep_comp.sum()), int(np.count_nonzero(comp_area > 0)),
            100.0 * comp_area[keep_comp].sum() / comp_area.sum(), dropped_comp,
            int((~keep_comp[labels[f[:, 0]]]).sum()), n_unused,
        )
    if keep_v.all():
        return v, f, np.arange(n, dtype=np.int64)
    remap = np.full(n, -1, dtype=np.int64)
    remap[keep_v] = np.arange(int(keep_v.sum()))
    keep_f = keep_comp[labels[f[:, 0]]]
    return v[keep_v], remap[f[keep_f]], np.flatnonzero(keep_v).astype(np.int64)


def _orient_outwards(v: np.ndarray, f: np.ndarray, where: str) -> np.ndarray:
    """Flip all triangles when the area-weighted normals point towards the centroid.

    Scanner meshes are consistently wound but not always outwards; an open face surface or a
    closed head both have their outward normals pointing away from the centroid on average.
    """
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    centre = v.mean(0)
    flux = float(np.einsum("ij,ij->", cross, (a + b + c) / 3.0 - centre))
    if flux < 0:
        log.info("%s: triangles were wound inwards; flipped them", where)
        return f[:, ::-1].copy()
    return f


def triangle_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Areas ``(F,)`` of the triangles ``faces`` ``(F, 3)`` over ``vertices`` ``(V, 3)``
    (squared units of the vertices)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]),
                                axis=1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh.

    Parameters
    ----------
    vertices : (V, 3) float
    faces : (F, 3) int

    Returns
    -------
    (V, 3) float64
        Unit normals; isolated vertices get ``(0, 0, 1)``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    cross = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):  # three corners, not a loop over faces
        np.add.at(n, f[:, k], cross)
    return _normalise(n)


def _normalise(n: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(n, axis=1)
    out = np.empty_like(n)
    ok = norm > 0
    out[ok] = n[ok] / norm[ok, None]
    out[~ok] = (0.0, 0.0, 1.0)
    return out


def estimate_point_normals(
    points: np.ndarray, *, k: int = 16, viewpoint: np.ndarray | None = None,
    neighbours: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    """Unit normals of a point cloud by PCA of the ``k`` nearest neighbours.

    Parameters
    ----------
    points : (V, 3) float
    k : int
        Neighbours per point (including itself).
    viewpoint : (3,) float, optional
        Normals are flipped to face it. Default: oriented away from the centroid, which is
        outwards for a head or an open face scan.
    neighbours : ((V, k), (V, k)), optional
        A precomputed ``cKDTree.query(points, k)`` result (distances, indices).

    Returns
    -------
    (V, 3) float64
    """
    p = np.asarray(points, dtype=np.float64)
    if neighbours is None:
        k = int(min(max(k, 3), len(p)))
        neighbours = cKDTree(p).query(p, k=k, workers=-1)
    return _pca_normals(p, p, neighbours[1], viewpoint=viewpoint, centre=p.mean(0))


def _pca_normals(points: np.ndarray, rows: np.ndarray, idx: np.ndarray, *,
                 viewpoint: np.ndarray | None, centre: np.ndarray) -> np.ndarray:
    """Unit PCA normals ``(M, 3)`` at ``rows`` ``(M, 3)`` from their neighbours' ids
    ``idx`` ``(M, k)`` into ``points``, flipped to face ``viewpoint`` (else away from
    ``centre``). Row by row, so any subset of points gets the values the whole cloud does."""
    nb = points[idx].transpose(2, 0, 1)  # (3, M, k): contiguous per coordinate
    nb = nb - nb.mean(axis=2, keepdims=True)
    x, y, z = nb
    xx, xy, xz = (np.einsum("nk,nk->n", x, c) for c in (x, y, z))
    yy, yz, zz = np.einsum("nk,nk->n", y, y), np.einsum("nk,nk->n", y, z), \
        np.einsum("nk,nk->n", z, z)
    cov = np.stack([xx, xy, xz, xy, yy, yz, xz, yz, zz], axis=1).reshape(-1, 3, 3)
    normals = smallest_eigenvectors(cov)
    towards = (np.asarray(viewpoint, dtype=np.float64) - rows if viewpoint is not None
               else rows - centre)
    normals[np.einsum("ij,ij->i", normals, towards) < 0] *= -1.0
    return _normalise(normals)


def _rim_flags(points: np.ndarray, rows: np.ndarray, normals: np.ndarray, dist: np.ndarray,
               idx: np.ndarray) -> np.ndarray:
    """:func:`cloud_boundary_mask` of ``rows`` ``(M, 3)`` with their unit normals and their
    neighbours' distances and ids ``(M, k)``."""
    offset = points[idx].mean(axis=1) - rows
    offset -= np.einsum("ij,ij->i", offset, normals)[:, None] * normals
    radius = dist[:, -1]
    # Inside a uniformly sampled disc the neighbour centroid is ~0; at a straight rim it is
    # 4/(3π) ≈ 0.42 of the neighbourhood radius. 0.25 separates the two with margin for noise.
    return np.linalg.norm(offset, axis=1) > 0.25 * np.maximum(radius, 1e-12)


#: Neighbours per point behind a point cloud's normals and rim flags.
CLOUD_NEIGHBOURS = 16


class CloudNeighbourhoods:
    """A point cloud's ``k`` nearest neighbours per point, with the PCA normal and the rim
    flag each gives, computed for the points asked for and kept.

    A tracked 20k-point frame is only asked for the few thousand points the model's face
    lands on, so the neighbour search and the PCA run on those; asking for all of them
    gives exactly what :func:`estimate_point_normals` and :func:`cloud_boundary_mask`
    compute for the whole cloud.

    Parameters
    ----------
    points : (V, 3) float
        The cloud (mm).
    normals : (V, 3) float, optional
        Normals that came with the cloud (normalised here); PCA normals otherwise.
    k : int
        Neighbours per point, itself included (at most ``V``).

    Attributes
    ----------
    tree : scipy.spatial.cKDTree
        Over ``points``; the closest-point index of the cloud shares it.
    given_normals : (V, 3) float64 or None
        The normals given, normalised.
    """

    def __init__(self, points: np.ndarray, *, normals: np.ndarray | None = None,
                 k: int = CLOUD_NEIGHBOURS):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        n = len(self.points)
        self.k = int(min(k, n))
        self.tree = cKDTree(self.points)
        self.centre = self.points.mean(0)
        self.given_normals = None if normals is None else _normalise(
            np.asarray(normals, dtype=np.float64))
        self._normals = (np.zeros((n, 3)) if self.given_normals is None
                         else self.given_normals)
        self._rim = np.zeros(n, dtype=bool)
        self._known = np.zeros(n, dtype=bool)
        self._lock = threading.Lock()  # tracking computes a frame's ahead in a thread

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_lock"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.points)

    def ensure(self, ids: np.ndarray) -> None:
        """Compute the normals and rim flags of the points ``ids`` that lack them."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        if self._known[ids].all():
            return
        with self._lock:
            self._compute(np.unique(ids[~self._known[ids]]))

    def _compute(self, todo: np.ndarray) -> None:
        rows = self.points[todo]
        dist, idx = self.tree.query(rows, k=self.k, workers=-1 if len(todo) >= 20_000 else 1)
        dist, idx = dist.reshape(len(todo), -1), idx.reshape(len(todo), -1)
        if self.given_normals is None:
            self._normals[todo] = _pca_normals(self.points, rows, idx, viewpoint=None,
                                               centre=self.centre)
        self._rim[todo] = _rim_flags(self.points, rows, self._normals[todo], dist, idx)
        self._known[todo] = True

    def normals_at(self, ids: np.ndarray) -> np.ndarray:
        """Unit normals ``(Q, 3)`` of the points ``ids`` ``(Q,)``."""
        self.ensure(ids)
        return self._normals[ids]

    def rim_at(self, ids: np.ndarray) -> np.ndarray:
        """``(Q,)`` bool: the points ``ids`` lie at the rim of the sampled surface."""
        self.ensure(ids)
        return self._rim[ids]

    @property
    def normals(self) -> np.ndarray:
        """Unit normals ``(V, 3)`` of every point."""
        self.ensure(np.arange(len(self.points)))
        return self._normals

    @property
    def rim(self) -> np.ndarray:
        """``(V,)`` bool rim flags of every point."""
        self.ensure(np.arange(len(self.points)))
        return self._rim


def smallest_eigenvectors(matrices: np.ndarray) -> np.ndarray:
    """Unit eigenvectors ``(M, 3)`` of the smallest eigenvalue of symmetric ``(M, 3, 3)``.

    Closed form instead of ``np.linalg.eigh``, which loops over the matrices in LAPACK
    (3× slower for 20k neighbourhoods, measured): the eigenvalues from the trigonometric
    solution of the characteristic cubic, then the eigenvector as the longest cross product
    of two rows of ``A − λI``.
    """
    a = np.asarray(matrices, dtype=np.float64)
    trace = np.trace(a, axis1=1, axis2=2) / 3.0
    shifted = a - trace[:, None, None] * np.eye(3)
    scale = np.sqrt(np.einsum("nij,nij->n", shifted, shifted) / 6.0)
    safe = np.where(scale > 0, scale, 1.0)
    b = shifted / safe[:, None, None]
    half_det = (b[:, 0, 0] * (b[:, 1, 1] * b[:, 2, 2] - b[:, 1, 2] * b[:, 2, 1])
                - b[:, 0, 1] * (b[:, 1, 0] * b[:, 2, 2] - b[:, 1, 2] * b[:, 2, 0])
                + b[:, 0, 2] * (b[:, 1, 0] * b[:, 2, 1] - b[:, 1, 1] * b[:, 2, 0])) / 2.0
    angle = np.arccos(np.clip(half_det, -1.0, 1.0)) / 3.0
    smallest = trace + 2.0 * scale * np.cos(angle + 2.0 * np.pi / 3.0)
    rows = a - smallest[:, None, None] * np.eye(3)
    crosses = np.stack([np.cross(rows[:, 0], rows[:, 1]), np.cross(rows[:, 0], rows[:, 2]),
                        np.cross(rows[:, 1], rows[:, 2])], axis=1)
    lengths = np.einsum("nkj,nkj->nk", crosses, crosses)
    best = crosses[np.arange(len(a)), np.argmax(lengths, axis=1)]
    norm = np.linalg.norm(best, axis=1)
    degenerate = norm < 1e-12 * np.maximum(np.abs(a).reshape(len(a), -1).max(axis=1), 1e-300)
    out = best / np.where(degenerate, 1.0, norm)[:, None]
    if degenerate.any():  # repeated smallest eigenvalue (a line or a point): fall back
        out[degenerate] = np.linalg.eigh(a[degenerate])[1][:, :, 0]
    return out


def cloud_boundary_mask(points: np.ndarray, normals: np.ndarray, *, k: int = 16,
                        neighbours: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Points at the rim of a sampled surface: their neighbours lie mostly on one side.

    Parameters
    ----------
    points : (V, 3) float
    normals : (V, 3) float
    k : int
        Neighbours used.
    neighbours : ((V, k), (V, k)), optional
        A precomputed ``cKDTree.query(points, k)`` result (distances, indices).

    Returns
    -------
    (V,) bool
    """
    p = np.asarray(points, dtype=np.float64)
    if neighbours is None:
        k = int(min(max(k, 4), len(p)))
        neighbours = cKDTree(p).query(p, k=k, workers=-1)
    dist, idx = neighbours
    return _rim_flags(p, p, np.asarray(normals, dtype=np.float64), dist, idx)


def boundary_vertex_mask(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    """Vertices on an edge used by exactly one triangle (borders and holes).

    Parameters
    ----------
    faces : (F, 3) int
    n_vertices : int

    Returns
    -------
    (n_vertices,) bool
    """
    edges = boundary_edges(faces)
    mask = np.zeros(n_vertices, dtype=bool)
    mask[edges.reshape(-1)] = True
    return mask


def boundary_edges(faces: np.ndarray) -> np.ndarray:
    """(B, 2) int64 edges used by exactly one triangle."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.sort(f[:, [[1, 2], [2, 0], [0, 1]]].reshape(-1, 2), axis=1)
    counts = edge_use_counts(e)
    return e[counts == 1]


def edge_use_counts(edges: np.ndarray) -> np.ndarray:
    """(E,) how often each row of sorted ``edges`` (E, 2) occurs among all rows."""
    e = np.asarray(edges, dtype=np.int64)
    if len(e) == 0:
        return np.zeros(0, dtype=np.int64)
    # 1-D keys: np.unique(axis=0) is ~15x slower. Safe for up to ~3e9 vertices.
    key = e[:, 0] * (int(e.max()) + 1) + e[:, 1]
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    return counts[inverse.reshape(-1)]


def _first_occurrence(rows: np.ndarray) -> np.ndarray:
    """(R,) bool: the row is the first of its identical rows."""
    order = np.lexsort(rows.T[::-1])
    sorted_rows = rows[order]
    new = np.ones(len(rows), dtype=bool)
    new[1:] = np.any(sorted_rows[1:] != sorted_rows[:-1], axis=1)
    # lexsort is stable, so the first of each run is the earliest occurrence.
    mask = np.zeros(len(rows), dtype=bool)
    mask[order[new]] = True
    return mask
