"""End-to-end personalisation on synthetic people with known truth, bad inputs, real data.

The synthetic person is an instance of a small linear model plus a smooth per-vertex detail
field (up to 2 mm) that no model coefficient reaches, seen in three expressions under known
similarity poses (scales ≠ 1, one scan in metres). The scans are the truth meshes subdivided
once, so a perfect fit has zero error and pass 2 (with ``U*`` on the subdivided model) can
reach it. Errors are measured on the central face (away from the scan's rim, where borders
are rejected by design), in the scan frame, mm.
"""

from __future__ import annotations

import importlib.util
import logging
import os
from importlib.resources import files

import numpy as np
import pytest
import trimesh
from _fitting_helpers import EXPRESSIONS, POSES, rotation_angle_deg
from _synthetic import AXES_MM, bilinear_samples, face_model, person_detail, subdivide

import facefit
from facefit.errors import FacefitError, FileFormatError, FittingError, InvalidInputError
from facefit.fitting.metrics import distance_summary, points_to_surface
from facefit.fitting.personalize import personalize
from facefit.geometry.mesh import vertex_normals
from facefit.geometry.scan import Scan, load_scan
from facefit.models import load_model
from facefit.models.multilinear import hosvd_model

METRES = 1  # index of the scan stored in metres
EXAMPLES = files("facefit") / "examples"
FAST = {"pass1_iterations": 6, "unanchored_iterations": 6, "pass2_iterations": 4}


def unit_directions(vertices: np.ndarray) -> np.ndarray:
    d = vertices / AXES_MM
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def make_person(model, identity_scale: float = 1.0, detail_mm: float = 2.0, garbage=None):
    """Scans (Scan objects), landmark arrays (scan units) and the truth of one person."""
    rng = np.random.default_rng(5)
    theta = identity_scale * rng.normal(size=model.n_identity)
    detail = person_detail(model, detail_mm)
    scans, landmarks, truths = [], [], []
    for k, (pose, psi) in enumerate(zip(POSES, EXPRESSIONS, strict=True)):
        truth = model.instance(theta, psi) + detail
        vertices, faces = subdivide(truth, model.faces)
        if garbage is not None:
            vertices = garbage(vertices, faces)
        to_file = 1e-3 if k == METRES else 1.0
        scans.append(Scan.from_arrays(pose.apply(vertices) * to_file, faces, units="auto"))
        landmarks.append(pose.apply(truth[model.landmarks["ibug68"]]) * to_file)
        truths.append(truth)
    return {"theta": theta, "detail": detail, "scans": scans, "landmarks": landmarks,
            "truths": truths}


def central_errors(model, person, result, k: int, which: str) -> np.ndarray:
    """Distances (mm, scan frame) from the central true surface to a fit of scan k."""
    fine = subdivide(person["truths"][k], model.faces)[0]
    central = unit_directions(fine)[:, 2] > 0.5
    points = POSES[k].apply(fine[central])
    fit = result.fits[k]
    if which == "generic":
        return points_to_surface(points, fit.generic_pose.apply(fit.generic_vertices),
                                 model.faces)
    return points_to_surface(points, fit.pose.apply(fit.personalized_vertices),
                             result.model.faces)


@pytest.fixture(scope="module")
def model():
    return face_model()


@pytest.fixture(scope="module")
def person(model):
    return make_person(model)


@pytest.fixture(scope="module")
def fitted(model, person):
    return personalize(model, person["scans"], person["landmarks"])


def test_scan_in_metres_is_read_as_metres(person):
    assert person["scans"][METRES].units == "m"
    assert person["scans"][0].units == "mm"


