"""The vectorised OBJ reader used by the ICT and FaceWarehouse loaders."""

from __future__ import annotations

import numpy as np
import pytest

from facefit.errors import FileFormatError
from facefit.models.formats.obj import fan_triangulate, parse_obj_vertices, read_obj

OBJ = """# comment
mtllib x.mtl
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0.5 0.5 1e-1
vt 0 0
vt 1 0
usemtl a
f 1/1 2/2 3/1 4/2
f 1//1 3//1 5//1
f -1 -2 -3
f 1 2 3 4 5
"""


def test_reads_mixed_polygons_and_index_forms(tmp_path):
    path = tmp_path / "m.obj"
    path.write_text(OBJ)
    mesh = read_obj(path)
    np.testing.assert_array_equal(mesh.vertices[4], [0.5, 0.5, 0.1])
    np.testing.assert_array_equal(mesh.polygon_sizes, [4, 3, 3, 5])
    np.testing.assert_array_equal(mesh.faces, [
        [0, 1, 2], [0, 2, 3],          # quad -> (a,b,c), (a,c,d)
        [0, 2, 4],
        [4, 3, 2],                     # negative (relative) indices
        [0, 1, 2], [0, 2, 3], [0, 3, 4],
    ])
    np.testing.assert_array_equal(mesh.face_to_polygon, [0, 0, 1, 2, 3, 3, 3])


def test_fan_triangulate_counts():
    faces, polygon = fan_triangulate(np.arange(10), np.array([3, 3, 4]))
    np.testing.assert_array_equal(faces, [[0, 1, 2], [3, 4, 5], [6, 7, 8], [6, 8, 9]])
    np.testing.assert_array_equal(polygon, [0, 1, 2, 2])


def test_vertex_colours_are_dropped(tmp_path):
    path = tmp_path / "c.obj"
    path.write_text("v 1 2 3 0.5 0.5 0.5\nv 4 5 6 1 1 1\n")
    np.testing.assert_array_equal(parse_obj_vertices(path), [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize("text, message", [
    ("", "expected 'v x y z' lines"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "expected 'f' lines"),
    ("v 0 0 0\nv 1 x 0\nv 0 1 0\nf 1 2 3\n", "'v' lines: expected numbers"),
    ("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n", "expected every 'v' line to hold 3 numbers"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", r"face indices must be in 1..3 .* found 1..9"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "face 0: expected at least 3 corners, found 2"),
])
def test_malformed_obj(tmp_path, text, message):
    path = tmp_path / "bad.obj"
    path.write_text(text)
    with pytest.raises(FileFormatError, match=message) as info:
        read_obj(path)
    assert "bad.obj" in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileFormatError, match=r"no such file"):
        read_obj(tmp_path / "none.obj")
