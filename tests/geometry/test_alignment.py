"""Landmark alignment and automatic alignment."""

from __future__ import annotations

import json

import numpy as np
import pytest
from _geometry_helpers import bumpy_half_head
from _synthetic import clutter
from scipy.spatial.transform import Rotation

from facefit.geometry.alignment import align_automatically, align_from_landmarks
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.landmarks import landmark_rows, read_landmarks
from facefit.geometry.scan import Scan, load_scan
from facefit.geometry.transforms import Similarity


@pytest.mark.parametrize("n_rows", [68, 51])
def test_align_from_landmarks_exact_on_synthetic(n_rows):
    rng = np.random.default_rng(0)
    model = rng.normal(0, 50, (500, 3))
    ids = rng.choice(500, 68, replace=False)
    ids[[0, 30, 60]] = -1  # undefined on this model
    truth = Similarity(1.3, Rotation.random(random_state=1).as_matrix(), [10.0, -40.0, 250.0])
    # Scan landmarks: model landmarks moved into a scan frame (scan = truth⁻¹ · model).
    scan_lm = truth.inverse().apply(model[np.where(ids >= 0, ids, 0)])
    scan_lm = scan_lm[landmark_rows(n_rows)]
    est = align_from_landmarks(scan_lm, model, ids)
    np.testing.assert_allclose(est.matrix, truth.matrix, atol=1e-8)


def test_align_from_landmarks_ignores_a_mislabelled_point():
    rng = np.random.default_rng(2)
    model = rng.normal(0, 50, (300, 3))
    ids = np.arange(68)
    truth = Similarity(0.9, Rotation.random(random_state=3).as_matrix(), [5.0, 5.0, 5.0])
    scan_lm = truth.inverse().apply(model[ids])
    scan_lm[30] += 80.0  # nose tip clicked far off
    est = align_from_landmarks(scan_lm, model, ids, weights=np.ones(68))
    np.testing.assert_allclose(est.apply(scan_lm[:30]), model[:30], atol=1e-6)


@pytest.mark.parametrize(("cluttered", "seed", "first_rotation"), [(False, 5, 10),
                                                                    (True, 8, 20)])
def test_align_automatically_any_orientation(cluttered, seed, first_rotation):
    # Cluttered: a floor under the head and a box beside it (separate pieces, as a
    # scanner's table and props), so the scene's front-most points are not the face's and
    # the search has to look for it piece by piece (searched as one piece, the second pose
    # landed the head on the floor: 158 mm).
    v, f = bumpy_half_head(4)
    rng = np.random.default_rng(seed)
    for k in range(3):
        pose = Similarity(1.0, Rotation.random(random_state=first_rotation + k).as_matrix(),
                          rng.uniform(-300, 300, 3))
        head = pose.apply(v)
        if cluttered:
            junk_v, junk_f = clutter(head, rng)
            scan = Scan.from_arrays(np.r_[head, junk_v], np.r_[f, junk_f + len(head)])
        else:
            scan = Scan.from_arrays(head, f)
        res = align_automatically(scan, v, f)
        err = np.linalg.norm(res.transform.apply(head) - v, axis=1)
        # Same surface, unknown pose: recovered to well under a millimetre.
        assert np.median(err) < 0.3, (k, np.median(err))
        assert res.hypotheses_tried > 100


def _truth_scan_to_model(scan: Scan, meta: dict) -> Similarity:
    """The bench truth maps ICT mm into the scan file's units: p = scale (R x + t)."""
    to_file = Similarity(meta["scale"], np.array(meta["rotation"]),
                         meta["scale"] * np.array(meta["translation_mm"]))
    return Similarity(scan.to_mm, np.eye(3), np.zeros(3)).compose(to_file).inverse()


@pytest.fixture(scope="module")
def ict(shared_data):
    z = np.load(shared_data / "ict_facekit" / "ict_light.npz")
    mean = z["vertices"].astype(np.float64) * 10.0  # cm -> mm
    weights = np.zeros(len(mean))
    weights[z["region_face_vertices"]] = 1.0
    basis = np.transpose(z["identity_basis"][:20], (1, 2, 0)).astype(np.float64) * 10.0
    return dict(mean=mean, faces=z["faces"].astype(np.int64), weights=weights,
                landmarks=z["landmarks_multipie68"].astype(np.int64),
                basis=np.ascontiguousarray(basis))


def bench_scans(shared_data):
    return sorted(p for p in (shared_data / "bench").glob("*/*.ply") if ".gt" not in p.name)


def _bench_error(transform: Similarity, lm: np.ndarray, truth: Similarity) -> float:
    return float(np.median(np.linalg.norm(transform.apply(lm) - truth.apply(lm), axis=1)))


def test_bench_landmark_alignment(shared_data, ict):
    plain, shaped = {}, {}
    for path in bench_scans(shared_data):
        meta = json.loads(path.with_suffix(".json").read_text())
        to_mm = 1000.0 if meta["units"] == "m" else 1.0
        lm = read_landmarks(path.with_name(path.stem + ".lmk68.txt")) * to_mm
        scan = Scan(vertices=np.zeros((1, 3)), faces=np.zeros((0, 3), np.int64),
                    normals=np.zeros((1, 3)), to_mm=to_mm)
        truth = _truth_scan_to_model(scan, meta)
        name = path.parent.name + "/" + path.stem
        plain[name] = _bench_error(align_from_landmarks(lm, ict["mean"], ict["landmarks"]), lm,
                                   truth)
        shaped[name] = _bench_error(
            align_from_landmarks(lm, ict["mean"], ict["landmarks"], model_basis=ict["basis"]),
            lm, truth)
    # The mean face's landmarks differ from each person's by 2-5 mm (identity, and expression
    # on brows and mouth) and the files carry ~1 mm noise: a similarity onto the mean lands
    # within ~4 mm of the truth; fitting identity modes too removes part of that.
    assert max(plain.values()) <= 4.0, plain
    assert np.mean(list(plain.values())) <= 2.5, plain
    assert max(shaped.values()) <= 3.5, shaped
    assert np.mean(list(shaped.values())) < np.mean(list(plain.values())), (plain, shaped)


def test_bench_automatic_alignment(shared_data, ict):
    """Every bench scan, landmarks withheld: within 3 mm median landmark error of the truth."""
    errors, seeded = {}, {}
    for path in bench_scans(shared_data):
        meta = json.loads(path.with_suffix(".json").read_text())
        scan = load_scan(path)
        truth = _truth_scan_to_model(scan, meta)
        lm = read_landmarks(path.with_name(path.stem + ".lmk68.txt")) * scan.to_mm
        index = ClosestPoints.from_scan(scan)
        res = align_automatically(scan, ict["mean"], ict["faces"], model_weights=ict["weights"],
                                  model_basis=ict["basis"], index=index)
        name = path.parent.name + "/" + path.stem
        errors[name] = _bench_error(res.transform, lm, truth)
        if path.stem == "neutral":  # landmark-seeded path, once per person (time)
            res = align_automatically(
                scan, ict["mean"], ict["faces"], model_weights=ict["weights"],
                model_basis=ict["basis"], index=index, model_landmark_ids=ict["landmarks"],
                scan_landmarks=lm)
            assert res.hypotheses_tried == 1
            seeded[name] = _bench_error(res.transform, lm, truth)
    assert max(errors.values()) <= 3.0, errors
    assert max(seeded.values()) <= 3.0, seeded
