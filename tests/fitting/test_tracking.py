"""Tracking: expression and pose per frame with a fixed identity.

Synthetic frames are made from the small face model of ``tests/_synthetic.py`` with known
expression weights and poses (meshes on a subdivided copy of the model mesh, so no vertex is
shared with the model, and point clouds of the same vertices); one real-data test tracks a
held-out bench scan with a personalised and an identity-only model.
"""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import trimesh
from _fitting_helpers import rotation_angle_deg
from _synthetic import face_model, person_detail, subdivide

from facefit.errors import FacefitError, InvalidInputError
from facefit.fitting.metrics import points_to_surface
from facefit.fitting.personalize import personalize
from facefit.fitting.tracking import (
    TrackingResult,
    expand_frames,
    track,
)
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity
from facefit.models import hosvd_model
from facefit.output.tracking import POSE_COLUMNS, write_coefficients_csv, write_tracking

UNITS = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


@pytest.fixture(scope="module")
def model():
    return face_model(subdivisions=4)


def make_frame(model, psi, pose: Similarity, *, cloud: bool = False, units: str = "mm",
               noise_mm: float = 0.0, seed: int = 0) -> Scan:
    """The model at expression ``psi`` under ``pose``, on a once-subdivided mesh."""
    vertices, faces = subdivide(pose.apply(model.instance(None, psi)), model.faces, 1)
    if noise_mm:
        vertices = vertices + np.random.default_rng(seed).normal(scale=noise_mm,
                                                                 size=vertices.shape)
    scale = 1.0 / UNITS[units]
    return Scan.from_arrays(vertices * scale, None if cloud else faces, units=units)


def frame_landmarks(model, psi, pose: Similarity, units: str = "mm") -> np.ndarray:
    """Exact ibug68 landmark positions of a synthetic frame, in its units."""
    return pose.apply(model.instance(None, psi)[model.landmarks["ibug68"]]) / UNITS[units]


def drift_sequence(n: int = 6):
    """Smooth sequence: 0.57° and 1 mm of motion and +0.03 weight per frame."""
    truth = np.array([[0.1 + 0.03 * k, 0.2 + 0.03 * k, 0.3 + 0.03 * k, 0.02 * k]
                      for k in range(n)])
    poses = [Similarity.from_rotvec(1.0, [0.05 + 0.01 * k, 0.3, -0.1], [10.0 + k, -5.0, 40.0])
             for k in range(n)]
    return truth, poses


@pytest.fixture(scope="module")
def mixed_sequence(model):
    """Meshes and clouds alternating, frame 2 in metres, frame 0 with landmarks."""
    truth, poses = drift_sequence()
    units = ["mm", "mm", "m", "mm", "mm", "mm"]
    frames = [make_frame(model, psi, pose, cloud=k % 2 == 1, units=units[k])
              for k, (psi, pose) in enumerate(zip(truth, poses, strict=True))]
    landmarks = [frame_landmarks(model, truth[0], poses[0])] + [None] * (len(frames) - 1)
    return truth, poses, frames, track(model, frames, landmarks=landmarks)


def test_sequence_recovers_expression_and_pose(mixed_sequence):
    truth, poses, _, result = mixed_sequence
    assert isinstance(result, TrackingResult)
    assert result.expressions.shape == truth.shape
    errors = np.abs(result.expressions - truth).max(axis=1)
    # Frame 0 starts from exact landmarks with 25 iterations: measured 0.006.
    assert errors[0] < 0.02
    # Warm-started frames lag behind the drift (measured 0.03 growing to 0.09 by frame 5
    # with the joint point-to-plane steps, see the drift test below); 0.12 bounds that
    # lag so a warm start that loses the face (errors ~0.5) still fails.
    assert errors.max() < 0.12
    for fit, pose in zip(result.frames, poses, strict=True):
        assert np.abs(fit.pose.translation - pose.translation).max() < 1.0  # measured ≤ 0.7
        assert rotation_angle_deg(fit.pose, pose) < 3.5  # measured ≤ 2.3° (the same lag)
        assert fit.pose.scale == pytest.approx(1.0, abs=0.01)