def test_pass2_recovers_the_scans_far_better_than_pass1(model, person, fitted):
    for k in range(3):
        generic = distance_summary(central_errors(model, person, fitted, k, "generic"))
        personal = distance_summary(central_errors(model, person, fitted, k, "personalized"))
        # Measured: generic 0.30-0.34 mm (the detail field), personalised 0.026-0.031 mm
        # (the Charbonnier regulariser's pull), ratio ≈ 11; 0.12 mm and 5 leave 2-4x margins.
        assert personal["rms"] < 0.12
        assert generic["rms"] / personal["rms"] > 5.0
    # The metrics the CLI reports agree: pass 2 is closer to every scan in both directions.
    for fit in fitted.fits:
        for side in ("scan_to_fit", "fit_to_scan"):
            assert fit.metrics["personalized"][side]["rms"] < fit.metrics["generic"][side]["rms"]


def test_identity_refinement_leaves_the_persons_detail_to_the_offsets(model, person, fitted):
    # Pass 1 fits the identity with U* = 0, so the person's 2 mm detail bends the identity,
    # which slides vertices along the surface (a surface distance does not see it). The
    # refinement refits θ beside a smooth U*. Vertex error (median, mm, scan frame) against
    # the truth: measured 0.093 on every scan without the refinement, 0.016 with it (the
    # identity fit alone against the detail-free person: 0.18-0.22 and 0.045).
    unrefined = personalize(model, person["scans"], person["landmarks"],
                            refinement_iterations=0)
    for k, (pose, psi) in enumerate(zip(POSES, EXPRESSIONS, strict=True)):
        truth = pose.apply(person["truths"][k])
        errors = {}
        for name, result in (("refined", fitted), ("unrefined", unrefined)):
            fit = result.fits[k]
            errors[name] = np.median(np.linalg.norm(
                fit.pose.apply(fit.personalized_vertices)[: len(truth)] - truth, axis=1))
        assert errors["unrefined"] > 0.06
        assert errors["refined"] < 0.03
        fit = fitted.fits[k]
        generic = np.linalg.norm(fit.generic_pose.apply(fit.generic_vertices)
                                 - pose.apply(model.instance(person["theta"], psi)), axis=1)
        assert np.median(generic) < 0.08
    assert [r["pass"] for r in fitted.history].count("refinement") == 10


def test_personalized_model_is_the_person(model, person, fitted, tmp_path):
    # Mean + U* with the fitted identity, neutral expression, against the true neutral person,
    # compared in the neutral scan's frame (the model frame itself is only defined up to the
    # similarity that all poses share).
    truth = subdivide(model.instance(person["theta"]) + person["detail"], model.faces)[0]
    central = POSES[0].apply(truth[unit_directions(truth)[:, 2] > 0.5])
    fit = fitted.fits[0]
    faces = fitted.model.faces

    def rms_to(vertices):  # surface distance: vertices may slide along the surface
        return np.sqrt(np.mean(points_to_surface(central, fit.pose.apply(vertices), faces) ** 2))

    assert rms_to(fitted.model.instance(expression=fitted.expressions[0])) < 0.1  # 0.03 mm
    # At ψ = 0 the model is the person up to the ψ ↔ U* split: a shift δ of every ψ_k with
    # U* − Vδ leaves every instance unchanged, so only the weak priors place it. Measured:
    # ψ_0 = (0, 0, 0.09, 0) instead of 0, i.e. 0.11 mm RMS, most of it at the smile blob.
    assert rms_to(fitted.model.instance()) < 0.3
    assert fitted.model.n_vertices == len(truth)  # the subdivided mesh
    np.testing.assert_allclose(fitted.model.identity, fitted.identity)
    # The generic identity model keeps the input mesh and has no offsets.
    assert fitted.identity_model.n_vertices == model.n_vertices
    np.testing.assert_array_equal(fitted.identity_model.mean, model.mean)
    # Exact landmarks sit on the model's own vertices: none moves.
    assert not fitted.landmark_embedding.moved.any()
    np.testing.assert_array_equal(fitted.model.landmarks["ibug68"], model.landmarks["ibug68"])
    # Saveable and loadable as a model (what the CLI writes).
    fitted.model.save(tmp_path / "personalized.npz")
    again = load_model(tmp_path / "personalized.npz")
    np.testing.assert_allclose(again.instance(), fitted.model.instance(), atol=1e-9)


