"""Scans (meshes and point clouds) in millimetres: loading, validation, cleaning, units.

Files are parsed by :mod:`facefit.geometry.scan_readers` (trimesh, ``process=False`` so
vertex order is kept, except for ``.xyz``-style point clouds, which are plain text).
Everything is then validated and cleaned with vectorised numpy/scipy code: non-finite
coordinates and bad indices are errors; degenerate and duplicate triangles and small
disconnected pieces are dropped (and logged with counts); the unit is inferred or checked
against the size of a human head. Mesh primitives (normals, areas, borders) are in
:mod:`facefit.geometry.mesh`, point-cloud normals and rims in
:mod:`facefit.geometry.pointcloud`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError, InvalidInputError
from facefit.geometry.laplacian import smoothed_vertices
from facefit.geometry.mesh import (
    boundary_vertex_mask,
    connected_pieces,
    face_cross_products,
    face_normals,
    triangle_areas,
    vertex_normals,
)
from facefit.geometry.pointcloud import CloudNeighbourhoods
from facefit.geometry.scan_readers import MAX_VERTICES, read_with_trimesh, read_xyz

__all__ = [
    "CLOUD_SUFFIXES",
    "MESH_SUFFIXES",
    "SCAN_SUFFIXES",
    "UNIT_TO_MM",
    "Scan",
    "infer_units",
    "load_scan",
    "scan_normals",
]

log = logging.getLogger(__name__)

UNIT_TO_MM: dict[str, float] = {"mm": 1.0, "cm": 10.0, "m": 1000.0}
#: Largest bounding-box side (mm) that a scan of a head, a face, or a head with shoulders
#: can plausibly have. Outside it the unit is probably wrong.
PLAUSIBLE_EXTENT_MM = (60.0, 1200.0)
#: Typical largest side of a head scan (mm); "auto" picks the unit closest to it (log scale).
TYPICAL_EXTENT_MM = 220.0
#: Largest |coordinate| in file units: 10 km in mm, far beyond any scan of a person.
MAX_ABS_COORDINATE = 1e7
#: A connected piece is kept when it has at least this fraction of the largest piece's area.
KEEP_COMPONENT_FRACTION = 0.1
#: ... or of the largest piece's area when it lies inside the box of a piece kept so.
KEEP_INSIDE_FRACTION = 5e-4
#: ... or at least this many triangles, whatever its area: a face beside a backdrop or a
#: table many times its size is no speck (a face at 5 mm edges has ~2,500 triangles).
KEEP_COMPONENT_TRIANGLES = 2000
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
        cameras): of the smoothed surface for meshes (:func:`scan_normals`), PCA for clouds.
    path : Path or None
        The file it came from.
    units : {"mm", "cm", "m"}
        Unit of the file.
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
    face_normals : (F, 3) float64 or None
        A mesh's unit triangle normals from :func:`scan_normals`, kept for its index.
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
    face_normals: np.ndarray | None = field(default=None, repr=False, compare=False)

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
        (vertices, normals), faces = read_xyz(p), None
    elif suffix in MESH_SUFFIXES:
        vertices, faces, normals = read_with_trimesh(p, suffix)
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
    # whole-array checks first: reductions over rows of three are ~10x slower, so they
    # only run to name the offending vertices
    if not np.isfinite(v).all():
        bad = ~np.all(np.isfinite(v), axis=1)
        raise FileFormatError(
            where, f"expected finite coordinates, found NaN/inf in {int(bad.sum())} vertices "
            f"(first: {int(np.flatnonzero(bad)[0])})"
        )
    if max(-float(v.min()), float(v.max())) > MAX_ABS_COORDINATE:
        huge = np.abs(v).max(axis=1) > MAX_ABS_COORDINATE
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
        v, f, source, face_pieces = _keep_main_components(v, f, where)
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
        f = _orient_outwards(v, f, face_pieces, where)
        triangle_normals, normals = scan_normals(v, f)   # of the shape, not the noise
        boundary = boundary_vertex_mask(f, len(v))
        cloud = None
    else:
        if normals is not None:
            normals = np.asarray(normals, dtype=np.float64)
            if normals.shape != v.shape:
                raise InvalidInputError(f"{where}: normals must have shape {v.shape}, got "
                                        f"{normals.shape}")
        # one neighbour query per point, made on first use, gives its normal and rim flag
        cloud = CloudNeighbourhoods(v, normals=normals)
        v, normals, boundary, triangle_normals = cloud.points, cloud.given_normals, None, None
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
        face_normals=triangle_normals,
    )


def scan_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face ``(F, 3)`` and vertex ``(V, 3)`` normals of a scanned mesh, of its
    :func:`~facefit.geometry.laplacian.smoothed_vertices`: 0.4 mm of noise tilts a 1.5 mm
    triangle by ~30° (bench scans with it, no landmarks: 0.73–1.29 → 0.49–0.64 mm)."""
    smooth = smoothed_vertices(vertices, faces)
    return face_normals(smooth, faces), vertex_normals(smooth, faces)