def test_warm_start_is_used_on_a_smooth_sequence(mixed_sequence):
    _, _, _, result = mixed_sequence
    assert [f.metrics["reinitialised"] for f in result.frames] == [True] + [False] * 5
    for fit in result.frames:
        assert fit.metrics["seconds"] > 0
        assert fit.metrics["fit_to_scan"]["count"] > 0


def test_fitted_mesh_in_the_frame_units(model, mixed_sequence):
    truth, poses, _, result = mixed_sequence
    fit = result.frames[2]  # the metres frame
    assert fit.scan.units == "m"
    expected = poses[2].apply(model.instance(None, truth[2])) / 1000.0
    # measured ≤ 1.6 mm (1.6e-3 m) off, the warm-start lag; a unit mix-up would be ×1000
    assert np.abs(fit.vertices_in_scan_units() - expected).max() < 3e-3
    assert np.abs(fit.vertices_in_scan_units()).max() < 1.0


def test_warm_start_keeps_up_with_a_slow_drift(model):
    truth, poses = drift_sequence()
    frames = [make_frame(model, psi, pose) for psi, pose in zip(truth, poses, strict=True)]
    result = track(model, frames, landmarks=[frame_landmarks(model, truth[0], poses[0])]
                   + [None] * (len(frames) - 1))
    # noise-free frames: a converged fit is exact (frame 0 reaches 0.006)
    assert np.abs(result.expressions - truth).max() < 0.02


def test_bounds_are_respected(model):
    pose = Similarity.from_rotvec(1.0, [0.1, -0.2, 0.05], [0.0, 20.0, -30.0])
    # weights beyond [0, 1] are reachable by the geometry but not allowed for blendshapes
    truth = np.array([1.3, 0.0, 0.6, -0.4])
    scan = make_frame(model, truth, pose)
    result = track(model, [scan], landmarks=[frame_landmarks(model, truth, pose)])
    psi = result.frames[0].expression
    assert np.all(psi >= 0.0) and np.all(psi <= 1.0)
    assert psi[0] == pytest.approx(1.0, abs=1e-9)   # clamped at the upper bound exactly
    assert psi[3] == pytest.approx(0.0, abs=1e-9)   # ... and at the lower one
    assert psi[2] == pytest.approx(0.6, abs=0.15)   # the free one still fits


def test_jump_in_pose_reinitialises(model):
    truth = np.array([[0.2, 0.3, 0.1, 0.0], [0.25, 0.3, 0.1, 0.0], [0.9, 0.0, 0.0, 0.8],
                      [0.9, 0.05, 0.0, 0.8]])
    poses = [Similarity.from_rotvec(1.0, [0.05, 0.3, -0.1], [10.0, -5.0, 40.0]),
             Similarity.from_rotvec(1.0, [0.06, 0.3, -0.1], [11.0, -5.0, 40.0]),
             # another take: 300 mm away and turned by ~45°, no overlap with the last fit
             Similarity.from_rotvec(1.0, [-0.3, -0.6, 0.4], [300.0, 200.0, -100.0]),
             Similarity.from_rotvec(1.0, [-0.3, -0.59, 0.4], [301.0, 200.0, -100.0])]
    frames = [make_frame(model, psi, pose) for psi, pose in zip(truth, poses, strict=True)]
    # frame 0 and the jump both start from the automatic alignment (no landmarks)
    result = track(model, frames)
    assert [f.metrics["reinitialised"] for f in result.frames] == [True, False, True, False]
    jumped = result.frames[2]
    assert np.abs(jumped.pose.translation - poses[2].translation).max() < 1.0
    assert rotation_angle_deg(jumped.pose, poses[2]) < 1.0
    # measured 0.003 after the fresh 25-iteration start
    assert np.abs(jumped.expression - truth[2]).max() < 0.05


