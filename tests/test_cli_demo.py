"""`facefit demo` through Typer's CliRunner, checked against the examples' truth.json."""

from __future__ import annotations

import json
import re
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from facefit.cli import app
from facefit.fitting.metrics import points_to_surface
from facefit.models import load_model

runner = CliRunner()
EXAMPLES = Path(str(files("facefit") / "examples"))
TRUTH = json.loads((EXAMPLES / "truth.json").read_text())


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("demo") / "demo-out"
    result = runner.invoke(app, ["demo", "-o", str(out), "--quick"])
    assert result.exit_code == 0, result.output
    assert "report.html" in result.stdout
    # the printed time is the command's wall time: the stages plus loading and writing
    seconds = float(re.search(r"time: ([\d.]+) s", result.stdout).group(1))
    stages = json.loads((out / "report.json").read_text())["timings_s"]
    assert seconds >= sum(stages.values()), (seconds, stages)
    return out


def test_demo_writes_loadable_models(demo_out):
    default = load_model("default")
    identity = load_model(demo_out / "identity.npz")
    personalized = load_model(demo_out / "personalized.npz")
    assert identity.n_vertices == default.n_vertices
    # the personalised model lives on the once-subdivided mesh (the default `subdivide=1`)
    assert personalized.n_vertices == default.subdivided(1).n_vertices
    assert personalized.n_expression == default.n_expression == 52
    assert (demo_out / "report.html").read_text().count("data:image/png;base64,") >= 6


@pytest.mark.parametrize("entry", TRUTH["scans"], ids=lambda e: e["name"])
def test_fits_lie_on_each_scan_in_its_own_units(demo_out, entry):
    to_mm = entry["to_mm"]
    scan = trimesh.load(EXAMPLES / entry["file"], process=False)
    for kind in ("generic", "personalized"):
        fit = trimesh.load(demo_out / "fits" / f"{entry['name']}.{kind}.ply", process=False)
        # a whole head with its neck stump is ~290 mm tall, so ~0.29 in a metres file
        extent_mm = np.ptp(fit.vertices, axis=0).max() * to_mm
        assert 250 < extent_mm < 330, (kind, extent_mm)
        distance = points_to_surface(np.asarray(scan.vertices) * to_mm,
                                     np.asarray(fit.vertices) * to_mm, np.asarray(fit.faces))
        # measured medians (--quick): 0.37-0.41 mm generic, 0.19-0.20 mm personalised; a
        # wrong frame or unit would be off by tens of mm or a factor of 1000
        assert np.median(distance) < (0.6 if kind == "generic" else 0.3), (kind, distance)


def test_report_shows_personalisation_helps_and_recovers_poses(demo_out):
    report = json.loads((demo_out / "report.json").read_text())
    assert [s["name"] for s in report["scans"]] == [e["name"] for e in TRUTH["scans"]]
    for scan, truth in zip(report["scans"], TRUTH["scans"], strict=True):
        assert scan["units"] == truth["units"]
        generic = scan["generic"]["fit_to_scan"]
        personalized = scan["personalized"]["fit_to_scan"]
        # the scans carry 1-2 mm bumps the generic model cannot represent; measured with
        # --quick: RMS 0.62-0.77 mm generic vs 0.55-0.62 personalised (both dominated by a
        # few vertices at the eye openings), medians 0.26-0.39 vs 0.12-0.17 mm
        assert personalized["rms"] < generic["rms"], scan["name"]
        assert personalized["median"] < 0.75 * generic["median"], scan["name"]
        pose = scan["pose_model_to_scan_mm"]
        angle = np.degrees(Rotation.from_matrix(
            np.asarray(pose["rotation"]) @ np.asarray(truth["rotation"]).T).magnitude())
        shift = np.linalg.norm(np.asarray(pose["translation"]) - truth["translation_mm"])
        # measured 0.5-0.9° and 0.9-1.9 mm: the fitted identity absorbs a few % of global
        # scale (the pose's scale comes out ~1.04), which moves the best rigid fit slightly
        assert angle < 2.0, (scan["name"], angle)
        assert shift < 5.0, (scan["name"], shift)


def test_rerun_into_earlier_output_replaces_it(demo_out):
    before = (demo_out / "report.json").stat().st_mtime_ns
    result = runner.invoke(app, ["demo", "-o", str(demo_out), "--quick"])
    assert result.exit_code == 0, result.output
    assert (demo_out / "report.json").stat().st_mtime_ns != before
    assert sorted(p.name for p in (demo_out / "fits").iterdir()) == sorted(
        f"{e['name']}.{kind}.ply" for e in TRUTH["scans"] for kind in ("generic", "personalized"))


def test_unrelated_non_empty_folder_is_refused_and_untouched(tmp_path):
    (tmp_path / "thesis.txt").write_text("do not delete")
    result = runner.invoke(app, ["demo", "-o", str(tmp_path), "--quick"])
    assert result.exit_code == 1
    assert "not empty" in result.output
    assert [p.name for p in tmp_path.iterdir()] == ["thesis.txt"]
    assert (tmp_path / "thesis.txt").read_text() == "do not delete"


def test_demo_report_names_the_neutral_and_every_weight(demo_out):
    report = json.loads((demo_out / "report.json").read_text())
    scans = {s["name"]: s for s in report["scans"]}
    # "neutral.ply" is designated by its name: all 52 weights held at exactly 0
    assert scans["neutral"]["designated_neutral"]
    assert len(scans["neutral"]["expression"]) == 52
    assert set(scans["neutral"]["expression"].values()) == {0.0}
    assert not scans["smile"]["designated_neutral"]
    assert scans["smile"]["expression"]["mouthSmileLeft"] > 0.3
    assert report["warnings"] == [] and all(s["warnings"] == [] for s in scans.values())
    for scan in scans.values():   # landmarks were given: their residuals are reported
        assert scan["landmarks"]["median"] < 3.0
        assert 0.6 < scan["coverage"] <= 1.0


def test_personalize_refuses_a_neutral_that_is_not_a_scan(tmp_path):
    result = runner.invoke(app, ["personalize", str(EXAMPLES / "neutral.ply"), "-o",
                                 str(tmp_path / "out"), "--neutral", "elsewhere.ply"])
    assert result.exit_code == 1
    assert "elsewhere.ply" in result.output and "not one of the given scans" in result.output
    assert not (tmp_path / "out").exists()
