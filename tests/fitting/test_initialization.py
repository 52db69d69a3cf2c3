"""Initial poses without landmarks: the automatic alignment judged by a fit."""

from __future__ import annotations

import json
import types

import numpy as np
import pytest
from _synthetic import clutter, stray_points
from scipy.spatial.transform import Rotation

from facefit.fitting.frame_fit import FrameResult, FrameSettings
from facefit.fitting.initialization import (
    doubtful_alignment_warning,
    judged_automatic_pose,
    realign_stragglers,
)
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.mesh import face_normals
from facefit.geometry.scan import Scan, load_scan
from facefit.geometry.transforms import Similarity, umeyama
from facefit.models import load_model


@pytest.mark.parametrize(("scene", "turn_deg"), [("table and box", (22.0, -23.0, -37.0)),
                                                 ("stray points", (60.0, 35.0, 0.0))])
def test_a_turned_scan_in_a_cluttered_scene_is_found(shared_data, scene, turn_deg):
    # dperson021_0's open-mouth scan turned by 52° or 68°, beside a table and a box (a
    # mesh), or as a cloud with 5 % of its points scattered around it. Before the search
    # looked for the face piece by piece, the cloud's pose put the mean face 97 mm from the
    # person's (44 mm turned by 52°); right, it is 3.0–3.8 mm away (the person is not the
    # mean). The whole search's table case: tests/geometry/test_alignment.py.
    person = shared_data / "bench_default" / "dperson021_0"
    model = load_model("default")
    mesh = load_scan(person / "open.ply")
    truth = np.load(person / "open.truth.npz")
    turn = Rotation.from_euler("yxz", turn_deg, degrees=True).as_matrix()
    centre = mesh.vertices.mean(axis=0)
    turned = Similarity(1.0, turn, centre - turn @ centre)
    head, true_vertices = turned.apply(mesh.vertices), turned.apply(truth["vertices"])
    rng = np.random.default_rng(0)
    if scene == "table and box":
        junk_vertices, junk_faces = clutter(head, rng)
        scan = Scan.from_arrays(np.r_[head, junk_vertices],
                                np.r_[mesh.faces, junk_faces + len(head)], units="mm")
    else:
        scan = Scan.from_arrays(np.r_[head, stray_points(head, rng)], units="mm")
    item = types.SimpleNamespace(scan=scan, index=ClosestPoints.from_scan(scan), name=scene)
    pose = judged_automatic_pose(model, item, FrameSettings())
    face = truth["face"]
    true_pose = umeyama(model.mean[face], true_vertices[face], with_scale=False)
    error = np.linalg.norm(pose.apply(model.mean[face]) - true_pose.apply(model.mean[face]),
                           axis=1)
    assert np.median(error) < 8.0, np.median(error)


def test_a_scan_seen_by_one_camera_is_searched_again_with_the_face_alone(shared_data, caplog):
    # dperson021_0's open-mouth scan as one camera ahead of the face sees it (no ears, no
    # scalp, no sides): the whole head's search put the mean face 52 mm from the person's
    # with a doubtful score (4.6); the face alone finds it (3.2 mm, score 1.5).
    person = shared_data / "bench_default" / "dperson021_0"
    model = load_model("default")
    mesh = load_scan(person / "open.ply")
    truth = np.load(person / "open.truth.npz")
    look = np.array(json.loads((person / "open.json").read_text())["rotation"]) @ [0, 0, 1.0]
    faces = mesh.faces[face_normals(mesh.vertices, mesh.faces) @ look > 0.3]
    scan = Scan.from_arrays(mesh.vertices, faces, units="mm")   # unused vertices dropped
    item = types.SimpleNamespace(scan=scan, index=ClosestPoints.from_scan(scan), name="front")
    with caplog.at_level("INFO", logger="facefit.fitting.initialization"):
        pose = judged_automatic_pose(model, item, FrameSettings())
    assert "searching again with the face alone" in caplog.text
    face = truth["face"]
    true_pose = umeyama(model.mean[face], truth["vertices"][face], with_scale=False)
    error = np.linalg.norm(pose.apply(model.mean[face]) - true_pose.apply(model.mean[face]),
                           axis=1)
    assert np.median(error) < 8.0, np.median(error)


