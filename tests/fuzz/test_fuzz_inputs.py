"""Fault injection: damaged scans, landmark files, expression curves and option values.

Scans go through ``facefit personalize`` (with the tiny model, so a case fails at loading,
before any fit), landmark files through ``personalize`` of the bundled neutral scan,
curves through ``facefit animate``, options through the command that takes them.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from _fuzz_helpers import (
    EXPRESSIONS,
    POSE_COLUMNS,
    assert_refused,
    curves_csv,
    head_mesh,
    invoke,
    snapshot,
)

from facefit.animation.gltf import read_gltf_json
from facefit.geometry.scan import load_scan

pytestmark = pytest.mark.reliability


# ------------------------------------------------------------------ scans
FORMATS = ["ply", "ply_ascii", "obj", "stl", "stl_ascii", "off", "xyz"]


def _suffix(fmt: str) -> str:
    return "." + fmt.split("_")[0]


def _write_scan(path, fmt, vertices, faces) -> None:
    if fmt == "xyz":
        np.savetxt(path, vertices)
        return
    mesh = trimesh.Trimesh(vertices, faces, process=False, validate=False)
    kind = fmt.split("_")[0]
    if fmt == "ply_ascii":
        data = mesh.export(file_type="ply", encoding="ascii")
    elif fmt == "stl_ascii":
        data = mesh.export(file_type="stl_ascii")
    else:
        data = mesh.export(file_type=kind)
    path.write_bytes(data if isinstance(data, bytes) else data.encode())


def _mutated(fmt: str, mutation: str, seed: int = 0) -> bytes | tuple:
    mesh = head_mesh()
    v, f = np.array(mesh.vertices), np.array(mesh.faces)
    if mutation == "nan":
        v[5, 1] = np.nan
    elif mutation == "inf":
        v[7, 2] = np.inf
    elif mutation == "far":
        v[0] = 1e30
    elif mutation == "zero_extent":
        v[:] = (1.0, 2.0, 3.0)
    elif mutation == "collinear":
        v = np.outer(np.linspace(0, 100, len(v)), [1.0, 2.0, 3.0])
    elif mutation == "bad_index":
        f[3, 1] = 10**6
    elif mutation == "few_points":
        v = v[:5]
    return v, f


SCAN_MUTATIONS = {
    "nan": FORMATS, "inf": FORMATS, "far": FORMATS, "zero_extent": FORMATS,
    "collinear": [f for f in FORMATS if f != "xyz"],
    "bad_index": ["ply", "ply_ascii", "obj", "off"],
    "few_points": ["xyz"],
}
SCAN_CASES = [(fmt, m) for m, fmts in SCAN_MUTATIONS.items() for fmt in fmts]


def check_scan_refused(tmp_path, path, *words):
    model = tmp_path.parent / "fuzz-model.npz"
    if not model.exists():
        from _fuzz_helpers import tiny_model

        tiny_model().save(model)
    before = snapshot(tmp_path)
    result = invoke(["personalize", path, "-o", tmp_path / "out", "--model", model])
    line = assert_refused(result, path.name, *words)
    assert snapshot(tmp_path) == before, "output or temporary files were left behind"
    return line


@pytest.mark.parametrize(("fmt", "mutation"), SCAN_CASES)
def test_damaged_scan_values(tmp_path, fmt, mutation):
    path = tmp_path / f"scan{_suffix(fmt)}"
    v, f = _mutated(fmt, mutation)
    _write_scan(path, fmt, v, f)
    check_scan_refused(tmp_path, path)


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("seed", range(3))
def test_random_bytes_as_scan(tmp_path, fmt, seed):
    rng = np.random.default_rng(seed)
    path = tmp_path / f"scan{_suffix(fmt)}"
    path.write_bytes(rng.integers(0, 256, size=int(rng.integers(1, 4000)), dtype=np.uint8)
                     .tobytes())
    check_scan_refused(tmp_path, path)


@pytest.mark.parametrize("fmt", ["ply", "stl"])
@pytest.mark.parametrize("seed", range(3))
def test_truncated_binary_scan(tmp_path, fmt, seed):
    path = tmp_path / f"scan.{fmt}"
    mesh = head_mesh()
    _write_scan(path, fmt, mesh.vertices, mesh.faces)
    data = path.read_bytes()
    cut = int(np.random.default_rng(seed).integers(300, len(data) - 50))
    path.write_bytes(data[:cut])
    check_scan_refused(tmp_path, path)


@pytest.mark.parametrize("fmt", FORMATS)
def test_empty_scan(tmp_path, fmt):
    path = tmp_path / f"scan{_suffix(fmt)}"
    path.write_bytes(b"")
    check_scan_refused(tmp_path, path, "empty")


@pytest.mark.parametrize(("name", "header"), [
    ("binary_vertices", "format binary_little_endian 1.0\nelement vertex 4000000000\n"
                        "property float x\nproperty float y\nproperty float z\n"),
    ("binary_faces", "format binary_little_endian 1.0\nelement vertex 3\nproperty float x\n"
                     "property float y\nproperty float z\nelement face 3000000000\n"
                     "property list uchar int vertex_indices\n"),
    ("ascii_vertices", "format ascii 1.0\nelement vertex 2000000000\nproperty float x\n"
                       "property float y\nproperty float z\n"),
    ("big_endian", "format binary_big_endian 1.0\nelement vertex 49000000\n"
                   "property double x\nproperty double y\nproperty double z\n"),
    ("negative", "format ascii 1.0\nelement vertex -5\nproperty float x\n"),
    ("not_a_number", "format ascii 1.0\nelement vertex lots\nproperty float x\n"),
])
def test_ply_header_claims(tmp_path, name, header):
    """PLY headers claiming billions of elements are refused from the header, before any
    allocation (checked against the file size)."""
    path = tmp_path / "claims.ply"
    path.write_bytes(f"ply\n{header}end_header\n".encode() + b"\0" * 64)
    check_scan_refused(tmp_path, path)


@pytest.mark.parametrize("fmt", ["obj", "stl_ascii", "off", "ply_ascii", "ply"])
def test_cp1252_comment_is_read(tmp_path, monkeypatch, fmt):
    """One cp1252 byte in a comment: read without charset_normalizer (issue 12, defect 7)."""
    import sys

    monkeypatch.setitem(sys.modules, "charset_normalizer", None)  # as in a fresh venv
    mesh = head_mesh()
    path = tmp_path / f"scan{_suffix(fmt)}"
    _write_scan(path, fmt, mesh.vertices, mesh.faces)
    data = path.read_bytes()
    comment = {"obj": b"# caf\xe9 \x93quoted\x94\n", "off": b"# caf\xe9\n"}.get(fmt)
    if fmt == "stl_ascii":
        data = b"solid caf\xe9" + data[len(b"solid"):].split(b"\n", 1)[0][0:0] + b"\n" + \
            data.split(b"\n", 1)[1]
    elif fmt.startswith("ply"):
        first, rest = data.split(b"\n", 2)[:2], data.split(b"\n", 2)[2]
        data = b"\n".join(first) + b"\ncomment caf\xe9\n" + rest
    elif fmt == "off":
        data = data.replace(b"\n", b"\n" + comment, 1)
    else:
        data = comment + data
    path.write_bytes(data)
    scan = load_scan(path)
    assert scan.n_vertices == len(mesh.vertices)


def test_missing_and_folder_and_unknown_extension(tmp_path):
    check_scan_refused(tmp_path, tmp_path / "absent.ply", "not found")
    (tmp_path / "dir.ply").mkdir()
    check_scan_refused(tmp_path, tmp_path / "dir.ply")
    (tmp_path / "scan.abc").write_text("1 2 3\n")
    check_scan_refused(tmp_path, tmp_path / "scan.abc", "unsupported")


# ------------------------------------------------------------------ landmarks
def _landmark_rows(n=68, seed=0):
    return np.random.default_rng(seed).normal(scale=30.0, size=(n, 3))


def _pp(points, active=None):
    active = np.ones(len(points), bool) if active is None else active
    rows = "\n".join(f'<point x="{x}" y="{y}" z="{z}" active="{int(a)}" name="{i}"/>'
                     for i, ((x, y, z), a) in enumerate(zip(points, active, strict=True)))
    return f"<!DOCTYPE PickedPoints>\n<PickedPoints>\n{rows}\n</PickedPoints>\n"


BOMB = ('<?xml version="1.0"?>\n<!DOCTYPE lolz [\n <!ENTITY lol "lol">\n'
        + "".join(f' <!ENTITY lol{i} "{("&lol" + (str(i - 1) if i > 1 else "") + ";") * 10}">\n'
                  for i in range(1, 10))
        + ']>\n<PickedPoints><point x="&lol9;" y="0" z="0"/></PickedPoints>\n')
EXTERNAL = ('<?xml version="1.0"?>\n<!DOCTYPE p [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>\n'
            '<PickedPoints><point x="1" y="2" z="&xxe;"/></PickedPoints>\n')

LANDMARK_CASES = {
    "rows_67.txt": lambda p: np.savetxt(p, _landmark_rows(67)),
    "rows_69.txt": lambda p: np.savetxt(p, _landmark_rows(69)),
    "rows_1.txt": lambda p: np.savetxt(p, _landmark_rows(1)),
    "columns_2.txt": lambda p: np.savetxt(p, _landmark_rows()[:, :2]),
    "columns_4.txt": lambda p: np.savetxt(p, np.c_[_landmark_rows(), np.ones(68)]),
    "words.txt": lambda p: p.write_text("left eye corner\n" * 68),
    "ragged.txt": lambda p: p.write_text("1 2 3\n4 5\n" * 34),
    "empty.txt": lambda p: p.write_text(""),
    "comments_only.txt": lambda p: p.write_text("# nothing\n# here\n"),
    "all_nan.txt": lambda p: np.savetxt(p, np.full((68, 3), np.nan)),
    "three_defined.txt": lambda p: np.savetxt(p, np.r_[_landmark_rows(3),
                                                       np.full((65, 3), np.nan)]),
    "coincident.txt": lambda p: np.savetxt(p, np.ones((68, 3))),
    "collinear.txt": lambda p: np.savetxt(p, np.outer(np.arange(68.0), [1, 2, 3])),
    "inf.txt": lambda p: np.savetxt(p, np.r_[_landmark_rows(67), [[np.inf, 0, 0]]]),
    "binary.txt": lambda p: p.write_bytes(bytes(range(256)) * 4),
    "object.npy": lambda p: np.save(p, np.array([None] * 3, dtype=object), allow_pickle=True),
    "flat.npy": lambda p: np.save(p, np.arange(204.0)),
    "garbage.npy": lambda p: p.write_bytes(b"\x93NUMPY\x01\x00garbage"),
    "rows_50.npy": lambda p: np.save(p, _landmark_rows(50)),
    "no_points.pp": lambda p: p.write_text("<PickedPoints></PickedPoints>"),
    "missing_attr.pp": lambda p: p.write_text('<PickedPoints><point x="1" y="2"/></PickedPoints>'),
    "malformed.pp": lambda p: p.write_text("<PickedPoints><point x="),
    "all_inactive.pp": lambda p: p.write_text(_pp(_landmark_rows(), np.zeros(68, bool))),
    "entity_bomb.pp": lambda p: p.write_text(BOMB),
    "external_entity.pp": lambda p: p.write_text(EXTERNAL),
    "rows_12.pp": lambda p: p.write_text(_pp(_landmark_rows(12))),
    "huge.txt": lambda p: p.write_bytes(b"1 2 3\n" * 2_000_000),
    "unknown.lmk2": lambda p: np.savetxt(p, _landmark_rows()),
}


@pytest.mark.parametrize("name", sorted(LANDMARK_CASES))
def test_damaged_landmark_file(tmp_path, fuzz_inputs, name):
    path = tmp_path / name
    LANDMARK_CASES[name](path)
    before = snapshot(tmp_path)
    result = invoke(["personalize", fuzz_inputs["face"], "--landmarks", path,
                     "-o", tmp_path / "out"])
    line = assert_refused(result, name)
    assert "neutral.ply" not in line  # blamed on the landmark file, not the scan
    assert snapshot(tmp_path) == before


def test_landmark_count_mismatch_and_missing_file(tmp_path, fuzz_inputs):
    result = invoke(["personalize", fuzz_inputs["face"], "--landmarks", tmp_path / "none.txt",
                     "-o", tmp_path / "out"])
    assert_refused(result, "none.txt", "not found")
    result = invoke(["personalize", fuzz_inputs["face"], "--landmarks",
                     fuzz_inputs["face_landmarks"], "--landmarks", fuzz_inputs["face_landmarks"],
                     "-o", tmp_path / "out"])
    assert_refused(result, "--landmarks")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ curves
def _row(values):
    return "f000,1,0,0,0,0,0,0," + ",".join(values)


HEADER = f"{POSE_COLUMNS},{','.join(EXPRESSIONS)}"
CURVE_CASES = {
    "nan": f"{HEADER}\n{_row(['nan', '0', '0', '0'])}\n",
    "inf": f"{HEADER}\n{_row(['0', 'inf', '0', '0'])}\n",
    "minus_inf": f"{HEADER}\n{_row(['0', '0', '-inf', '0'])}\n",
    "overflow": f"{HEADER}\n{_row(['1e309', '0', '0', '0'])}\n",
    "huge_1e308": f"{HEADER}\n{_row(['1e308', '0', '0', '0'])}\n",
    "huge_negative": f"{HEADER}\n{_row(['0', '-1e30', '0', '0'])}\n",
    "beyond_1000": f"{HEADER}\n{_row(['0', '0', '0', '1500'])}\n",
    "text_cell": f"{HEADER}\n{_row(['smile', '0', '0', '0'])}\n",
    "empty_cell": f"{HEADER}\n{_row(['', '0', '0', '0'])}\n",
    "short_row": f"{HEADER}\n{_row(['0', '0'])}\n",
    "long_row": f"{HEADER}\n{_row(['0', '0', '0', '0', '0'])}\n",
    "missing_pose": HEADER.replace("rotvec_y,", "") + "\nf,1,0,0,0,0,0,0,0,0,0\n",
    "duplicate_column": f"{HEADER},{EXPRESSIONS[0]}\n{_row(['0'] * 5)}\n",
    "blank_column_name": f"{HEADER},,x\n{_row(['0'] * 6)}\n",
    "header_only": f"{HEADER}\n",
    "empty": "",
    "bom_only": "\ufeff",
    "no_expressions": f"{POSE_COLUMNS}\nf,1,0,0,0,0,0,0\n",
    "unknown_layout": "a,b,c\n1,2,3\n",
    "no_matching_names": f"{POSE_COLUMNS},foo,bar\nf,1,0,0,0,0,0,0,0.5,0.5\n",
    "time_decreasing": f"{HEADER},time\n{_row(['0'] * 4)},1.0\n{_row(['0'] * 4)},0.5\n",
    "time_nan": f"{HEADER},time\n{_row(['0'] * 4)},nan\n",
    "time_huge": f"{HEADER},time\n{_row(['0'] * 4)},0\n{_row(['0'] * 4)},1e12\n",
    "pose_nan": f"{HEADER}\nf,nan,0,0,0,0,0,0,0,0,0,0\n",
    "live_link_bad_timecode": ("Timecode,BlendShapeCount,EyeBlinkLeft\n10:00,61,0.5\n"),
    "live_link_missing_columns": "Timecode,BlendShapeCount,EyeBlinkLeft\n"
                                 "10:00:00:00.000,61,0.5\n",
    "quote_error": f'{HEADER}\n"f000,1,0,0,0,0,0,0,0,0,0,0\n',
}


def _animate(tmp_path, model, weights, *extra):
    before = snapshot(tmp_path)
    result = invoke(["animate", "-m", model, "-w", weights, "-o", tmp_path / "out.glb",
                     *extra])
    return before, result


@pytest.mark.parametrize("case", sorted(CURVE_CASES))
def test_damaged_curves(tmp_path, fuzz_inputs, case):
    path = tmp_path / "take.csv"
    path.write_text(CURVE_CASES[case], encoding="utf-8")
    before, result = _animate(tmp_path, fuzz_inputs["model"], path)
    assert_refused(result, "take.csv")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("case", ["latin1", "utf16", "binary", "folder", "absent"])
def test_unreadable_curves(tmp_path, fuzz_inputs, case):
    path = tmp_path / "take.csv"
    if case == "latin1":
        path.write_bytes(HEADER.encode() + b"\nf\xe9,1,0,0,0,0,0,0,0,0,0,0\n")
    elif case == "utf16":
        path.write_text(f"{HEADER}\n{_row(['0'] * 4)}\n", encoding="utf-16")
    elif case == "binary":
        path.write_bytes(np.random.default_rng(3).bytes(3000))
    elif case == "folder":
        path.mkdir()
    before, result = _animate(tmp_path, fuzz_inputs["model"], path)
    assert_refused(result, "take.csv")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("seed", range(12))
def test_random_cell_damage(tmp_path, fuzz_inputs, seed):
    """A random cell of a valid file replaced by a random token: refused cleanly, or
    accepted with a finite glTF (never infinite floats with exit 0)."""
    rng = np.random.default_rng(seed)
    weights = rng.uniform(0, 1, size=(5, len(EXPRESSIONS)))
    path = curves_csv(tmp_path / "take.csv", weights)
    lines = path.read_text().splitlines()
    r = int(rng.integers(1, len(lines)))
    cells = lines[r].split(",")
    c = int(rng.integers(1, len(cells)))
    cells[c] = str(rng.choice(["nan", "", "x", "1e309", "-7e5", "3.5", "-0.5", "1e-320",
                               "0x10", "1_000", " 2 ", "+1", "∞"]))
    lines[r] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    before, result = _animate(tmp_path, fuzz_inputs["model"], path)
    if result.exit_code == 0:
        gltf = read_gltf_json(tmp_path / "out.glb")
        for accessor in gltf["accessors"]:
            assert np.all(np.isfinite(accessor.get("min", []))), accessor
            assert np.all(np.isfinite(accessor.get("max", []))), accessor
    else:
        assert_refused(result, "take.csv")
        assert snapshot(tmp_path) == before


def test_unusual_weights_warn_but_work(tmp_path, fuzz_inputs):
    path = curves_csv(tmp_path / "take.csv", np.array([[0.0, 2.5, -1.5, 0.5]]))
    _, result = _animate(tmp_path, fuzz_inputs["model"], path)
    assert result.exit_code == 0, result.output
    assert "outside [-1, 2]" in result.output
    json.dumps(read_gltf_json(tmp_path / "out.glb"), allow_nan=False)


# ------------------------------------------------------------------ options
@pytest.mark.parametrize("value", ["-1", "nan", "inf", "-inf", "1e400", "-0.5"])
def test_track_temporal_weight(tmp_path, fuzz_inputs, value):
    before = snapshot(tmp_path)
    result = invoke(["track", fuzz_inputs["face"], "--model", fuzz_inputs["model"],
                     "-o", tmp_path / "out", f"--temporal-weight={value}"])
    assert_refused(result, "temporal_weight")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("value", ["-1", "6", "99", "4", "5"])
def test_personalize_subdivide(tmp_path, fuzz_inputs, monkeypatch, value):
    """Refused before the fit: out of 0..5, or (4, 5) more memory than the 8 GB given."""
    from facefit import _options

    monkeypatch.setattr(_options, "available_memory", lambda: 8 * 10**9)
    before = snapshot(tmp_path)
    result = invoke(["personalize", fuzz_inputs["face"], "-o", tmp_path / "out",
                     "--subdivide", value])
    assert_refused(result, "subdivide")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("value", ["0", "-30", "nan", "inf", "1e-300", "1e300"])
def test_animate_fps(tmp_path, fuzz_inputs, value):
    before, result = _animate(tmp_path, fuzz_inputs["model"], fuzz_inputs["curves"],
                              f"--fps={value}")
    assert_refused(result, "fps")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(("args", "word"), [
    (["--format", "webm"], "--format"),
    (["--format", "gltf"], "out.glb"),
])
def test_animate_format(tmp_path, fuzz_inputs, args, word):
    before, result = _animate(tmp_path, fuzz_inputs["model"], fuzz_inputs["curves"], *args)
    if word == "out.glb":
        assert result.exit_code == 0, result.output  # gltf + .glb is consistent
        return
    assert_refused(result, word)
    assert snapshot(tmp_path) == before


def test_units_option(tmp_path, fuzz_inputs):
    result = invoke(["personalize", fuzz_inputs["face"], "-o", tmp_path / "out",
                     "--model", fuzz_inputs["model"], "--units", "furlong"])
    assert_refused(result, "units")
    assert not (tmp_path / "out").exists()
