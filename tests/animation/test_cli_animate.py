"""``facefit animate``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _animation_helpers import accessor, coefficients_csv, live_link_csv, load_gltf
from typer.testing import CliRunner

from facefit.cli import app


@pytest.fixture
def model_file(tmp_path, ict_sphere):
    path = tmp_path / "person.npz"
    ict_sphere.save(path)
    return path


def _run(*args):
    return CliRunner().invoke(app, ["animate", *map(str, args)])


def test_animate_live_link_to_glb(tmp_path, model_file):
    weights = np.round(np.random.default_rng(8).uniform(size=(6, 52)), 6)
    csv = live_link_csv(tmp_path / "take.csv", weights, fps=60)
    result = _run("--model", model_file, "--weights", csv, "-o", tmp_path / "out.glb",
                  "--fps", 60)
    assert result.exit_code == 0, result.output
    assert "53 morph targets, 6 keyframes" in result.stdout
    assert "unmapped columns (ignored): TongueOut" in result.stdout
    gltf, blob = load_gltf(tmp_path / "out.glb")
    t = accessor(gltf, blob, gltf.animations[0].samplers[0].input)[:, 0]
    np.testing.assert_allclose(t, np.arange(6) / 60, rtol=0, atol=1e-6)


def test_animate_gltf_with_bin(tmp_path, model_file, ict_sphere):
    csv = coefficients_csv(tmp_path / "coefficients.csv", ["jawOpen", "eyeBlink_L"],
                           np.array([[0.0, 0.0], [1.0, 0.5]]))
    result = _run("-m", model_file, "-w", csv, "-o", tmp_path / "a.gltf")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "a.bin").is_file()
    assert "2 of 2 columns mapped onto 2 of 53 expressions" in result.stdout


@pytest.mark.parametrize("fmt", ["obj-seq", "ply-seq"])
def test_animate_mesh_sequence(tmp_path, model_file, fmt):
    csv = coefficients_csv(tmp_path / "c.csv", ["jawOpen"], np.array([[0.0], [0.5], [1.0]]))
    result = _run("-m", model_file, "-w", csv, "-o", tmp_path / "seq", "--format", fmt,
                  "--fps", 25)
    assert result.exit_code == 0, result.output
    sidecar = json.loads((tmp_path / "seq" / "sequence.json").read_text())
    assert sidecar["fps"] == 25.0 and len(sidecar["frames"]) == 3
    assert sidecar["mesh_format"] == fmt[:3]


@pytest.mark.parametrize(("csv_text", "extra", "message"), [
    ("frame,scale\na,1\n", [], "missing column"),
    (None, ["--format", "gltf"], "needs an output ending in .glb or .gltf"),
    (None, [], "cannot tell the format"),
])
def test_animate_errors_are_one_line_and_write_nothing(tmp_path, model_file, csv_text, extra,
                                                       message):
    csv = tmp_path / "c.csv"
    if csv_text is None:
        coefficients_csv(csv, ["jawOpen"], np.zeros((2, 1)))
        out = tmp_path / "out"
    else:
        csv.write_text(csv_text)
        out = tmp_path / "out.glb"
    result = _run("-m", model_file, "-w", csv, "-o", out, *extra)
    assert result.exit_code == 1
    assert message in result.stderr
    assert result.stderr.strip().count("\n") == 0
    assert "Traceback" not in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.csv", "person.npz"]