def test_temporal_weight_reduces_jitter(model):
    pose = Similarity.from_rotvec(1.0, [0.05, 0.3, -0.1], [10.0, -5.0, 40.0])
    truth = np.array([0.25, 0.3, 0.35, 0.1])
    # the same face with independent 0.4 mm noise in every frame: any change is jitter
    frames = [make_frame(model, truth, pose, noise_mm=0.4, seed=k) for k in range(8)]
    landmarks = [frame_landmarks(model, truth, pose)] + [None] * 7

    def jitter(weight: float) -> float:
        result = track(model, frames, landmarks=landmarks, temporal_weight=weight)
        return float(np.sqrt(np.mean(np.diff(result.expressions[1:], axis=0) ** 2)))

    free, smooth = jitter(0.0), jitter(2000.0)
    # measured 0.017 vs 0.004: a weight comparable to the ψ data Hessian (~2e3 here) must
    # at least halve the frame-to-frame change
    assert free > 1e-3
    assert smooth < 0.5 * free


def test_multilinear_model(model):
    rng = np.random.default_rng(3)
    n_identities, weights = 4, np.array([[0.0, 0.0, 0.0, 0.0], [0.8, 0.0, 0.2, 0.0],
                                         [0.0, 0.7, 0.0, 0.4], [0.3, 0.2, 0.6, 0.6],
                                         [0.5, 0.5, 0.0, 0.9]])
    identities = rng.normal(scale=0.8, size=(n_identities, model.n_identity))
    tensor = np.stack([np.stack([model.instance(theta, psi) for psi in weights], axis=-1)
                       for theta in identities], axis=-2)  # (N, 3, I, E)
    ml = hosvd_model(tensor, model.faces, ranks=(n_identities, len(weights)),
                     landmarks=model.landmarks, regions=model.regions)
    assert ml.kind == "multilinear"
    coefficients = np.asarray(ml.metadata["training_expression_coefficients"])
    theta = np.asarray(ml.metadata["training_identity_coefficients"])[1]
    fixed = ml.with_mean(ml.mean, identity=theta)  # person 1, as a personalised model would be
    pose = Similarity.from_rotvec(1.05, [0.0, 0.25, 0.1], [5.0, 0.0, 20.0])
    target = fixed.instance(None, coefficients[3])
    scan = Scan.from_arrays(pose.apply(target))  # cloud of the model's own vertices
    # a scale ≠ 1 (frames in unknown units) is estimated only when asked for
    result = track(fixed, [scan], landmarks=[pose.apply(target[ml.landmarks["ibug68"]])],
                   fit_scale=True)
    fit = result.frames[0]
    assert result.expression_names == ml.expression_names
    # Unbounded Gaussian-prior ψ (1e-2 prior weight): truth is reproduced to ~1e-2 of the
    # coefficient scale (~0.45) and the mesh to well under 0.2 mm (measured below).
    vertex_error = np.linalg.norm(fit.vertices - target, axis=1)
    assert np.sqrt(np.mean(vertex_error**2)) < 0.2
    assert np.abs(fit.expression - coefficients[3]).max() < 0.05
    assert fit.pose.scale == pytest.approx(1.05, abs=0.005)