def _drop_bad_faces(v: np.ndarray, f: np.ndarray, where: str) -> np.ndarray:
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    cross = face_cross_products(v, f)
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
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The kept pieces: vertices, triangles, source vertex ids and the piece of each kept
    triangle ``(F',)`` (for :func:`_orient_outwards`)."""
    n = len(v)
    n_comp, labels = connected_pieces(f, n)
    used = np.zeros(n, dtype=bool)
    used[f.reshape(-1)] = True
    area = triangle_areas(v, f)
    comp_area = np.bincount(labels[f[:, 0]], weights=area, minlength=n_comp)
    comp_triangles = np.bincount(labels[f[:, 0]], minlength=n_comp)
    # Large or finely meshed pieces are kept anywhere (e.g. a separately meshed torso);
    # small ones only inside a large piece's box (eyeballs, teeth; the bits of a face one
    # camera sees beside a table larger than the head, whose own box is flat), no specks.
    large = (comp_area >= KEEP_COMPONENT_FRACTION * comp_area.max()) | (
        comp_triangles >= KEEP_COMPONENT_TRIANGLES)
    lo, hi, centre = (np.full((n_comp, 3), x) for x in (np.inf, -np.inf, 0.0))
    np.minimum.at(lo, labels, v), np.maximum.at(hi, labels, v), np.add.at(centre, labels, v)
    centre /= np.maximum(np.bincount(labels, minlength=n_comp), 1)[:, None]
    # (pieces, large pieces): each piece's centre inside each large piece's box
    inside = np.all((centre[:, None] >= lo[large]) & (centre[:, None] <= hi[large]), 2).any(1)
    keep_comp = large | (inside & (comp_area >= KEEP_INSIDE_FRACTION * comp_area.max()))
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
    face_pieces = labels[f[:, 0]]
    if keep_v.all():
        return v, f, np.arange(n, dtype=np.int64), face_pieces
    remap = np.full(n, -1, dtype=np.int64)
    remap[keep_v] = np.arange(int(keep_v.sum()))
    keep_f = keep_comp[face_pieces]
    return (v[keep_v], remap[f[keep_f]], np.flatnonzero(keep_v).astype(np.int64),
            face_pieces[keep_f])


#: A piece decides its own winding when its normals' flux about its own centroid is at
#: least this fraction of the largest it could be (area × mean radius); a flat or nearly
#: flat piece (a table, a wall) cannot tell in from out and follows the whole mesh.
OWN_WINDING_FLUX = 0.05


def _orient_outwards(v: np.ndarray, f: np.ndarray, piece: np.ndarray, where: str
                     ) -> np.ndarray:
    """Flip the triangles of each piece whose area-weighted normals point towards its centroid.

    Scanner meshes are consistently wound but not always outwards; an open face surface or a
    closed head both have their outward normals pointing away from the centroid on average.
    Each connected piece is judged about its own centroid, so that a large flat piece beside
    the face (a table, a backdrop), whose flux about the whole mesh's centroid can outweigh
    the face's, does not turn the face inside out; a piece too flat to tell follows the
    whole mesh. ``piece`` ``(F,)``: the connected piece of each triangle.
    """
    cross = face_cross_products(v, f)
    centres = v[f].mean(axis=1)                                  # (F, 3)
    whole = float(np.einsum("ij,ij->", cross, centres - v.mean(0)))
    n_pieces = int(piece.max()) + 1
    area = np.linalg.norm(cross, axis=1)
    piece_area = np.bincount(piece, weights=area, minlength=n_pieces)
    piece_centre = np.stack([np.bincount(piece, weights=area * centres[:, k],
                                         minlength=n_pieces) for k in range(3)], axis=1)
    piece_centre /= np.maximum(piece_area, 1e-300)[:, None]
    offset = centres - piece_centre[piece]
    flux = np.bincount(piece, weights=np.einsum("ij,ij->i", cross, offset), minlength=n_pieces)
    reach = np.bincount(piece, weights=area * np.linalg.norm(offset, axis=1),
                        minlength=n_pieces)
    decided = np.abs(flux) >= OWN_WINDING_FLUX * np.maximum(reach, 1e-300)
    flip = np.where(decided, flux < 0, whole < 0)                # (n_pieces,)
    if not flip[piece].any():
        return f
    flipped = flip[piece]
    log.info("%s: triangles were wound inwards; flipped them (%d of %d triangles)", where,
             int(flipped.sum()), len(f))
    out = f.copy()
    out[flipped] = f[flipped][:, ::-1]
    return out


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
