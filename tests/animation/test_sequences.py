"""Mesh sequences: one OBJ/PLY per frame plus sequence.json."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from facefit.animation.sequences import write_mesh_sequence
from facefit.errors import InvalidInputError


@pytest.mark.parametrize(("fmt", "atol"), [
    ("obj", 1e-6),   # %.6f text, coordinates in mm: rounding <= 5e-7 mm
    ("ply", 2e-5),   # float32 of ~100 mm values: spacing 7.6e-6 mm
])
def test_sequence_round_trip(tmp_path, ict_sphere, fmt, atol):
    rng = np.random.default_rng(5)
    weights = rng.uniform(size=(4, ict_sphere.n_expression))
    result = write_mesh_sequence(ict_sphere, weights, tmp_path / "seq", format=fmt, fps=24)
    names = sorted(p.name for p in (tmp_path / "seq").iterdir())
    assert names[0] == ".facefit-manifest.json"  # the files facefit wrote (see _atomic)
    names = names[1:]
    assert names == [f"frame_{k:05d}.{fmt}" for k in range(4)] + ["sequence.json"]
    sidecar = json.loads((tmp_path / "seq" / "sequence.json").read_text())
    assert sidecar["fps"] == 24.0 and sidecar["units"] == "mm"
    assert sidecar["frames"] == names[:4]
    np.testing.assert_allclose(sidecar["times"], np.arange(4) / 24, rtol=0, atol=1e-15)
    for path, w in zip(result.files, weights, strict=True):
        mesh = trimesh.load(path, process=False)
        np.testing.assert_allclose(mesh.vertices, ict_sphere.instance(None, w), rtol=0,
                                   atol=atol)
        np.testing.assert_array_equal(mesh.faces, ict_sphere.faces)


def test_metres(tmp_path, ict_sphere):
    weights = np.zeros((1, ict_sphere.n_expression))
    result = write_mesh_sequence(ict_sphere, weights, tmp_path / "m", format="ply", units="m")
    mesh = trimesh.load(result.files[0], process=False)
    np.testing.assert_allclose(mesh.vertices, ict_sphere.instance() / 1000, rtol=0, atol=1e-7)


def test_failure_leaves_no_folder(tmp_path, ict_sphere, monkeypatch):
    calls = []
    original = type(ict_sphere).instance

    def flaky(self, identity=None, expression=None):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("disk full")
        return original(self, identity, expression)

    monkeypatch.setattr(type(ict_sphere), "instance", flaky)
    with pytest.raises(RuntimeError):
        write_mesh_sequence(ict_sphere, np.zeros((5, ict_sphere.n_expression)),
                            tmp_path / "seq")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"format": "stl"}, "format"),
    ({"units": "cm"}, "units"),
    ({"fps": -1}, "fps"),
    ({"times": [0.0, 0.0]}, "increase"),
])
def test_bad_arguments(tmp_path, ict_sphere, kwargs, message):
    with pytest.raises(InvalidInputError, match=message):
        write_mesh_sequence(ict_sphere, np.zeros((2, ict_sphere.n_expression)),
                            tmp_path / "s", **kwargs)
    assert not (tmp_path / "s").exists()