def test_poses_and_expressions_are_recovered(fitted):
    # Relative poses are free of the shared model-frame gauge: compare scan k to scan 0.
    # Measured: 0.017°, 2e-4 in scale, 0.09 mm; tolerances are ten times that.
    for k in (1, 2):
        fit = fitted.poses[k] @ fitted.poses[0].inverse()
        true = POSES[k] @ POSES[0].inverse()
        assert rotation_angle_deg(fit, true) < 0.2
        assert fit.scale == pytest.approx(true.scale, rel=2e-3)
        assert np.linalg.norm(fit.translation - true.translation) < 1.0
    for k in range(3):
        # Measured ≤ 1.1° and 0.6 % absolute (the gauge: a slightly rotated, scaled person).
        assert rotation_angle_deg(fitted.poses[k], POSES[k]) < 2.5
        assert fitted.poses[k].scale == pytest.approx(POSES[k].scale, rel=0.02)
    # Expressions within 0.2 of the truth (measured ≤ 0.09: the ψ ↔ U* split, see above).
    np.testing.assert_allclose(fitted.expressions, EXPRESSIONS, atol=0.2)


@pytest.fixture(scope="module")
def mild_person(model):
    """A milder identity: the automatic alignment starts from the model's mean shape."""
    return make_person(model, identity_scale=0.5)


@pytest.fixture(scope="module")
def automatic(model, mild_person):
    return personalize(model, mild_person["scans"], jobs=2)


def test_automatic_alignment_path(model, mild_person, automatic):
    person, result = mild_person, automatic
    for k in range(3):
        generic = distance_summary(central_errors(model, person, result, k, "generic"))
        personal = distance_summary(central_errors(model, person, result, k, "personalized"))
        # Measured: generic 0.36-0.67 mm, personalised 0.18-0.36 mm (ratio 1.5-2.3), pose
        # 1.4-2.4° off (gauge included): the automatic start is what limits this path.
        assert personal["rms"] < 0.5
        assert generic["rms"] / personal["rms"] > 1.3
        assert rotation_angle_deg(result.poses[k], POSES[k]) < 5.0


def test_alignment_in_worker_processes_is_the_same_as_here(model, mild_person, automatic):
    # alignment and correspondences per scan in two worker processes: exactly what one
    # process finds
    here = personalize(model, mild_person["scans"], jobs=1)
    for a, b in zip(automatic.poses, here.poses, strict=True):
        np.testing.assert_array_equal(a.matrix, b.matrix)
    np.testing.assert_array_equal(automatic.identity, here.identity)
    np.testing.assert_array_equal(automatic.offsets, here.offsets)
    # the expression correctives, and every metric of the report
    np.testing.assert_array_equal(automatic.model.expression_basis, here.model.expression_basis)
    assert [f.metrics for f in automatic.fits] == [f.metrics for f in here.fits]


def test_masked_region_gets_no_data_weight(model):
    patch_centre = np.array([0.5, 0.35, 1.0]) / np.linalg.norm([0.5, 0.35, 1.0])

    def core(vertices):
        # Well inside the "patch" region (radius 0.18): its rim still sees clean scan.
        return np.linalg.norm(unit_directions(vertices) - patch_centre, axis=1) < 0.11

    def garbage(vertices, faces):  # 5 mm of "hair" on every scan
        return vertices + 5.0 * vertex_normals(vertices, faces) * core(vertices)[:, None]

    person = make_person(model, garbage=garbage)
    clean = make_person(model)
    errors = {}
    for label, exclude in (("kept", ()), ("excluded", ("patch",))):
        result = personalize(model, person["scans"], person["landmarks"], **FAST,
                             exclude_regions=exclude)
        fit = result.fits[0]
        vertices = fit.personalized_vertices[result.model.regions["patch"]]
        vertices = vertices[core(vertices)]
        errors[label] = points_to_surface(fit.pose.apply(vertices), clean["scans"][0].vertices,
                                          clean["scans"][0].faces)
    # Kept, the fit follows the garbage; excluded, U* there only follows the regulariser
    # from the surroundings and the fit stays near the true surface.
    assert np.median(errors["kept"]) > 3.0
    assert np.median(errors["excluded"]) < 0.5
    assert np.max(errors["excluded"]) < 1.5