def _one_camera_scan(person, name: str, degrees: float) -> Scan:
    """What a camera ``degrees`` to the subject's left sees of a bench scan."""
    mesh = load_scan(person / f"{name}.ply")
    angle = np.radians(degrees)
    look = np.array(json.loads((person / f"{name}.json").read_text())["rotation"]) \
        @ [np.sin(angle), 0.0, np.cos(angle)]
    faces = mesh.faces[face_normals(mesh.vertices, mesh.faces) @ look > 0.3]
    return Scan.from_arrays(mesh.vertices, faces, units="mm")


def test_a_straggler_is_realigned_from_the_other_scans_poses(shared_data):
    # dperson021_0's open and neutral scans as a camera 50° to the left sees them. The open
    # one's own search turns the face by 35° (the mean face 48 mm from the person's): its
    # re-alignment had only that search, and ended as far off. Started also from the neutral
    # scan's pose, moved by the difference of the scans' centroids, it is right.
    person = shared_data / "bench_default" / "dperson021_0"
    model = load_model("default")
    states = []
    for name, median in (("neutral", 0.8), ("open", 2.9)):
        scan = _one_camera_scan(person, name, 50.0)
        truth = np.load(person / f"{name}.truth.npz")
        face = truth["face"]
        states.append(types.SimpleNamespace(
            name=name, scan=scan, index=ClosestPoints.from_scan(scan), landmarks=None,
            pose=umeyama(model.mean[face], truth["vertices"][face], with_scale=False),
            expression=model.expression_vector(), scale_bounds=None,
            last=types.SimpleNamespace(distance=np.full(model.n_vertices, median)),
            true_pose=umeyama(model.mean[face], truth["vertices"][face], with_scale=False)))
    neutral, straggler = states
    straggler.pose = Similarity(1.0, Rotation.from_euler("y", 35, degrees=True).as_matrix(),
                                np.zeros(3)).compose(straggler.true_pose)   # misaligned
    candidates = np.ones(model.n_vertices, dtype=bool)
    assert realign_stragglers(model, states, model.identity_vector(), candidates,
                              FrameSettings(), scale_freedom=1.2)
    face = np.load(person / "open.truth.npz")["face"]
    error = np.linalg.norm(straggler.pose.apply(model.mean[face])
                           - straggler.true_pose.apply(model.mean[face]), axis=1)
    assert np.median(error) < 8.0, np.median(error)
    assert neutral.pose is not straggler.pose


def test_a_doubtful_alignment_is_reported_naming_the_scan():
    pose = Similarity(1.0, np.eye(3), np.zeros(3))
    # score = median / matched fraction²: 1.65 / 0.62² = 4.3 (a one-camera scan misaligned)
    warning = doubtful_alignment_warning("side.ply", FrameResult(pose, np.zeros(2), 1.65, 0.62))
    assert warning.startswith("side.ply: doubtful automatic alignment")
    assert "scores 4.3" in warning and "62% of the face" in warning
    assert doubtful_alignment_warning("ok.ply", FrameResult(pose, np.zeros(2), 0.9, 0.8)) \
        is None   # 1.4: a bench scan's right pose


def test_a_partial_right_match_outranks_a_slid_face_and_both_stay_doubtful():
    # Measured on what one camera 50–70° to the side sees of dperson021_0: the right pose
    # matches 38–50 % of the face at 0.7–1.0 mm; the face turned 35–42° slides over the scan
    # and matches 60–65 % at 1.6–1.7 mm. Divided by the matched fraction squared, the slid
    # face ranked first (4.3 against 4.8 here); by the fraction, the right one does.
    pose = Similarity(1.0, np.eye(3), np.zeros(3))
    right = FrameResult(pose, np.zeros(2), 0.7, 0.38)
    slid = FrameResult(pose, np.zeros(2), 1.65, 0.62)
    assert right.score < slid.score
    assert right.doubt > slid.doubt     # and neither is a close match of the whole face
    assert doubtful_alignment_warning("right.ply", right) is not None
    assert doubtful_alignment_warning("slid.ply", slid) is not None
