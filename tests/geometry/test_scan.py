"""Scan loading, validation, cleaning and unit handling."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import trimesh
from _geometry_helpers import sampled_cap

from facefit.errors import FileFormatError, InvalidInputError
from facefit.geometry.laplacian import smoothed_vertices
from facefit.geometry.mesh import face_normals
from facefit.geometry.pointcloud import estimate_point_normals
from facefit.geometry.scan import (
    CLOUD_SUFFIXES,
    MESH_SUFFIXES,
    SCAN_SUFFIXES,
    Scan,
    infer_units,
    load_scan,
    scan_normals,
)


def head_mesh(radius_mm: float = 90.0) -> trimesh.Trimesh:
    """A head-sized open surface: the front half of a sphere (outward normals)."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=radius_mm)
    keep = sphere.triangles_center[:, 2] > 0
    return trimesh.Trimesh(sphere.vertices, sphere.faces[keep], process=False)


def test_infer_units_picks_head_size():
    assert infer_units(0.22) == "m"
    assert infer_units(22.0) == "cm"
    assert infer_units(220.0) == "mm"
    assert infer_units(120.0) == "mm"  # a face-only scan
    assert infer_units(0.6) == "m"  # head and shoulders


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".stl", ".off", ".glb"])
@pytest.mark.parametrize(("unit", "factor"), [("mm", 1.0), ("m", 1e-3)])
def test_load_mesh_formats_and_units(tmp_path, suffix, unit, factor, caplog):
    mesh = head_mesh()
    scaled = trimesh.Trimesh(mesh.vertices * factor, mesh.faces, process=False)
    path = tmp_path / f"head{suffix}"
    scaled.export(path)
    with caplog.at_level(logging.INFO, logger="facefit.geometry.scan"):
        scan = load_scan(path)
    assert scan.units == unit
    assert scan.to_mm == pytest.approx(1.0 / factor)
    assert "assuming units" in caplog.text
    assert not scan.is_point_cloud
    used = np.unique(mesh.faces)
    assert len(scan.vertices) == len(used)  # unreferenced sphere vertices removed
    # Same geometry in mm (float32 in STL/GLB: ~1e-5 relative).
    assert np.ptp(scan.vertices, axis=0).max() == pytest.approx(180.0, rel=1e-3)
    assert len(scan.faces) == len(mesh.faces)
    # Outward normals on a sphere are radial.
    radial = scan.vertices / np.linalg.norm(scan.vertices, axis=1, keepdims=True)
    assert np.median(np.einsum("ij,ij->i", radial, scan.normals)) > 0.99
    assert scan.boundary_vertices.any() and not scan.boundary_vertices.all()
    assert len(scan.source_indices) == len(scan.vertices)


def test_ply_keeps_vertex_order(tmp_path):
    mesh = head_mesh()
    used = np.unique(mesh.faces)
    compact = trimesh.Trimesh(mesh.vertices[used], np.searchsorted(used, mesh.faces),
                              process=False)
    path = tmp_path / "a.ply"
    compact.export(path)
    scan = load_scan(path, units="mm")
    np.testing.assert_allclose(scan.vertices, compact.vertices, atol=1e-4)
    np.testing.assert_array_equal(scan.faces, compact.faces)


def test_point_clouds_xyz_and_ply(tmp_path):
    mesh = head_mesh()
    pts = np.unique(mesh.faces)
    cloud = mesh.vertices[pts]
    xyz = tmp_path / "c.xyz"
    np.savetxt(xyz, cloud / 10.0)  # centimetres
    scan = load_scan(xyz)
    assert scan.is_point_cloud and scan.units == "cm"
    assert scan.faces.shape == (0, 3)
    radial = scan.vertices / np.linalg.norm(scan.vertices, axis=1, keepdims=True)
    # PCA normals on a 5 mm-spaced sphere sampling: within a few degrees of radial.
    assert np.median(np.abs(np.einsum("ij,ij->i", radial, scan.normals))) > 0.98
    # Oriented outwards (away from the centroid) for nearly all points.
    assert np.mean(np.einsum("ij,ij->i", radial, scan.normals) > 0) > 0.95
    # The rim of the hemisphere is detected as a border, the pole is not.
    rim = np.abs(scan.vertices[:, 2]) < 5
    pole = scan.vertices[:, 2] > 80
    assert scan.boundary_vertices[rim].mean() > 0.5
    assert not scan.boundary_vertices[pole].any()
    ply = tmp_path / "c.ply"
    trimesh.PointCloud(cloud).export(ply)
    scan2 = load_scan(ply, units="mm")
    assert scan2.is_point_cloud and len(scan2.vertices) == len(cloud)


