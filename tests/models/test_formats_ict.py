"""ICT-FaceKit loaders against the real cut-down kit folder and ict_light.npz."""

from __future__ import annotations

import itertools
import json
import logging
import shutil

import numpy as np
import pytest

import facefit
from facefit.errors import FileFormatError, InvalidInputError
from facefit.models.formats import ict

SUBSET = ["jawOpen", "mouthSmile_L", "eyeBlink_L"]


@pytest.fixture(scope="module")
def ict_dir(shared_data):
    return shared_data / "ict_facekit"


@pytest.fixture(scope="module")
def reference(ict_dir):
    with np.load(ict_dir / "ict_light.npz") as z:
        keep = ("vertices", "faces", "identity_basis", "expression_basis", "expression_names",
                "landmarks_multipie68", "regions_json")
        return {k: z[k] for k in keep}


@pytest.fixture(scope="module")
def raw_model(ict_dir):
    return ict.load_ict(ict_dir / "raw", expression_names=SUBSET)


def reference_instance(reference, w_id, w_ex: dict) -> np.ndarray:
    names = list(reference["expression_names"])
    ex = np.zeros(len(names))
    for name, weight in w_ex.items():
        ex[names.index(name)] = weight
    cm = (reference["vertices"].astype(np.float64)
          + np.tensordot(w_id, reference["identity_basis"][: len(w_id)].astype(np.float64), 1)
          + np.tensordot(ex, reference["expression_basis"].astype(np.float64), 1))
    return cm * 10.0


def test_raw_folder_matches_reference_instance(raw_model, reference):
    assert raw_model.n_vertices == 26719 and raw_model.n_identity == 2
    assert raw_model.expression_names == SUBSET
    rng = np.random.default_rng(0)
    w_id = rng.normal(size=2)
    w_ex = dict(zip(SUBSET, rng.uniform(size=3), strict=True))
    got = raw_model.instance(w_id, w_ex)
    # The npz is float32 (README: 1.8e-6 cm = 1.8e-5 mm error); 1e-3 mm is the bar.
    np.testing.assert_allclose(got, reference_instance(reference, w_id, w_ex), atol=1e-3, rtol=0)
    assert np.abs(got - raw_model.mean).max() > 1.0  # the coefficients really moved it


def test_raw_folder_topology_units_landmarks(raw_model, reference):
    np.testing.assert_array_equal(raw_model.faces, reference["faces"])  # (a,b,c),(a,c,d) order
    np.testing.assert_array_equal(raw_model.landmarks["ibug68"], reference["landmarks_multipie68"])
    lm = raw_model.mean[raw_model.landmarks["ibug68"]]
    # README: outer eye corners (Multi-PIE 36, 45) are 8.92 cm apart -> 89.2 mm
    assert np.linalg.norm(lm[36] - lm[45]) == pytest.approx(89.2, abs=0.1)
    assert raw_model.identity_prior.sigma.tolist() == [1.0, 1.0]
    assert raw_model.expression_prior.upper.tolist() == [1.0, 1.0, 1.0]


def test_default_reads_available_expressions_and_warns(ict_dir, caplog):
    with caplog.at_level(logging.WARNING, logger="facefit.models.formats.ict"):
        model = facefit.load_model(ict_dir / "raw")
    assert model.expression_names == ["eyeBlink_L", "jawOpen", "mouthSmile_L"]  # json order
    message = caplog.records[-1].getMessage()
    assert "50 of 53" in message and "browDown_L" in message and "jawOpen" not in message


def test_missing_requested_expression_and_bad_option(ict_dir):
    with pytest.raises(InvalidInputError, match=r"not found .*\['mouthPucker'\]"):
        ict.load_ict(ict_dir / "raw", expression_names=["jawOpen", "mouthPucker"])
    with pytest.raises(InvalidInputError, match=r"unknown option\(s\) \['expressions'\]"):
        facefit.load_model(ict_dir / "raw", expressions="x")


def test_hard_coded_regions_match_regions_json(reference):
    table = json.loads(str(reference["regions_json"]))
    documented = {**table["geometries"], **table["face_areas"], **table["eyeball_parts"]}
    for name, (start, stop) in ict.ICT_VERTEX_RANGES.items():
        assert (documented[name]["vertex_start"], documented[name]["vertex_stop"]) == (start, stop)
    geometries = sorted(table["geometries"].values(), key=lambda g: g["vertex_start"])
    # the geometries tile all vertices, so no vertex lacks a region
    assert geometries[0]["vertex_start"] == 0 and geometries[-1]["vertex_stop"] == 26719
    assert all(a["vertex_stop"] == b["vertex_start"] for a, b in itertools.pairwise(geometries))
    assert set(table["geometries"]) <= set(ict.ICT_VERTEX_RANGES)