def test_coefficients_csv_layout(model, mixed_sequence, tmp_path):
    _, poses, frames, result = mixed_sequence
    path = tmp_path / "coefficients.csv"
    write_coefficients_csv(result, path)
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["frame", "scale", "rotvec_x", "rotvec_y", "rotvec_z", "translation_x",
                       "translation_y", "translation_z", *model.expression_names]
    assert rows[0][1:8] == list(POSE_COLUMNS)
    assert len(rows) == 1 + len(frames)
    assert [r[0] for r in rows[1:]] == [f"frame{k:05d}" for k in range(len(frames))]
    values = np.array([[float(v) for v in r[1:]] for r in rows[1:]])
    np.testing.assert_allclose(values[:, 7:], result.expressions, atol=1e-6)
    # the metres frame: scale and translation map model mm into metres
    assert values[2, 0] == pytest.approx(poses[2].scale / 1000.0, rel=0.01)
    np.testing.assert_allclose(values[2, 4:7], poses[2].translation / 1000.0, atol=1e-3)
    assert values[1, 0] == pytest.approx(poses[1].scale, rel=0.01)
    np.testing.assert_allclose(values[1, 4:7], poses[1].translation, atol=1.0)
    for fit, row in zip(result.frames, values, strict=True):
        np.testing.assert_allclose(row[1:4], fit.pose.rotvec, atol=1e-8)
        # the written pose reproduces the fitted mesh in the frame's units
        back = Similarity.from_rotvec(row[0], row[1:4], row[4:7])
        np.testing.assert_allclose(back.apply(fit.vertices), fit.vertices_in_scan_units(),
                                   atol=1e-5 / fit.scan.to_mm)


def test_write_tracking_folder(model, mixed_sequence, tmp_path):
    _, _, frames, result = mixed_sequence
    out = write_tracking(result, tmp_path / "out")
    assert (out / "coefficients.csv").is_file()
    written = sorted(p.name for p in (out / "fits").iterdir())
    assert written == [f"frame{k:05d}.ply" for k in range(len(frames))]
    mesh = trimesh.load(out / "fits" / "frame00002.ply", process=False)
    np.testing.assert_allclose(mesh.vertices, result.frames[2].vertices_in_scan_units(),
                               atol=1e-6)  # float32 PLY: 1e-6 m
    np.testing.assert_array_equal(mesh.faces, model.faces)
    # a non-facefit folder is never replaced
    other = tmp_path / "other"
    other.mkdir()
    (other / "keep.txt").write_text("x")
    with pytest.raises(FacefitError, match="not empty"):
        write_tracking(result, other)


def test_frames_from_files_keep_their_names(model, tmp_path):
    pose = Similarity.from_rotvec(1.0, [0.05, 0.3, -0.1], [10.0, -5.0, 40.0])
    truth = np.array([0.3, 0.2, 0.5, 0.0])
    scan = make_frame(model, truth, pose)
    trimesh.Trimesh(scan.vertices, scan.faces, process=False).export(tmp_path / "take_b.ply")
    result = track(model, [tmp_path], landmarks=[frame_landmarks(model, truth, pose)],
                   units="mm")
    assert [f.name for f in result.frames] == ["take_b"]
    assert np.abs(result.frames[0].expression - truth).max() < 0.02  # measured 0.006


def test_expand_frames(tmp_path):
    folder = tmp_path / "seq"
    folder.mkdir()
    for name in ("f10.ply", "f02.ply", "f01.xyz", "notes.txt", "f03.obj"):
        (folder / name).write_text("x")
    assert [p.name for p in expand_frames([folder])] == ["f01.xyz", "f02.ply", "f03.obj",
                                                         "f10.ply"]
    assert [p.name for p in expand_frames([str(folder / "f*.ply")])] == ["f02.ply", "f10.ply"]
    # explicit files keep the order they were given in, then folders/globs expand
    assert [p.name for p in expand_frames([folder / "f10.ply", folder / "f01.xyz"])] == [
        "f10.ply", "f01.xyz"]
    with pytest.raises(FacefitError, match="no such file"):
        expand_frames([tmp_path / "missing.ply"])
    with pytest.raises(FacefitError, match="no such file"):
        expand_frames([str(folder / "*.stl")])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FacefitError, match="no scan files"):
        expand_frames([empty])