def test_wrong_explicit_unit_warns(tmp_path, caplog):
    path = tmp_path / "h.ply"
    head_mesh().export(path)
    with caplog.at_level(logging.WARNING, logger="facefit.geometry.scan"):
        scan = load_scan(path, units="m")
    assert scan.units == "m"  # obeyed, but flagged
    assert "implausible" in caplog.text and "'mm'" in caplog.text


def test_cleaning_drops_degenerate_duplicate_and_junk(caplog):
    mesh = head_mesh()
    v = mesh.vertices.copy()
    f = mesh.faces.copy()
    n = len(v)
    # A speck far away (junk), a duplicate triangle, a zero-area triangle.
    speck = np.array([[500.0, 0, 0], [501.0, 0, 0], [500.0, 1.0, 0]])
    v = np.vstack([v, speck])
    f = np.vstack([f, [[n, n + 1, n + 2]], f[:1], f[:1, ::-1], [[f[0, 0], f[0, 0], f[0, 1]]]])
    with caplog.at_level(logging.INFO, logger="facefit.geometry.scan"):
        scan = Scan.from_arrays(v, f)
    assert len(scan.faces) == len(mesh.faces)
    assert scan.vertices[:, 0].max() < 100  # speck gone
    assert "1 degenerate and 2 duplicate" in caplog.text
    assert "dropped 1 small pieces" in caplog.text


def test_small_piece_inside_is_kept():
    mesh = head_mesh()
    v, f = mesh.vertices, mesh.faces
    eye = trimesh.creation.icosphere(subdivisions=2, radius=12.0)
    ev = eye.vertices + np.array([30.0, 30.0, 60.0])
    scan = Scan.from_arrays(np.vstack([v, ev]), np.vstack([f, eye.faces + len(v)]))
    # The eyeball-like piece sits inside the head's box and has ~1% of its area: kept.
    assert len(scan.faces) == len(f) + len(eye.faces)


def test_small_pieces_of_a_face_beside_a_larger_table_are_kept():
    # What one camera sees of a face falls apart into a main piece and bits (an ear, the
    # far cheek); beside a table larger than the head they were judged against the table's
    # box, which is flat, and dropped (a one-camera scan beside a floor lost 5 of its 7
    # pieces and its alignment, 38 mm off). They sit inside the head piece's box: kept.
    mesh = head_mesh()
    v, f = mesh.vertices, mesh.faces
    bit = trimesh.creation.icosphere(subdivisions=1, radius=6.0)     # 80 triangles
    bv = bit.vertices + np.array([40.0, -20.0, 40.0])
    n = 40
    g = np.linspace(-300.0, 300.0, n)
    x, z = np.meshgrid(g, g)
    floor = np.c_[x.ravel(), np.full(x.size, -150.0), z.ravel()]
    idx = np.arange(n * n).reshape(n, n)
    quads = np.c_[idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(),
                  idx[1:, 1:].ravel()]
    floor_faces = np.r_[quads[:, [0, 1, 2]], quads[:, [1, 3, 2]]]
    vertices = np.vstack([v, bv, floor])
    faces = np.vstack([f, bit.faces + len(v), floor_faces + len(v) + len(bv)])
    scan = Scan.from_arrays(vertices, faces, units="mm")
    assert len(scan.faces) == len(faces)
    # the same bit far from the head is a speck
    lifted = bv + np.array([0.0, 400.0, 0.0])
    far = Scan.from_arrays(np.vstack([v, lifted, floor]), faces, units="mm")
    assert len(far.faces) == len(faces) - len(bit.faces)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("", "empty"),
        ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n", "parse"),
    ],
)
def test_unreadable_files(tmp_path, content, message):
    path = tmp_path / "bad.ply"
    path.write_text(content)
    with pytest.raises(FileFormatError, match=message) as err:
        load_scan(path)
    assert "bad.ply" in str(err.value)


