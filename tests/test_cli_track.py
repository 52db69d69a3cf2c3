"""`facefit track` through Typer's CliRunner on small synthetic PLY frames."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import trimesh
from _synthetic import bumps, face_model
from typer.testing import CliRunner

from facefit.cli import app
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.subdivision import midpoint_subdivision
from facefit.geometry.transforms import Similarity

runner = CliRunner()
EXPRESSIONS = ["jawOpen", "browInnerUp", "mouthSmile_L"]


def small_face_model():
    """The synthetic face of the fitting tests, coarse (305 vertices), 3 identity modes."""
    return face_model(3, 3, expression_names=EXPRESSIONS, name="cli-track-toy")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A saved model and two PLY frames: ``a_first.ply`` in mm, ``b_second.ply`` in metres."""
    root = tmp_path_factory.mktemp("track")
    model = small_face_model()
    model.save(root / "model.npz")
    frames = root / "frames"
    frames.mkdir()
    truth = np.array([[0.5, 0.1, 0.3], [0.6, 0.1, 0.35]])
    poses = [Similarity.from_rotvec(1.0, [0.05, 0.3, -0.1], [10.0, -5.0, 40.0]),
             Similarity.from_rotvec(1.0, [0.06, 0.3, -0.1], [11.0, -5.0, 40.0])]
    expected = {}
    for (stem, to_units), psi, pose in zip((("a_first", 1.0), ("b_second", 1e-3)), truth, poses,
                                           strict=True):
        vertices = pose.apply(model.instance(None, psi))
        operator, fine = midpoint_subdivision(model.faces, len(vertices))
        trimesh.Trimesh(operator @ vertices * to_units, fine, process=False).export(
            frames / f"{stem}.ply")
        np.savetxt(frames / f"{stem}.lmk68.txt",
                   vertices[model.landmarks["ibug68"]] * to_units)
        expected[stem] = (vertices * to_units, psi, to_units)
    return root, model, expected


def test_track_writes_coefficients_and_fits(setup):
    root, model, expected = setup
    out = root / "out"
    # the folder expands to its two PLY files in name order (.txt landmarks are not frames)
    result = runner.invoke(app, ["track", str(root / "frames"), "--model",
                                 str(root / "model.npz"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "2 frame(s)" in result.stdout
    with open(out / "coefficients.csv", newline="") as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["frame", "scale", "rotvec_x", "rotvec_y", "rotvec_z", "translation_x",
                       "translation_y", "translation_z", *EXPRESSIONS]
    assert [r[0] for r in rows[1:]] == ["a_first", "b_second"]
    for row in rows[1:]:
        vertices, psi, to_units = expected[row[0]]
        values = np.array(row[1:], dtype=float)
        # automatic alignment, 25 iterations on frame 0, then a warm start: measured ≤ 0.03
        np.testing.assert_allclose(values[7:], psi, atol=0.06)
        assert values[0] == pytest.approx(to_units, rel=0.01)  # scale in the frame's units
        mesh = trimesh.load(out / "fits" / f"{row[0]}.ply", process=False)
        np.testing.assert_array_equal(mesh.faces, model.faces)
        # in the frame's units: measured ≤ 1.3 mm from the truth (the warm start lags a
        # little, see tests/fitting/test_tracking.py); a unit mix-up would be ×1000
        assert np.abs(mesh.vertices - vertices).max() < 3.0 * to_units
    assert sorted(p.name for p in (out / "fits").iterdir()) == ["a_first.ply", "b_second.ply"]


def test_track_with_landmarks_and_temporal_weight(setup):
    root, _, expected = setup
    frames = [str(root / "frames" / f"{s}.ply") for s in expected]
    marks = [a for s in expected for a in ("--landmarks", str(root / "frames" / f"{s}.lmk68.txt"))]
    out = root / "out_lmk"
    result = runner.invoke(app, ["track", *frames, "--model", str(root / "model.npz"),
                                 "-o", str(out), *marks, "--temporal-weight", "10"])
    assert result.exit_code == 0, result.output
    rows = list(csv.reader(open(out / "coefficients.csv", newline="")))
    assert len(rows) == 3
    for row in rows[1:]:
        np.testing.assert_allclose(np.array(row[8:], float), expected[row[0]][1], atol=0.06)


def test_bad_frame_is_one_line_error_and_no_output(setup, tmp_path):
    root, _, _ = setup
    broken = tmp_path / "broken.ply"
    broken.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n"
                       b"property float x\nend_header\n\x00\x01")
    out = tmp_path / "out"
    result = runner.invoke(app, ["track", str(root / "frames" / "a_first.ply"), str(broken),
                                 "--model", str(root / "model.npz"), "-o", str(out)])
    assert result.exit_code == 1
    assert "Traceback" not in result.output
    # INFO lines of the frames loaded before it may precede; the error is the last line
    lines = result.stderr.strip().splitlines()
    assert lines[-1].startswith("error:") and "broken.ply" in lines[-1], lines
    assert sum(line.startswith("error:") for line in lines) == 1
    assert not out.exists()


def test_missing_frame_is_an_error(setup, tmp_path):
    root, _, _ = setup
    out = tmp_path / "out"
    result = runner.invoke(app, ["track", str(tmp_path / "nope*.ply"), "--model",
                                 str(root / "model.npz"), "-o", str(out)])
    assert result.exit_code == 1
    assert "no such file" in result.stderr
    assert not out.exists()


def test_landmark_count_mismatch(setup, tmp_path):
    root, _, _ = setup
    out = tmp_path / "out"
    result = runner.invoke(app, ["track", str(root / "frames"), "--model",
                                 str(root / "model.npz"), "-o", str(out), "--landmarks",
                                 str(root / "frames" / "a_first.lmk68.txt")])
    assert result.exit_code == 1
    assert "1 --landmarks file(s) for 2" in result.stderr
    assert not out.exists()


def test_strict_refuses_an_implausible_frame_and_writes_nothing(setup, tmp_path):
    # another face than the toy model's (its identity moved, plus 3 mm bumps): the frame
    # still fits, but implausibly far off
    model = small_face_model()
    unit = model.mean / np.linalg.norm(model.mean, axis=1, keepdims=True)
    relief = 3.0 * bumps(unit, [[0.3, 0.1, 1], [-0.3, 0.3, 1], [0.1, -0.4, 1]], 0.1).sum(1)
    other = model.with_mean(model.instance(np.random.default_rng(5).normal(size=3))
                            + relief[:, None] * vertex_normals(model.mean, model.faces))
    frame = tmp_path / "other_face.ply"
    trimesh.Trimesh(other.instance(), other.faces, process=False).export(frame)
    model.save(tmp_path / "toy.npz")
    loose = runner.invoke(app, ["track", str(frame), "--model", str(tmp_path / "toy.npz"),
                                "-o", str(tmp_path / "loose")])
    assert loose.exit_code == 0, loose.output
    strict = runner.invoke(app, ["track", str(frame), "--model", str(tmp_path / "toy.npz"),
                                 "-o", str(tmp_path / "strict"), "--strict"])
    assert strict.exit_code == 1
    assert "--strict" in strict.output and "other_face.ply" in strict.output
    assert not (tmp_path / "strict").exists()