def test_bad_inputs(model, mixed_sequence, tmp_path):
    _, _, frames, _ = mixed_sequence
    with pytest.raises(InvalidInputError, match="unknown option"):
        track(model, frames[:1], iteratoins=3)
    with pytest.raises(InvalidInputError, match="2 landmark entries for 1 frames"):
        track(model, frames[:1], landmarks=[None, None])
    with pytest.raises(InvalidInputError, match="at least one frame"):
        track(model, [])
    with pytest.raises(FacefitError, match="no such file"):
        track(model, [tmp_path / "nothing.ply"])
    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    with pytest.raises(FacefitError, match=r"bad\.ply"):
        track(model, [bad])
    no_landmarks = face_model(subdivisions=3)
    no_landmarks.landmarks = {}
    with pytest.raises(InvalidInputError, match="ibug68"):
        track(no_landmarks, frames[:1], landmarks=[np.zeros((68, 3))])


def test_non_face_frame_is_an_error(model):
    rng = np.random.default_rng(1)
    plane = np.c_[rng.uniform(-100.0, 100.0, size=(3000, 2)), np.zeros(3000)]
    with pytest.raises(FacefitError):
        track(model, [Scan.from_arrays(plane)])


def test_real_scan_tracks_better_with_the_personalised_model(shared_data):
    person = shared_data / "bench" / "person011_0"
    names = ["neutral", "smile"]
    # 4 + 3 iterations instead of 12 + 8 keep this ~10 s; the effect is already clear
    result = personalize("default", [person / f"{n}.ply" for n in names],
                         [person / f"{n}.lmk68.txt" for n in names],
                         pass1_iterations=4, pass2_iterations=3)
    assert json.loads((person / "test1.json").read_text())  # held out: never seen above
    rms = {}
    for label, fitted in (("personalized", result.model), ("identity", result.identity_model)):
        tracked = track(fitted, [person / "test1.ply"], landmarks=[person / "test1.lmk68.txt"])
        fit = tracked.frames[0]
        assert fit.name == "test1"
        gt = np.load(person / "test1.gt_narrow.npy") * fit.scan.to_mm
        d = points_to_surface(gt, fit.pose.apply(fit.vertices), fitted.faces)
        rms[label] = float(np.sqrt(np.mean(d**2)))
    # Measured 0.76 mm vs 1.40 mm (ratio 0.55; 0.53 with 6 + 4 iterations). 0.75 leaves
    # room for solver changes yet fails if U* stops helping on unseen expressions; the
    # personalised fit must also stay near the 0.5 mm accuracy of personalisation itself.
    assert rms["personalized"] < 0.75 * rms["identity"]
    assert rms["personalized"] < 1.1


def test_an_open_mouth_is_not_tracked_shut(shared_data):
    """A fresh start also tries the jaw open: started closed, the fit of ICT's open-mouth
    scan settles with the lips rolled in and the chin's skin on the scan's lower lip."""
    person = shared_data / "bench" / "person011_0"
    names = ["neutral", "open"]
    result = personalize("default", [person / f"{n}.ply" for n in names],
                         [person / f"{n}.lmk68.txt" for n in names],
                         pass1_iterations=6, pass2_iterations=3)
    fit = track(result.model, [person / "open.ply"]).frames[0]
    # measured: median distance over the face 0.099 mm (from a closed start alone: 0.322,
    # with the lips 17 mm from where MediaPipe sees them)
    assert fit.metrics["fit_to_scan"]["median"] < 0.2, fit.metrics["fit_to_scan"]


