"""Landmark reading, landmark alignment, robust ICP and automatic alignment."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from facefit.errors import FileFormatError, FittingError, InvalidInputError
from facefit.geometry.alignment import (
    align_automatically,
    align_from_landmarks,
    icp_similarity,
    landmark_rows,
    read_landmarks,
)
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.scan import Scan, load_scan, vertex_normals
from facefit.geometry.transforms import Similarity


def bumpy_half_head(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An asymmetric, head-sized open surface (front of a bumpy ellipsoid), in mm."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    v = sphere.vertices * [75.0, 100.0, 90.0]
    d = sphere.vertices
    rng = np.random.default_rng(seed)
    bumps = np.zeros(len(v))
    for _ in range(6):  # a few smooth lobes: a "nose", "brows", "cheeks"
        c = rng.normal(size=3)
        c[2] = abs(c[2]) + 0.5
        c /= np.linalg.norm(c)
        bumps += rng.uniform(15, 30) * np.exp(-np.sum((d - c) ** 2, 1) / 0.08)
    v = v + d * bumps[:, None]
    keep = sphere.triangles_center[:, 2] > -0.2
    used = np.unique(sphere.faces[keep])
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    return v[used], remap[sphere.faces[keep]]


def test_read_landmarks_formats(tmp_path):
    pts = np.random.default_rng(0).normal(scale=40.0, size=(68, 3))  # spread like a face
    txt = tmp_path / "a.txt"
    np.savetxt(txt, pts)
    np.testing.assert_allclose(read_landmarks(txt), pts, atol=1e-12)
    npy = tmp_path / "a.npy"
    np.save(npy, pts[17:])
    np.testing.assert_allclose(read_landmarks(npy), pts[17:])
    pp = tmp_path / "a.pp"
    rows = "\n".join(
        f'<point x="{x}" y="{y}" z="{z}" active="{0 if i == 3 else 1}" name="{i}"/>'
        for i, (x, y, z) in enumerate(pts[:51])
    )
    pp.write_text(f"<!DOCTYPE PickedPoints>\n<PickedPoints>\n{rows}\n</PickedPoints>\n")
    got = read_landmarks(pp)
    assert got.shape == (51, 3)
    assert np.isnan(got[3]).all()  # inactive point keeps its row
    np.testing.assert_allclose(np.delete(got, 3, 0), np.delete(pts[:51], 3, 0))


def test_read_landmarks_errors(tmp_path):
    with pytest.raises(FileFormatError, match="not found"):
        read_landmarks(tmp_path / "none.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2\n3 4\n")
    with pytest.raises(FileFormatError, match=r"bad\.txt"):
        read_landmarks(bad)
    words = tmp_path / "w.txt"
    words.write_text("a b c\n")
    with pytest.raises(FileFormatError):
        read_landmarks(words)
    xml = tmp_path / "x.pp"
    xml.write_text("<PickedPoints><point x='1'/></PickedPoints>")
    with pytest.raises(FileFormatError, match="x/y/z"):
        read_landmarks(xml)
    other = tmp_path / "l.json"
    other.write_text("[]")
    with pytest.raises(FileFormatError, match="unsupported"):
        read_landmarks(other)


def test_landmark_rows():
    np.testing.assert_array_equal(landmark_rows(68), np.arange(68))
    np.testing.assert_array_equal(landmark_rows(51), np.arange(17, 68))
    with pytest.raises(InvalidInputError):
        landmark_rows(5)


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


def test_icp_similarity_recovers_pose_and_scale():
    v, f = bumpy_half_head()
    target = ClosestPoints(v, f)
    truth = Similarity(1.1, Rotation.from_euler("xyz", [20, -30, 10], degrees=True).as_matrix(),
                       [30.0, -20.0, 400.0])
    # Source: the same surface in another frame; the target sees it through `truth`.
    source = truth.inverse().apply(v)
    normals = truth.inverse().apply_vectors(vertex_normals(v, f))
    init = Similarity(1.0, Rotation.from_rotvec([0.1, -0.15, 0.1]).as_matrix() @ truth.rotation,
                      truth.translation + np.array([8.0, -6.0, 5.0]))
    # Exact data: the only error left is convergence. Point-to-plane converges in a few
    # iterations to ~1e-3 mm; point-to-point creeps along the surface (linear convergence).
    near = Similarity(1.05, Rotation.from_rotvec([0.03, -0.03, 0.0]).as_matrix() @ truth.rotation,
                      truth.translation + np.array([2.0, -2.0, 1.0]))
    for p2p, start, iterations, tol in ((True, init, 30, 0.01), (False, near, 400, 0.5)):
        res = icp_similarity(source[::3], target, start, source_normals=normals[::3],
                             point_to_plane=p2p, iterations=iterations, trim=0.9)
        err = np.linalg.norm(res.transform.apply(source) - v, axis=1)
        assert np.median(err) < tol, (p2p, np.median(err))
        assert res.transform.scale == pytest.approx(1.1, rel=tol / 100)
        assert res.rms < tol
        assert 0.5 < res.inlier_fraction <= 0.9


def test_icp_rejects_borders_and_bad_normals():
    v, f = bumpy_half_head()
    target = ClosestPoints(v, f)
    # Source points beyond the target's border all land on it: they are rejected.
    extra = np.c_[np.zeros(50), np.zeros(50), -np.linspace(100, 150, 50)]
    source = np.vstack([v[::4], extra])
    res = icp_similarity(source, target, Similarity.identity(), trim=1.0, iterations=3)
    # Surface points that are themselves border vertices are rejected too.
    interior = (~target.boundary_vertices[::4]).sum()
    assert res.inlier_fraction == pytest.approx(interior / len(source), abs=1e-9)
    assert res.rms < 1e-6
    # Flipped source normals disagree with every match: nothing usable is left.
    flipped = -vertex_normals(v, f)[::4]
    with pytest.raises(FittingError):
        icp_similarity(v[::4], target, Similarity.identity(), source_normals=flipped)
    with pytest.raises(InvalidInputError):
        icp_similarity(source, target, Similarity.identity(), trim=0.0)


def test_align_automatically_any_orientation():
    v, f = bumpy_half_head(4)
    rng = np.random.default_rng(5)
    for k in range(3):
        pose = Similarity(1.0, Rotation.random(random_state=10 + k).as_matrix(),
                          rng.uniform(-300, 300, 3))
        scan = Scan.from_arrays(pose.apply(v), f)
        res = align_automatically(scan, v, f)
        err = np.linalg.norm(res.transform.apply(scan.vertices) - v, axis=1)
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