def test_standard_regions(raw_model):
    regions = raw_model.regions
    for name in ("face", "eye_cavities", "mouth_interior", "eyeballs", "teeth", "eyelashes"):
        assert regions[name].size > 0, name
    assert regions["face"].tolist() == list(range(9409))
    eyeballs = raw_model.mean[regions["eyeballs"]]
    # README: eyeball centres 6.39 cm apart, the left one at x = +3.195 cm
    left = raw_model.mean[regions["eyeball_left"]].mean(0)
    assert left[0] == pytest.approx(31.95, abs=0.5) and eyeballs[:, 0].min() < -25


def test_derived_lips_region(raw_model):
    lips, lm = raw_model.regions["lips"], raw_model.landmarks["ibug68"]
    assert np.isin(lips, raw_model.regions["face"]).all()
    assert np.isin(lm[48:68], lips).all()  # outer and inner lip landmarks
    assert not np.isin(lm[[8, 30, 36, 45]], lips).any()  # chin, nose tip, eye corners
    width = np.ptp(raw_model.mean[lips, 0])
    # the lip region spans the mouth corners (5.07 cm apart, README), not much more
    assert 50.0 <= width <= 55.0


def test_points_in_polygon():
    square = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    points = np.array([[1.0, 1.0], [3.0, 1.0], [1.0, -0.5], [1.9, 1.9]])
    np.testing.assert_array_equal(ict.points_in_polygon(points, square),
                                  [True, False, False, True])


def test_npz_loader_matches_reference(ict_dir, reference):
    model = facefit.load_model(ict_dir / "ict_light.npz")  # sniffed by its array names
    assert (model.n_identity, model.n_expression) == (100, 53)
    rng = np.random.default_rng(1)
    w_id = rng.normal(size=100)
    w_ex = dict(zip(SUBSET, rng.uniform(size=3), strict=True))
    # same float32 numbers on both sides: only float64 rounding of 100-term sums differs
    np.testing.assert_allclose(model.instance(w_id, w_ex),
                               reference_instance(reference, w_id, w_ex), atol=1e-9, rtol=0)
    np.testing.assert_array_equal(model.landmarks["ibug68"], reference["landmarks_multipie68"])
    assert sorted(model.regions) == sorted([*ict.STANDARD_REGIONS, "lips"])


def test_npz_and_folder_agree(ict_dir, raw_model):
    model = ict.load_ict_npz(ict_dir / "ict_light.npz")
    w = {"jawOpen": 0.8, "eyeBlink_L": 0.5}
    theta = np.r_[0.7, -1.2, np.zeros(98)]
    np.testing.assert_allclose(model.instance(theta, w), raw_model.instance(theta[:2], w),
                               atol=1e-3, rtol=0)


def test_folder_errors(ict_dir, tmp_path):
    folder = tmp_path / "kit"
    folder.mkdir()
    with pytest.raises(FileFormatError, match=r"vertex_indices.json: no such file"):
        ict.load_ict(folder)
    (folder / "vertex_indices.json").write_text("{nope")
    with pytest.raises(FileFormatError, match=r"expected the kit's JSON config"):
        ict.load_ict(folder)
    shutil.copy(ict_dir / "raw" / "vertex_indices.json", folder)
    with pytest.raises(FileFormatError, match=r"generic_neutral_mesh.obj: no such file"):
        ict.load_ict(folder)
    shutil.copy(ict_dir / "raw" / "generic_neutral_mesh.obj", folder)
    (folder / "identity000.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(FileFormatError, match=r"identity000.obj: expected 26719 vertices like the "
                                              r"neutral mesh, found 3"):
        ict.load_ict(folder, expression_names=[])


def test_npz_errors(tmp_path):
    np.savez(tmp_path / "partial.npz", vertices=np.zeros((3, 3)), faces=np.zeros((1, 3), int),
             identity_basis=np.zeros((2, 4, 3)), identity_names=np.array(["a", "b"]),
             expression_basis=np.zeros((0, 3, 3)), expression_names=np.array([], str))
    with pytest.raises(FileFormatError, match=r"expected identity_basis of shape \(k, 3, 3\), "
                                              r"found \(2, 4, 3\)"):
        ict.load_ict_npz(tmp_path / "partial.npz")
    np.savez(tmp_path / "other.npz", vertices=np.zeros((3, 3)))
    with pytest.raises(FileFormatError, match=r"expected the ict_light.npz arrays"):
        ict.load_ict_npz(tmp_path / "other.npz")