def test_a_frame_of_another_face_is_flagged_not_hidden(model, tmp_path):
    # Another person (a random identity and 3 mm of detail) tracked with the mean model:
    # the frame is fitted (median 1.15 mm measured, against under 0.1 mm for the model's
    # own face), kept, and flagged, in the result and in report.json.
    theta = np.random.default_rng(5).normal(size=model.n_identity)
    other = model.with_mean(model.instance(theta) + person_detail(model, 3.0))
    pose = Similarity.from_rotvec(1.0, [0.1, 0.2, 0.0], [5.0, -3.0, 10.0])
    frame = make_frame(other, np.zeros(model.n_expression), pose)
    result = track(model, [frame], landmarks=[frame_landmarks(other, np.zeros(4), pose)])
    assert len(result.warnings) == 1 and "implausible fit" in result.warnings[0]
    assert result.frames[0].warnings == result.warnings
    good = track(model, [make_frame(model, np.zeros(model.n_expression), pose)])
    assert good.warnings == []
    out = write_tracking(result, tmp_path / "out")
    report = json.loads((out / "report.json").read_text())
    assert report["warnings"] == result.warnings
    assert report["frames"][0]["warnings"] == result.warnings


def test_cloud_frames_give_what_their_full_normals_and_rims_give(model, tmp_path):
    """Cloud frames read from files have their normals and rims computed only where the
    face lands (and ahead, in a second thread, for the next frame): the same fit, bit for
    bit, as frames that carry every point's normal and rim flag."""
    truth, poses = drift_sequence(4)
    paths, eager = [], []
    for k, (psi, pose) in enumerate(zip(truth, poses, strict=True)):
        vertices = make_frame(model, psi, pose, cloud=True, noise_mm=0.05, seed=k).vertices
        paths.append(tmp_path / f"f{k}.xyz")
        np.savetxt(paths[-1], vertices, fmt="%.17g")
        full = Scan.from_arrays(vertices)
        eager.append(Scan(vertices=full.vertices, faces=full.faces, normals=full.normals,
                          boundary_vertices=full.boundary_vertices, path=paths[-1]))
        assert eager[-1].neighbourhoods is None
    lazy = track(model, paths, units="mm")
    reference = track(model, eager)
    assert [f.metrics["reinitialised"] for f in lazy.frames] == [True, False, False, False]
    for a, b in zip(lazy.frames, reference.frames, strict=True):
        np.testing.assert_array_equal(a.expression, b.expression)
        np.testing.assert_array_equal(a.pose.matrix, b.pose.matrix)
        assert a.metrics["fit_to_scan"] == b.metrics["fit_to_scan"]
    # a warm frame asked for the normals of the points near the face only
    cloud = lazy.frames[-1].scan.neighbourhoods
    assert 0 < np.count_nonzero(cloud._known) < 0.8 * len(cloud)


def test_mesh_frames_get_their_detail_clouds_by_choice(model):
    """The tracked mesh of a scan takes what the weights cannot form (smooth detail along
    the normals); the weights and pose are those of the model's fit either way."""
    bump = person_detail(model, 1.5)
    pose = Similarity.from_rotvec(1.0, [0.1, 0.3, 0.0], [5.0, -3.0, 20.0])
    vertices, faces = subdivide(pose.apply(model.mean + bump), model.faces, 1)
    mesh = Scan.from_arrays(vertices, faces)
    with_detail = track(model, [mesh]).frames[0]
    plain = track(model, [mesh], detail=False).frames[0]
    np.testing.assert_array_equal(with_detail.expression, plain.expression)
    np.testing.assert_array_equal(with_detail.pose.matrix, plain.pose.matrix)
    assert plain.detail is None and "model_fit_to_scan" not in plain.metrics
    assert with_detail.metrics["model_fit_to_scan"] == plain.metrics["fit_to_scan"]
    # measured: RMS 0.020 mm with the detail, 0.188 without
    assert with_detail.metrics["fit_to_scan"]["rms"] < 0.3 * plain.metrics["fit_to_scan"]["rms"]
    assert with_detail.detail.shape == (model.n_vertices,)
    # a point cloud is tracked at video rate: its mesh is the model's fit unless asked
    cloud = Scan.from_arrays(vertices)
    assert track(model, [cloud]).frames[0].detail is None
    asked = track(model, [cloud], detail=True).frames[0]
    assert asked.metrics["fit_to_scan"]["rms"] < asked.metrics["model_fit_to_scan"]["rms"]
