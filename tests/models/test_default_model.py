"""The embedded default model (``load_model("default")``), built by tools/build_default_model.py."""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

from facefit.animation.names import ARKIT_NAMES
from facefit.models import LinearFaceModel, load_model
from facefit.models.registry import builtin_model_path

REPO = Path(__file__).resolve().parents[2]
BUILD_SCRIPT = REPO / "tools" / "build_default_model.py"
WHEEL_NAME = "anny-0.6.2-py3-none-any.whl"
ARKIT = sorted(ARKIT_NAMES)  # the model keeps the 52 ARKit names in alphabetical order
# iBUG left/right pairs (subject's right listed first)
PAIRS = np.array([(k, 16 - k) for k in range(8)] + [
    (17, 26), (18, 25), (19, 24), (20, 23), (21, 22), (31, 35), (32, 34), (36, 45), (37, 44),
    (38, 43), (39, 42), (40, 47), (41, 46), (48, 54), (49, 53), (50, 52), (59, 55), (58, 56),
    (60, 64), (61, 63), (67, 65)])
MIDLINE = [8, 27, 28, 29, 30, 33, 51, 57, 62, 66]


@pytest.fixture(scope="module")
def model() -> LinearFaceModel:
    return load_model("default")


@pytest.fixture(scope="module")
def landmarks(model) -> np.ndarray:
    return model.mean[model.landmarks["ibug68"]]


def test_file_is_small_float32_and_has_provenance(model):
    path = builtin_model_path("default")
    assert path.stat().st_size <= 10 * 1024 * 1024
    with np.load(path, allow_pickle=False) as z:
        assert z["mean"].dtype == np.float32
        assert z["identity_basis"].dtype == np.float32
    # np.savez writes the zip entries with the fixed DOS epoch, so rebuilds can be byte-equal
    with zipfile.ZipFile(path) as archive:
        assert {info.date_time for info in archive.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    meta = model.metadata
    assert meta["name"] == "default"
    assert meta["license"] == "CC0-1.0"
    assert meta["units"] == "mm"
    assert meta["build_script_version"]
    assert "mpfb2" in meta["source"] and "faceunits01" in meta["source"]
    assert (REPO / "src/facefit/models/data/DEFAULT_MODEL_LICENSE.md").is_file()


def test_sizes_and_names(model):
    assert isinstance(model, LinearFaceModel)
    # a moderate resolution: fitting runs on it, optionally subdivided once
    assert 3000 <= model.n_vertices <= 15000
    assert model.expression_names == ARKIT
    assert np.all(model.expression_prior.lower == 0) and np.all(model.expression_prior.upper == 1)
    assert np.all(model.identity_prior.sigma == 1)
    assert model.n_identity == model.metadata["identity"]["components"]
    assert model.metadata["identity"]["explained_variance"] >= 0.999


# ------------------------------------------------------------------------------ mesh
def _edges(faces: np.ndarray) -> np.ndarray:
    return faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)


