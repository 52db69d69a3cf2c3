"""The bundled example scans (``facefit/examples``) and their generator."""

from __future__ import annotations

import importlib.util
import json
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facefit.geometry.landmarks import read_landmarks
from facefit.geometry.scan import load_scan

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = Path(str(files("facefit") / "examples"))
TRUTH = json.loads((EXAMPLES / "truth.json").read_text())


def _generator():
    spec = importlib.util.spec_from_file_location(
        "make_example_scans", REPO / "tools" / "make_example_scans.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_generator_reproduces_the_bundled_files(tmp_path):
    written = _generator().make_examples(tmp_path)
    names = sorted(p.name for p in written)
    bundled = sorted(p.name for p in EXAMPLES.iterdir() if p.name != "README.md")
    assert names == bundled
    for name in names:
        assert (tmp_path / name).read_bytes() == (EXAMPLES / name).read_bytes(), name


def test_example_folder_is_small():
    # the examples ship inside the wheel; the brief allows ~1.5 MB for the folder
    assert sum(p.stat().st_size for p in EXAMPLES.iterdir()) < 1.5e6


@pytest.mark.parametrize("entry", TRUTH["scans"], ids=lambda e: e["name"])
def test_examples_load_with_detected_units(entry):
    scan = load_scan(EXAMPLES / entry["file"])
    assert scan.units == entry["units"]
    assert scan.to_mm == entry["to_mm"]
    # one clean piece: the loader keeps every vertex and triangle
    assert scan.n_vertices == entry["vertices"]
    assert len(scan.faces) == entry["triangles"]
    # a front view of a head without the neck: ~145 mm wide, ~230 mm tall
    extent = np.ptp(scan.vertices, axis=0)
    assert 200 < extent.max() < 260, extent
    # the two cut holes, eyes, nostrils and mouth add borders beyond the outline
    assert scan.boundary_vertices.sum() > 300

    landmarks = read_landmarks(EXAMPLES / entry["landmarks"]) * entry["to_mm"]
    assert landmarks.shape == (68, 3)
    distance, _ = cKDTree(scan.vertices).query(landmarks)
    # inner landmarks sit on the scan (1 mm noise, 2 mm grid); the jaw-line ones lie on the
    # side of the head the front view does not see, so only the median is tight
    assert np.median(distance) < 2.5, np.median(distance)

    # truth pose maps the model frame into the scan frame: undone, the eye landmarks must
    # come back to where the default model has them (mean at (0, -0.3, 10.4) mm; the random
    # identity moves them by a few mm)
    rotation = np.asarray(entry["rotation"])
    assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-8)
    assert np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1))) <= 25.0
    model_frame = (landmarks - entry["translation_mm"]) @ rotation
    eyes = model_frame[36:48].mean(0)
    assert np.linalg.norm(eyes - [0.0, 0.0, 10.4]) < 10.0, eyes