def test_multilinear_model_path(model):
    samples = bilinear_samples(model, np.random.default_rng(8))
    tucker = hosvd_model(samples, model.faces, ranks=(5, 4), landmarks=model.landmarks,
                         regions=model.regions)
    ids = np.array(tucker.metadata["training_identity_coefficients"])
    exs = np.array(tucker.metadata["training_expression_coefficients"])
    theta = ids[1] + 0.3 * (ids[2] - ids[1])
    detail = person_detail(model, 2.0)
    scans, landmarks, truths = [], [], []
    for pose, e in zip(POSES, (0, 1, 3), strict=True):
        truth = tucker.instance(theta, exs[e]) + detail
        vertices, faces = subdivide(truth, model.faces)
        scans.append(Scan.from_arrays(pose.apply(vertices), faces))
        landmarks.append(pose.apply(truth[model.landmarks["ibug68"]]))
        truths.append(truth)
    # θ and ψ steps alternate on a bilinear model, so it needs more iterations than FAST
    result = personalize(tucker, scans, landmarks, pass1_iterations=20, pass2_iterations=12)
    assert result.model.kind == "multilinear"
    person = {"truths": truths}
    for k in range(3):
        generic = distance_summary(central_errors(model, person, result, k, "generic"))
        personal = distance_summary(central_errors(model, person, result, k, "personalized"))
        # Measured (generic → personalised, mm): 0.47 → 0.37, 0.94 → 0.41, 0.64 → 0.27.
        # Pass 1 alternates exact θ and ψ steps on the bilinear model (so it cannot
        # diverge, but converges linearly) and pass 2 has no gauge step for per-scan
        # Jacobians, so U* recovers less of the 2 mm detail than on a linear model.
        assert personal["rms"] < 0.85 * generic["rms"]
        assert personal["rms"] < 0.5


# ----------------------------------------------------------------------------- bad inputs


def write_ply(path, vertices, faces):
    trimesh.Trimesh(vertices, faces, process=False).export(path)
    return path


COLLAPSE = ("the pose step (weighted Umeyama) has no scale bounds: pass 1 shrinks the model "
            "onto a small patch of any surface (measured: scale 3.6e-4 on a plane, 0.14 on a "
            "scan read in the wrong units) and no check rejects the result")


def test_non_face_geometry_is_rejected_with_a_clear_message(model):
    slab = trimesh.creation.box(extents=[300.0, 300.0, 2.0])  # a table top, not a face
    scan = Scan.from_arrays(np.asarray(slab.vertices), np.asarray(slab.faces))
    with pytest.raises(FittingError, match="face"):
        personalize(model, [scan], **FAST)


def test_wrong_explicit_units_are_warned_about(model, person, tmp_path, caplog):
    path = write_ply(tmp_path / "neutral.ply", person["scans"][0].vertices,
                     person["scans"][0].faces)
    with caplog.at_level(logging.WARNING, logger="facefit"):
        try:
            personalize(model, [path], units="m", **FAST)  # a head 196 m across
        except FacefitError:
            pass  # refusing is fine too; the warning must come first either way
    assert any("implausible" in r.getMessage() and "neutral.ply" in r.getMessage()
               and r.levelno == logging.WARNING for r in caplog.records)


def test_wrong_explicit_units_do_not_give_a_silently_shrunk_fit(model, person, tmp_path):
    path = write_ply(tmp_path / "neutral.ply", person["scans"][0].vertices,
                     person["scans"][0].faces)
    try:
        result = personalize(model, [path], units="m", **FAST)
    except FittingError:
        return
    # Either refuse, or absorb the factor 1000 in the pose and fit the whole face.
    assert result.poses[0].scale == pytest.approx(1e-3 * POSES[0].scale, rel=0.05)


