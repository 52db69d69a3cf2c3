"""Rigs for other tools: head pose, per-target normals, pose-less CSVs, range warnings,
Live Link export and mesh-sequence units."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import trimesh
from _animation_helpers import accessor, coefficients_csv, load_gltf
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from facefit.animation import map_curves_to_model, read_curves, write_gltf
from facefit.animation.curves import ExpressionCurves, outside_unit_range
from facefit.animation.gltf import head_pose, target_normal_deltas, vertex_normals
from facefit.animation.livelink import live_link_timecodes, write_live_link
from facefit.animation.names import LIVE_LINK_NAMES
from facefit.cli import app

runner = CliRunner()


@pytest.fixture
def model_file(tmp_path, ict_sphere):
    path = tmp_path / "person.npz"
    ict_sphere.save(path)
    return path


def _posed_csv(path, names, weights, rotvecs, translations, scales):
    header = ["frame", "scale", "rotvec_x", "rotvec_y", "rotvec_z", "translation_x",
              "translation_y", "translation_z", *names]
    lines = [",".join(header)]
    for k, w in enumerate(weights):
        lines.append(",".join([f"f{k}", f"{scales[k]:.9g}", *(f"{v:.9g}" for v in rotvecs[k]),
                               *(f"{v:.9g}" for v in translations[k]),
                               *(f"{x:.6f}" for x in w)]))
    path.write_text("\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------- head pose
def test_head_pose_in_metres_from_mm_and_metre_frames(tmp_path):
    rotvecs = np.array([[0.0, 0.1, 0.0], [0.05, 0.2, -0.1], [0.0, 0.3, 0.0]])
    # frame 0 and 2 in mm (scale ~1), frame 1 in metres (scale ~0.001, translation in m)
    translations = np.array([[10.0, -5.0, 500.0], [0.011, -0.005, 0.5], [12.0, -5.0, 480.0]])
    scales = [1.02, 0.00103, 0.98]
    csv = _posed_csv(tmp_path / "c.csv", ["jawOpen"], [[0.1], [0.2], [0.3]], rotvecs,
                     translations, scales)
    rotvec, translation = head_pose(read_curves(csv))
    np.testing.assert_allclose(rotvec, rotvecs, atol=1e-9)
    np.testing.assert_allclose(translation, [[0.010, -0.005, 0.5], [0.011, -0.005, 0.5],
                                             [0.012, -0.005, 0.48]], atol=1e-12)


def test_glb_carries_head_pose_as_node_animation(tmp_path, ict_sphere, gltf_validator):
    rotvecs = np.array([[0.0, 0.0, 0.0], [0.0, 0.4, 0.0], [0.0, 0.8, 0.1]])
    translations = np.array([[0.0, 0.0, 400.0], [20.0, 0.0, 400.0], [40.0, 5.0, 390.0]])
    csv = _posed_csv(tmp_path / "c.csv", ["jawOpen"], [[0.0], [0.5], [1.0]], rotvecs,
                     translations, [1.0, 1.0, 1.0])
    curves = read_curves(csv)
    mapped = map_curves_to_model(curves, ict_sphere)
    result = write_gltf(ict_sphere, mapped.weights, mapped.times, tmp_path / "posed.glb",
                        head_pose=head_pose(curves))
    assert result.head_pose
    gltf, blob = load_gltf(tmp_path / "posed.glb")
    channels = {c.target.path: c.sampler for c in gltf.animations[0].channels}
    assert set(channels) == {"weights", "rotation", "translation"}
    samplers = gltf.animations[0].samplers
    quats = accessor(gltf, blob, samplers[channels["rotation"]].output)
    moves = accessor(gltf, blob, samplers[channels["translation"]].output)
    np.testing.assert_allclose(Rotation.from_quat(quats).as_rotvec(), rotvecs, atol=1e-6)
    np.testing.assert_allclose(moves, translations / 1000.0, atol=1e-7)  # metres
    # the rest pose is the first frame's
    np.testing.assert_allclose(gltf.nodes[0].translation, [0.0, 0.0, 0.4], atol=1e-7)
    issues = gltf_validator(tmp_path / "posed.glb")["issues"]
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues["messages"]


def test_animate_cli_pose_and_no_pose(tmp_path, model_file):
    csv = coefficients_csv(tmp_path / "c.csv", ["jawOpen"], np.array([[0.0], [1.0]]))
    for flags, paths in (([], {"weights", "rotation", "translation"}),
                         (["--no-pose"], {"weights"})):
        out = tmp_path / f"a{len(flags)}.glb"
        result = runner.invoke(app, ["animate", "-m", str(model_file), "-w", str(csv),
                                     "-o", str(out), *flags])
        assert result.exit_code == 0, result.output
        gltf, _ = load_gltf(out)
        assert {c.target.path for c in gltf.animations[0].channels} == paths
        assert ("head pose" in result.stdout) == (not flags)


def test_csv_without_pose_columns(tmp_path, model_file):
    path = tmp_path / "weights.csv"
    path.write_text("frame,jawOpen,eyeBlink_L\na,0.0,0.25\nb,0.5,1.0\n")
    curves = read_curves(path, fps=10)
    assert curves.pose_names == [] and curves.names == ["jawOpen", "eyeBlink_L"]
    np.testing.assert_allclose(curves.weights, [[0.0, 0.25], [0.5, 1.0]])
    np.testing.assert_allclose(curves.times, [0.0, 0.1])
    assert head_pose(curves) is None
    out = tmp_path / "a.glb"
    result = runner.invoke(app, ["animate", "-m", str(model_file), "-w", str(path), "-o",
                                 str(out)])
    assert result.exit_code == 0, result.output
    gltf, _ = load_gltf(out)
    assert [c.target.path for c in gltf.animations[0].channels] == ["weights"]
    # some but not all pose columns is still an error
    (tmp_path / "half.csv").write_text("frame,scale,jawOpen\na,1,0\n")
    with pytest.raises(Exception, match="missing column"):
        read_curves(tmp_path / "half.csv")


# --------------------------------------------------------------------- target normals
def test_target_normals_are_the_change_of_the_vertex_normals(tmp_path, ict_sphere):
    weights = np.zeros((2, ict_sphere.n_expression))
    weights[1, 3] = 1.0
    write_gltf(ict_sphere, weights, [0.0, 1.0], tmp_path / "n.glb")
    gltf, blob = load_gltf(tmp_path / "n.glb")
    prim = gltf.meshes[0].primitives[0]
    base = accessor(gltf, blob, prim.attributes.POSITION).astype(np.float64)
    base_n = accessor(gltf, blob, prim.attributes.NORMAL).astype(np.float64)
    for j in (3, 40):
        delta = accessor(gltf, blob, prim.targets[j]["POSITION"]).astype(np.float64)
        dn = accessor(gltf, blob, prim.targets[j]["NORMAL"]).astype(np.float64)
        expected = vertex_normals(base + delta, ict_sphere.faces)
        np.testing.assert_allclose(base_n + dn, expected, atol=1e-5)  # float32 storage
        # a 4 mm bump on a 90 mm sphere tilts normals by up to ~0.1 rad: not a no-op
        assert np.abs(dn).max() > 0.02


def test_target_normals_can_be_left_out_and_cost_12_bytes_per_vertex(tmp_path, ict_sphere):
    weights = np.random.default_rng(0).uniform(size=(5, ict_sphere.n_expression))
    times = np.arange(5) / 30
    with_n = write_gltf(ict_sphere, weights, times, tmp_path / "with.glb")
    without = write_gltf(ict_sphere, weights, times, tmp_path / "without.glb",
                         target_normals=False)
    assert with_n.target_normals and not without.target_normals
    gltf, _ = load_gltf(tmp_path / "without.glb")
    assert all(set(t) == {"POSITION"} for t in gltf.meshes[0].primitives[0].targets)
    extra = with_n.size_bytes - without.size_bytes
    payload = ict_sphere.n_expression * ict_sphere.n_vertices * 12  # float32 × 3
    assert payload <= extra < payload + ict_sphere.n_expression * 200  # + accessor JSON


def test_zero_target_has_zero_normal_offsets(ict_sphere):
    base = ict_sphere.instance()
    deltas = np.zeros((2, *base.shape), dtype=np.float32)
    deltas[1, :10] = 1.0
    out = target_normal_deltas(base, deltas, ict_sphere.faces)
    assert not out[0].any() and out[1].any()


# ------------------------------------------------------------- weights outside [0, 1]
def test_warning_names_columns_and_frames(tmp_path, caplog):
    weights = np.full((8, 3), 0.5)
    weights[2:5, 1] = 1.3  # frames f2-f4
    weights[7, 1] = 1.1
    weights[6, 2] = -0.2
    path = coefficients_csv(tmp_path / "c.csv", ["jawOpen", "smile", "blink"], weights)
    with caplog.at_level(logging.WARNING, logger="facefit"):
        curves = read_curves(path)
    text = outside_unit_range(curves)
    assert text == ("smile (4 frames: scan002–scan004, scan007; 1.3 max), "
                    "blink (1 frame: scan006; -0.2 min)")
    assert any(text in r.getMessage() and "Blender clamps" in r.getMessage()
               for r in caplog.records)
    inside = ExpressionCurves([0.0, 1.0], ["a"], [[0.0], [1.0]])
    assert outside_unit_range(inside) is None


# --------------------------------------------------------------------------- Live Link
def test_timecodes_invert_the_reader():
    times = np.array([0.0, 1 / 60, 0.5 + 0.25 / 60, 59.9999, 3725.5])
    codes = live_link_timecodes(times, 60)
    assert codes[:2] == ["00:00:00:00.000", "00:00:00:01.000"]
    assert codes[2] == "00:00:00:30.250" and codes[4] == "01:02:05:30.000"


@pytest.mark.parametrize("fps", [60.0, 29.97])
def test_export_livelink_round_trips(tmp_path, fps):
    rng = np.random.default_rng(2)
    names = ["jawOpen", "eyeBlinkLeft", "mouthSmileRight", "notAShape"]
    weights = np.round(rng.uniform(size=(25, 4)), 6)
    times = np.arange(25) / fps + 0.3 / fps  # sub-frame offsets survive
    curves = ExpressionCurves(times, names, weights)
    mapping = write_live_link(curves, tmp_path / "take.csv", fps=fps)
    assert mapping.unmapped == ["notAShape"]
    back = read_curves(tmp_path / "take.csv", fps=fps)
    assert back.fmt == "live_link" and back.names == list(LIVE_LINK_NAMES)
    np.testing.assert_allclose(back.times, times - times[0], atol=0.5e-3 / fps)
    for j, name in enumerate(("JawOpen", "EyeBlinkLeft", "MouthSmileRight")):
        np.testing.assert_allclose(back.weights[:, back.names.index(name)], weights[:, j],
                                   atol=1e-7)
    assert np.count_nonzero(back.weights) == np.count_nonzero(weights[:, :3])


def test_export_livelink_cli_round_trips_through_animate(tmp_path, model_file, ict_sphere):
    weights = np.round(np.random.default_rng(5).uniform(size=(6, 2)), 6)
    src = coefficients_csv(tmp_path / "coefficients.csv", ["jawOpen", "eyeBlink_L"], weights)
    out = tmp_path / "take.csv"
    result = runner.invoke(app, ["export-livelink", str(src), "-o", str(out), "--fps", "30"])
    assert result.exit_code == 0, result.output
    assert "2 of 2 columns" in result.stdout
    for path, name in ((src, "a.glb"), (out, "b.glb")):
        r = runner.invoke(app, ["animate", "-m", str(model_file), "-w", str(path), "-o",
                                str(tmp_path / name), "--fps", "30", "--no-pose"])
        assert r.exit_code == 0, r.output
    (ga, ba), (gb, bb) = load_gltf(tmp_path / "a.glb"), load_gltf(tmp_path / "b.glb")
    wa = accessor(ga, ba, ga.animations[0].samplers[0].output)
    wb = accessor(gb, bb, gb.animations[0].samplers[0].output)
    np.testing.assert_allclose(wa, wb, atol=1e-6)  # the same rig from either file
    ta = accessor(ga, ba, ga.animations[0].samplers[0].input)
    tb = accessor(gb, bb, gb.animations[0].samplers[0].input)
    np.testing.assert_allclose(ta, tb, atol=1e-6)
    # an existing file is not replaced without --overwrite
    again = runner.invoke(app, ["export-livelink", str(src), "-o", str(out)])
    assert again.exit_code == 1 and "--overwrite" in again.output


# ---------------------------------------------------------------- mesh sequence units
@pytest.mark.parametrize(("units", "factor"), [("mm", 1.0), ("m", 1e-3), (None, 1.0)])
def test_sequence_units(tmp_path, model_file, ict_sphere, units, factor):
    csv = coefficients_csv(tmp_path / "c.csv", ["jawOpen"], np.array([[0.0], [1.0]]))
    out = tmp_path / "seq"
    args = ["animate", "-m", str(model_file), "-w", str(csv), "-o", str(out), "--format",
            "ply-seq", *(["--units", units] if units else [])]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    sidecar = json.loads((out / "sequence.json").read_text())
    assert sidecar["units"] == (units or "mm")  # the documented default
    mesh = trimesh.load(out / sidecar["frames"][0], process=False)
    np.testing.assert_allclose(mesh.vertices, ict_sphere.instance() * factor,
                               rtol=1e-6, atol=1e-6 * factor)


def test_bad_units_fail_before_reading_anything(tmp_path):
    result = runner.invoke(app, ["animate", "-m", str(tmp_path / "missing.npz"), "-w",
                                 str(tmp_path / "missing.csv"), "-o", str(tmp_path / "s"),
                                 "--format", "obj-seq", "--units", "inch"])
    assert result.exit_code == 1
    assert "--units" in result.output and "inch" in result.output
    assert "missing" not in result.output  # no file was looked at