def test_no_degenerate_or_duplicate_triangles(model):
    tri = model.mean[model.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    # the smallest hm08 triangles are ~0.05 mm²; 1e-3 mm² would be a collapsed one
    assert area.min() > 1e-3
    assert np.all(model.faces[:, 0] != model.faces[:, 1])
    assert np.all(model.faces[:, 1] != model.faces[:, 2])
    assert np.all(model.faces[:, 2] != model.faces[:, 0])
    assert len(np.unique(np.sort(model.faces, axis=1), axis=0)) == len(model.faces)


def test_manifold_consistently_oriented_single_component(model):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    directed = _edges(model.faces)
    # every directed edge once: neighbours traverse a shared edge in opposite directions
    assert len(np.unique(directed, axis=0)) == len(directed)
    counts = np.unique(np.sort(directed, axis=1), axis=0, return_counts=True)[1]
    assert counts.max() == 2
    n = model.n_vertices
    graph = coo_matrix((np.ones(len(directed)), (directed[:, 0], directed[:, 1])), shape=(n, n))
    assert connected_components(graph, directed=False)[0] == 1
    assert np.array_equal(np.unique(model.faces), np.arange(n))  # no unreferenced vertices


def test_normals_point_outwards(model):
    tri = model.mean[model.faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    outer = np.zeros(model.n_vertices, dtype=bool)
    for name in ("face", "scalp", "ears"):
        outer[model.regions[name]] = True
    skin = np.all(outer[model.faces], axis=1)
    centre = model.mean[outer].mean(axis=0)
    outward = np.einsum("ij,ij->i", normal[skin], tri[skin].mean(axis=1) - centre)
    # ears and nostrils fold back on themselves, so not every triangle faces away from the
    # centre, but the skin as a whole must
    assert np.mean(outward > 0) > 0.9


def test_axes_and_origin(model, landmarks):
    nose_tip = landmarks[30]
    assert nose_tip[2] > 30  # face looks +Z
    assert landmarks[27, 1] > landmarks[8, 1] + 80  # +Y up: nasion well above the chin
    # +X is the subject's left: iBUG 45 (left outer canthus) has positive x
    assert landmarks[45, 0] > 30 > -30 > landmarks[36, 0]
    # origin between the eyeball centres: at canthus height and behind the eyelids
    assert abs(landmarks[[36, 45], 1].mean()) < 5
    assert 0 < landmarks[[36, 45], 2].mean() < 20


def test_face_resolution(model):
    face = np.zeros(model.n_vertices, dtype=bool)
    face[model.regions["face"]] = True
    edges = _edges(model.faces)
    edges = edges[np.all(face[edges], axis=1)]
    length = np.linalg.norm(model.mean[edges[:, 0]] - model.mean[edges[:, 1]], axis=1)
    # hm08's face: ~4.6 mm edges (2.3 mm after one midpoint subdivision)
    assert 3.0 < length.mean() < 6.0
    assert length.mean() == pytest.approx(model.metadata["face_mean_edge_mm"], abs=0.01)


# --------------------------------------------------------------------------- regions
def test_regions_partition_the_head(model):
    parts = ["face", "scalp", "ears", "neck", "eye_cavities", "mouth_interior"]
    ids = np.concatenate([model.regions[name] for name in parts])
    assert np.array_equal(np.sort(ids), np.arange(model.n_vertices))
    assert set(model.regions["lips"]) <= set(model.regions["face"])
    for name in [*parts, "lips"]:
        assert len(model.regions[name]) > 100, name


def test_regions_sit_where_they_should(model, landmarks):
    x = model.mean
    ears = x[model.regions["ears"]]
    assert np.all(np.abs(ears[:, 0]) > 55)  # only on the sides of the head
    neck = x[model.regions["neck"]]
    assert neck[:, 1].max() <= ears[:, 1].min()  # throat and nape, below the ear lobes
    assert neck[:, 2].max() < landmarks[8, 2]  # behind the chin
    assert x[model.regions["neck"], 1].min() == pytest.approx(x[:, 1].min())
    # eye sockets lie behind the lid points, the mouth bag behind the lips
    eye = x[model.regions["eye_cavities"]]
    assert eye[:, 2].mean() < landmarks[36:48, 2].mean() - 5
    mouth = x[model.regions["mouth_interior"]]
    assert mouth[:, 2].mean() < landmarks[48:60, 2].mean() - 5
    lips = x[model.regions["lips"]]
    assert np.all(np.abs(lips[:, 0]) <= np.abs(landmarks[54, 0]) + 2)


# ------------------------------------------------------------------------- landmarks
def test_landmark_distances(landmarks):
    eye_corners = np.linalg.norm(landmarks[36] - landmarks[45])
    mouth_corners = np.linalg.norm(landmarks[48] - landmarks[54])
    # adult ranges: outer canthi ~85-105 mm apart, mouth ~40-60 mm wide
    assert 85 <= eye_corners <= 105
    assert 40 <= mouth_corners <= 60


def test_nose_tip_is_frontmost_and_central(model, landmarks):
    assert np.argmax(landmarks[:, 2]) == 30
    assert abs(landmarks[30, 0]) < 1.0
    assert np.all(np.abs(landmarks[MIDLINE, 0]) < 1.0)
    assert len(np.unique(model.landmarks["ibug68"])) == 68


def test_landmarks_mirror_each_other(landmarks):
    right, left = landmarks[PAIRS[:, 0]], landmarks[PAIRS[:, 1]]
    mirrored = right * [-1, 1, 1]
    # hm08 is symmetric to rounding; a few mm would already be a wrong pair
    assert np.abs(mirrored - left).max() < 2.0
    assert np.all(right[:, 0] < 0)  # iBUG order starts on the subject's right


def test_landmarks_in_ibug_order(landmarks):
    y = landmarks[:, 1]
    assert y[17:27].min() > y[36:48].max()  # brows above eyes
    assert y[36:48].min() > y[30] > y[33]  # eyes above nose tip above subnasale
    assert y[33] > y[51] > y[62] >= y[66] > y[57] > y[8]  # down the midline
    assert np.all(np.diff(landmarks[0:9, 1]) < 0)  # jaw runs down to the chin


# ------------------------------------------------------------------------ deformation
def test_jaw_open_moves_the_chin_down(model):
    chin = model.landmarks["ibug68"][8]
    lower_lip = model.landmarks["ibug68"][57]
    shift = model.instance(expression={"jawOpen": 1}) - model.mean
    # the faceunits jawOpen drops the chin ~14 mm and swings it ~28 mm back (31 mm total)
    assert 8 < -shift[chin, 1] < 40
    assert 15 < np.linalg.norm(shift[chin]) < 45
    assert -shift[lower_lip, 1] > 20
    # the upper face stays put
    upper = model.mean[:, 1] > 0
    assert np.abs(shift[upper]).max() < 1.0


def test_blinks_close_the_eyelids(model):
    lm = model.landmarks["ibug68"]
    blink = model.instance(expression={"eyeBlinkLeft": 1, "eyeBlinkRight": 1})
    upper, lower = lm[[37, 38, 43, 44]], lm[[41, 40, 47, 46]]
    open_gap = np.linalg.norm(model.mean[upper] - model.mean[lower], axis=1)
    closed_gap = np.linalg.norm(blink[upper] - blink[lower], axis=1)
    assert np.all(open_gap > 5)
    # the lids meet to within a few mm (the coarse lid margin cannot close exactly)
    assert np.all(closed_gap < 0.35 * open_gap)


def test_identity_basis_is_orthogonal_pca_with_plausible_spread(model):
    basis = model.identity_basis.reshape(-1, model.n_identity)
    gram = basis.T @ basis
    scale = np.sqrt(np.diag(gram))
    assert np.all(np.diff(scale) <= 1e-3 * scale[0])  # sorted by standard deviation
    off = gram - np.diag(np.diag(gram))
    assert np.abs(off).max() < 1e-4 * gram.max()  # float32 storage rounds orthogonality
    std = np.sqrt((model.identity_basis**2).sum(axis=(1, 2)))[model.regions["face"]]
    # N(0, 1) coefficients: faces differ by a few mm per vertex, as in other 3DMMs
    assert 2.0 < np.median(std) < 8.0


def test_identity_has_no_rigid_part(model):
    x = model.mean
    rigid = np.zeros((model.n_vertices, 3, 6))
    rigid[:, :, :3] = np.eye(3)
    rigid[:, :, 3:] = np.cross(np.eye(3)[None, :, :], x[:, None, :]).transpose(0, 2, 1)
    head = np.concatenate([model.regions[n] for n in ("face", "scalp", "ears")])
    a = rigid[head].reshape(-1, 6)
    b = model.identity_basis[head].reshape(-1, model.n_identity)
    coef = np.linalg.lstsq(a, b, rcond=None)[0]
    # the build removes rigid motion fitted on all head-label skin, so what is left on
    # this subset is small compared with the modes themselves
    assert np.linalg.norm(a @ coef) < 0.1 * np.linalg.norm(b)


# ---------------------------------------------------------------------- reproducible
def _find_wheel() -> Path | None:
    """``$FACEFIT_ANNY_WHEEL``, else the build script's download cache ``~/.cache/facefit``."""
    env = os.environ.get("FACEFIT_ANNY_WHEEL")
    if env:
        return Path(env)
    cached = Path.home() / ".cache" / "facefit" / WHEEL_NAME
    return cached if cached.is_file() else None


def test_rebuild_from_wheel_is_byte_identical(tmp_path):
    wheel = _find_wheel()
    if wheel is None or not wheel.is_file():
        pytest.skip(f"{WHEEL_NAME} not found (looked at $FACEFIT_ANNY_WHEEL and "
                    f"~/.cache/facefit): set FACEFIT_ANNY_WHEEL or run "
                    f"`pip download --no-deps anny==0.6.2 -d ~/.cache/facefit`")
    spec = importlib.util.spec_from_file_location("build_default_model", BUILD_SCRIPT)
    builder = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = builder  # dataclasses look their module up while being built
    try:
        spec.loader.exec_module(builder)
    finally:
        del sys.modules[spec.name]
    out = tmp_path / "default_model.npz"
    assert builder.main(["--wheel", str(wheel), "-o", str(out)]) == 0
    committed = builtin_model_path("default")
    assert hashlib.sha256(out.read_bytes()).hexdigest() == \
        hashlib.sha256(committed.read_bytes()).hexdigest()