def test_one_empty_scan_among_good_ones_names_the_file(model, person, tmp_path):
    good = [write_ply(tmp_path / f"scan{k}.ply", s.vertices, s.faces)
            for k, s in enumerate(person["scans"][:2])]
    empty = tmp_path / "broken_scan.ply"
    empty.write_bytes(b"")
    with pytest.raises(FileFormatError, match=r"broken_scan\.ply"):
        personalize(model, [good[0], empty, good[1]], **FAST)


def test_unknown_option_and_mismatched_landmarks_are_invalid_input(model, person):
    with pytest.raises(InvalidInputError, match="pass3_iterations"):
        personalize(model, person["scans"], pass3_iterations=2)
    with pytest.raises(InvalidInputError, match="landmark"):
        personalize(model, person["scans"], person["landmarks"][:2])
    with pytest.raises(InvalidInputError):
        personalize(model, [])


# ----------------------------------------------------------------------------- real data


def test_personalizes_a_real_bench_person(shared_data):
    folder = shared_data / "bench" / "person011_0"
    names = ["neutral", "smile"]
    model = facefit.load_model("default")
    result = personalize(model, [folder / f"{n}.ply" for n in names],
                         [folder / f"{n}.lmk68.txt" for n in names], **FAST)
    for name, fit in zip(names, result.fits, strict=True):
        gt = np.load(folder / f"{name}.gt_narrow.npy") * fit.scan.to_mm
        personal = distance_summary(points_to_surface(
            gt, fit.pose.apply(fit.personalized_vertices), result.model.faces))
        generic = distance_summary(points_to_surface(
            gt, fit.generic_pose.apply(fit.generic_vertices), model.faces))
        # Measured with these iteration counts (smile): personalised 0.43 mm, generic
        # 0.90 mm. 0.55 mm leaves ~25 % for platform BLAS and changes of the
        # defaults; the targets (full iterations, four scans) are measured by
        # benchmarks/bench_personalize.py.
        assert personal["rms"] < 0.55, (name, personal)
        assert personal["rms"] < generic["rms"], (name, generic, personal)


def test_an_open_mouth_fitted_shut_is_caught_and_fitted_again(shared_data):
    """ICT's open-mouth scan without landmarks: pass 1 closes the model's mouth over it
    (lips 13 mm from MediaPipe's points); the check sees it and the guided second try puts
    the lips where they are."""
    if importlib.util.find_spec("mediapipe") is None:
        message = 'mediapipe not installed (pip install "facefit[video]")'
        if os.environ.get("FACEFIT_REQUIRE_VIDEO"):
            pytest.fail(message)
        pytest.skip(message)
    folder = shared_data / "bench" / "person011_0"
    names = ["neutral", "brows", "smile", "open"]
    result = personalize("default", [folder / f"{n}.ply" for n in names])
    assert any(r["pass"] == "pass 1 (guided)" for r in result.history)
    open_fit = result.fits[names.index("open")]
    automatic = open_fit.metrics["automatic_landmarks"]
    # measured: lips 12.0 mm from MediaPipe's points after the first pass 1, 4.3 after
    # the second, 3.8 in the end (the other scans 2.4-4.0); RMS at the true surface
    # 0.66 mm without the second try, 0.52-0.56 mm with it (issue 10: <= 0.6)
    assert automatic["points"] > 200 and automatic["lips_median_mm"] < 6.0
    gt = np.load(folder / "open.gt_narrow.npy") * open_fit.scan.to_mm
    rms = distance_summary(points_to_surface(
        gt, open_fit.pose.apply(open_fit.personalized_vertices), result.model.faces))["rms"]
    assert rms < 0.6, rms
    assert not open_fit.warnings