def test_missing_and_unsupported(tmp_path):
    with pytest.raises(FileFormatError, match="not found"):
        load_scan(tmp_path / "nope.ply")
    other = tmp_path / "x.abc"
    other.write_text("1 2 3")
    with pytest.raises(FileFormatError, match="unsupported"):
        load_scan(other)
    with pytest.raises(InvalidInputError):
        load_scan(other, units="inch")


def test_nan_and_out_of_range_rejected(tmp_path):
    mesh = head_mesh()
    v = mesh.vertices.copy()
    v[3] = np.nan
    with pytest.raises(FileFormatError, match="NaN"):
        Scan.from_arrays(v, mesh.faces)
    f = mesh.faces.copy()
    f[0, 0] = len(v) + 5
    with pytest.raises(FileFormatError, match="out of range"):
        Scan.from_arrays(mesh.vertices, f)
    path = tmp_path / "n.xyz"
    path.write_text("1 2 3\nnan 1 2\n" + "0 0 0\n" * 20)
    with pytest.raises(FileFormatError, match=r"n\.xyz"):
        load_scan(path)
    with pytest.raises(FileFormatError, match="zero extent"):
        Scan.from_arrays(np.zeros((20, 3)))


def test_point_cloud_normals_in_the_file_are_kept(tmp_path):
    from facefit.geometry.scan import load_scan

    rng = np.random.default_rng(4)
    points = rng.normal(size=(300, 3)) * np.array([60.0, 80.0, 5.0])  # a noisy slab, mm
    normals = rng.normal(size=(300, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)  # not the slab's: must survive
    header = ("ply\nformat ascii 1.0\nelement vertex 300\n"
              + "".join(f"property float {a}\n" for a in ("x", "y", "z", "nx", "ny", "nz"))
              + "end_header\n")
    rows = "\n".join(" ".join(f"{v:.7f}" for v in row) for row in np.c_[points, normals])
    (tmp_path / "cloud.ply").write_text(header + rows + "\n")
    np.savetxt(tmp_path / "cloud.xyz", np.c_[points, normals])
    for name in ("cloud.ply", "cloud.xyz"):
        scan = load_scan(tmp_path / name, units="mm")
        assert scan.is_point_cloud
        # float32 in the PLY: 1e-6 relative
        np.testing.assert_allclose(scan.normals, normals, atol=1e-5)


def test_binary_ply_cloud_normals_are_kept(tmp_path):
    """A binary PLY's normals come out of trimesh as a structured array, not a dict."""
    from facefit.geometry.scan import load_scan

    rng = np.random.default_rng(5)
    points = rng.normal(size=(300, 3)) * np.array([60.0, 80.0, 5.0])
    normals = rng.normal(size=(300, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    trimesh.Trimesh(points, np.zeros((0, 3), int), vertex_normals=normals,
                    process=False).export(tmp_path / "cloud.ply")
    scan = load_scan(tmp_path / "cloud.ply", units="mm")
    assert scan.is_point_cloud
    np.testing.assert_allclose(scan.normals, normals, atol=1e-6)  # float32 in the file


def test_a_cloud_scan_computes_normals_on_first_use_and_pickles():
    import pickle

    points = sampled_cap()
    scan = Scan.from_arrays(points)
    cloud = scan.own_neighbourhoods()
    assert cloud is not None and not cloud._known.any()
    normals, rim = scan.normals, scan.boundary_vertices  # computed here, all of them
    assert cloud._known.all() and normals.shape == points.shape and rim.shape == (3000,)
    np.testing.assert_array_equal(normals, estimate_point_normals(points))
    back = pickle.loads(pickle.dumps(scan))
    np.testing.assert_array_equal(back.normals, normals)
    assert back.own_neighbourhoods() is not None
    # replaced data no longer matches the neighbourhoods: they are not used for it
    scan.normals = -normals
    assert scan.own_neighbourhoods() is None
    moved = Scan(vertices=points + 1.0, faces=scan.faces, normals=normals,
                 neighbourhoods=cloud)
    assert moved.own_neighbourhoods() is None
    assert Scan(vertices=points, faces=scan.faces, normals=normals).boundary_vertices.size == 0


def test_scan_suffixes_are_what_load_scan_reads_but_txt(tmp_path):
    # folders are searched for SCAN_SUFFIXES: every type load_scan reads, except .txt
    # (landmark files, <scan>.lmk68.txt, share it); one list, so the two cannot drift
    assert len(set(SCAN_SUFFIXES)) == len(SCAN_SUFFIXES)
    assert set(SCAN_SUFFIXES) == (MESH_SUFFIXES | CLOUD_SUFFIXES) - {".txt"}
    points = np.random.default_rng(7).normal(size=(50, 3)) * np.array([60.0, 80.0, 20.0])
    np.savetxt(tmp_path / "cloud.pts", points)
    scan = load_scan(tmp_path / "cloud.pts", units="mm")
    assert scan.is_point_cloud
    np.testing.assert_allclose(scan.vertices, points, atol=1e-12)


def _outward_fraction(scan, members: np.ndarray) -> float:
    """Fraction of a piece's triangles whose normal points away from the piece's centroid."""
    tri = scan.vertices[scan.faces]
    keep = members[scan.faces[:, 0]]
    normal = np.cross(tri[keep, 1] - tri[keep, 0], tri[keep, 2] - tri[keep, 0])
    centre = scan.vertices[members].mean(axis=0)
    return float(np.mean(np.einsum("ij,ij->i", normal, tri[keep].mean(axis=1) - centre) > 0))


def test_a_large_flat_piece_does_not_turn_the_face_inside_out():
    # An outward-wound face cap (70 mm) beside a 600 mm table wound towards the cap: about
    # the whole mesh's centroid the table's flux outweighs the face's, which flipped every
    # triangle (the face inside out, then aligned back to front). Each piece now decides its
    # own winding; the table, flat, follows the whole mesh. And the cap, 9 % of the table's
    # area, is kept: 10k triangles are no speck.
    cap = trimesh.creation.icosphere(subdivisions=5, radius=70.0)
    cap = cap.submesh([np.flatnonzero(cap.triangles_center[:, 2] > 0)], append=True)
    table = np.array([[-300, -150, -300], [300, -150, -300], [300, -150, 300], [-300, -150, 300]],
                     float)
    table_faces = np.array([[0, 1, 2], [0, 2, 3]]) + len(cap.vertices)   # normals along +y
    vertices = np.vstack([cap.vertices, table])
    faces = np.vstack([cap.faces, table_faces])
    scan = Scan.from_arrays(vertices, faces, units="mm")
    assert scan.n_vertices == len(vertices)
    on_cap = np.arange(scan.n_vertices) < len(cap.vertices)
    assert _outward_fraction(scan, on_cap) > 0.99
    # the cap alone, wound inwards, is still flipped
    inward = Scan.from_arrays(cap.vertices, cap.faces[:, ::-1], units="mm")
    assert _outward_fraction(inward, np.ones(inward.n_vertices, bool)) > 0.99


def test_scan_normals_follow_the_shape_not_the_noise():
    # A 90 mm sphere at ~1.7 mm edges with 0.4 mm of noise along the normals, as a noisy
    # scanner gives: its triangles' own normals are tens of degrees off the sphere's, the
    # smoothed shape's a few.
    sphere = trimesh.creation.icosphere(subdivisions=6, radius=90.0)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    radial = v / np.linalg.norm(v, axis=1, keepdims=True)
    noisy = v + radial * np.random.default_rng(0).normal(0.0, 0.4, (len(v), 1))
    centres = noisy[f].mean(axis=1)
    true = centres / np.linalg.norm(centres, axis=1, keepdims=True)

    def degrees(n):
        return np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", n, true), -1, 1)))

    triangles, vertices = scan_normals(noisy, f)
    assert np.median(degrees(face_normals(noisy, f))) > 15.0
    assert np.median(degrees(triangles)) < 6.0
    assert np.median(np.degrees(np.arccos(np.einsum("ij,ij->i", vertices, radial)))) < 4.0
    # smoothing moves the surface by about the noise, not more: the sphere shrinks a little
    radius = np.linalg.norm(smoothed_vertices(noisy, f), axis=1)
    assert abs(np.median(radius) - 90.0) < 0.1