def test_automatic_landmarks_survive_worker_processes(shared_data, caplog):
    """MediaPipe runs in the calling process only: a worker forked from a process that has
    run it crashed when it ran it again (glibc's allocator), and its tasks fell back here."""
    if importlib.util.find_spec("mediapipe") is None:
        message = 'mediapipe not installed (pip install "facefit[video]")'
        if os.environ.get("FACEFIT_REQUIRE_VIDEO"):
            pytest.fail(message)
        pytest.skip(message)
    examples = [EXAMPLES / "neutral.ply", EXAMPLES / "jaw_open.ply"]
    options = {"unanchored_iterations": 4, "pass2_iterations": 1}
    here = personalize("default", examples, jobs=1, **options)   # MediaPipe runs here
    with caplog.at_level(logging.WARNING, logger="facefit"):
        forked = personalize("default", examples, jobs=2, **options)
    assert not [r for r in caplog.records if "worker process died" in r.getMessage()]
    for a, b in zip(here.fits, forked.fits, strict=True):
        assert a.metrics["automatic_landmarks"] == b.metrics["automatic_landmarks"]
        assert a.metrics["automatic_landmarks"]["points"] > 200


def test_undefined_landmarks_are_skipped(model, person):
    # Inactive MeshLab points are read as NaN rows (row positions keep their meaning).
    landmarks = [lm.copy() for lm in person["landmarks"]]
    landmarks[0][[3, 30]] = np.nan
    result = personalize(model, person["scans"], landmarks, **FAST)
    assert all(np.isfinite(result.identity))
    assert result.fits[0].metrics["personalized"]["fit_to_scan"]["rms"] < 0.5


def test_scan_points_close_a_masked_gap_the_model_has(model):
    """A model whose "mouth" is a slit 4 mm deep (masked: no vertex of it seeks the scan) fit
    to a person whose mouth is closed: only the scan-to-model term can close the slit."""
    unit = unit_directions(model.mean)
    slit = np.flatnonzero((np.abs(unit[:, 0]) < 0.3) & (np.abs(unit[:, 1] + 0.3) < 0.05))
    grooved = model.mean - 4.0 * vertex_normals(model.mean, model.faces) * np.isin(
        np.arange(model.n_vertices), slit)[:, None]
    slit_model = model.with_mean(grooved)
    slit_model.regions = {**model.regions, "mouth_interior": slit}
    person = make_person(model, detail_mm=0.0)  # the smooth, closed-mouth truth
    errors = {}
    for weight in (0.0, 1.0):
        result = personalize(slit_model, person["scans"], person["landmarks"], **FAST,
                             coverage_weight=weight)
        k = 0
        truth_in_scan = POSES[k].apply(person["truths"][k][slit])
        fit = result.fits[k]
        errors[weight] = points_to_surface(truth_in_scan, fit.pose.apply(
            fit.personalized_vertices), result.model.faces)
    # Measured (median over the slit, per scan): 3.0-3.5 mm deep without the term, 0.17-0.18
    # mm with it; the bounds leave room for solver changes while telling the two apart.
    assert np.median(errors[0.0]) > 1.5
    assert np.median(errors[1.0]) < 0.5


# ------------------------------------------------------------------- semantics and failures


def test_a_neutral_scan_fits_with_small_weights_undesignated(fitted):
    # The scans are arrays without names, so none is designated. Measured 0.06 and 0.10 on
    # two units: the same amount every scan gets on top of its truth (0.76 for 0.7, ...),
    # where the person's detail overlaps the synthetic expression bumps. A shift common to
    # all scans is what only a designated neutral removes (next test); 0.15 bounds it.
    assert fitted.neutral is None
    assert fitted.expressions[0].max() <= 0.15


def test_designated_neutral_keeps_zero_weights(model, person):
    result = personalize(model, person["scans"], person["landmarks"], neutral=0, **FAST)
    assert result.neutral == 0
    assert np.all(result.expressions[0] == 0.0)
    # the other scans keep their expressions (within 0.2, as the undesignated fit)
    np.testing.assert_allclose(result.expressions[1:], EXPRESSIONS[1:], atol=0.2)


def test_neutral_is_found_by_name_or_refused(model, person, tmp_path):
    paths = [write_ply(tmp_path / name, s.vertices, s.faces)
             for name, s in zip(["me_neutral.ply", "me_open.ply"], person["scans"][:2],
                                strict=True)]
    from facefit.fitting.inputs import neutral_index as _neutral_index
    scans = [facefit.geometry.scan.load_scan(p) for p in paths]
    names = [p.stem for p in paths]
    assert _neutral_index("auto", scans, names) == 0
    assert _neutral_index(paths[1], scans, names) == 1
    assert _neutral_index("me_open", scans, names) == 1
    assert _neutral_index(None, scans, names) is None
    with pytest.raises(InvalidInputError, match=r"other\.ply"):
        _neutral_index(tmp_path / "other.ply", scans, names)
    with pytest.raises(InvalidInputError, match="out of range"):
        _neutral_index(5, scans, names)


def test_point_cloud_fits_as_well_as_the_mesh(model, person, fitted):
    # The same scans as vertices only (normals estimated): measured 0.03 vs 0.03 mm RMS on
    # the central face; the issue asks a cloud to fit as well as the mesh.
    clouds = [Scan.from_arrays(s.vertices / s.to_mm, units=s.units) for s in person["scans"]]
    result = personalize(model, clouds, person["landmarks"])
    for k in range(3):
        mesh = distance_summary(central_errors(model, person, fitted, k, "personalized"))
        cloud = distance_summary(central_errors(model, person, result, k, "personalized"))
        assert cloud["rms"] < 1.5 * mesh["rms"] + 0.02, (k, mesh, cloud)


def test_fit_warnings_name_the_scan_and_the_reason():
    from facefit.fitting.checks import fit_warnings

    assert fit_warnings("a.ply", 0.2, 0.85, 1.5) == []
    (bad,) = fit_warnings("a.ply", 1.4, 0.85, None)
    assert bad.startswith("a.ply: implausible fit") and "1.40 mm" in bad
    assert len(fit_warnings("a.ply", 1.4, 0.4, 9.0)) == 2


def test_landmarks_of_another_scan_are_refused_naming_them(model, person, tmp_path):
    path = tmp_path / "other.lmk68.txt"
    np.savetxt(path, person["landmarks"][0] + 80.0)   # 80 mm away from the scan
    with pytest.raises(FittingError, match=r"other\.lmk68\.txt"):
        personalize(model, person["scans"][:1], [str(path)], **FAST)


def test_scan_in_wrong_units_is_refused_naming_units_and_size(model, person, tmp_path):
    path = write_ply(tmp_path / "metres.ply", person["scans"][METRES].vertices * 1e-3,
                     person["scans"][METRES].faces)
    with pytest.raises(FittingError, match=r"metres\.ply.*units 'mm'.*--units"):
        personalize(model, [path], units="mm", **FAST)


def test_a_bench_scan_as_a_point_cloud_fits_as_the_mesh_does(shared_data):
    # A real-sized scan (skin only, the neck below the chin, holes, noise) given as its bare
    # vertices. Measured on dperson021_0's neutral with its landmarks: the mesh 0.36 / 1.3 mm
    # (vertex median / p95 against the exact truth); the cloud 0.45 / 1.7 mm, where with the
    # scan-to-model term comparing normals up to sign it was 1.2 / 7.2 mm (the neck's points
    # pulled the model's chin down).
    person = shared_data / "bench_default" / "dperson021_0"
    mesh = load_scan(person / "neutral.ply")
    cloud = Scan.from_arrays(mesh.vertices, units="mm")
    result = personalize(load_model("default"), [cloud], [person / "neutral.lmk68.txt"],
                         neutral=None)
    truth = np.load(person / "neutral.truth.npz")
    fit = result.fits[0]
    error = np.linalg.norm(fit.pose.apply(fit.personalized_vertices[: len(truth["vertices"])])
                           - truth["vertices"], axis=1)[truth["face"]]
    assert np.median(error) < 0.6
    assert np.percentile(error, 95) < 2.5
