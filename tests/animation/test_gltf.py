"""glTF export: structure, numbers read back, and the Khronos validator."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from _animation_helpers import accessor, live_link_csv, load_gltf
from _synthetic import sphere_model

from facefit.animation.curves import map_curves_to_model, read_curves
from facefit.animation.gltf import write_gltf
from facefit.animation.names import ICT_NAMES, LIVE_LINK_NAMES
from facefit.errors import InvalidInputError
from facefit.models.linear import LinearFaceModel
from facefit.models.multilinear import MultilinearFaceModel

# Positions are ~0.1 m stored as float32 (24-bit mantissa): rounding is below 1e-8 m.
ATOL_M = 1e-7


def _animation(model, frames: int = 12, seed: int = 3):
    rng = np.random.default_rng(seed)
    return rng.uniform(size=(frames, model.n_expression)), np.arange(frames) / 30.0


@pytest.mark.parametrize("suffix", [".glb", ".gltf", "embedded.gltf"])
def test_gltf_reads_back(tmp_path, ict_sphere, suffix):
    weights, times = _animation(ict_sphere)
    path = tmp_path / ("face" + suffix if suffix.startswith(".") else suffix)
    result = write_gltf(ict_sphere, weights, times, path,
                        embed_buffer=suffix.startswith("embedded"))
    assert result.files == ([path, path.with_suffix(".bin")] if suffix == ".gltf" else [path])
    gltf, blob = load_gltf(path)

    mesh = gltf.meshes[0]
    prim = mesh.primitives[0]
    names = list(ICT_NAMES)
    assert mesh.extras["targetNames"] == names and prim.extras["targetNames"] == names
    assert "Basis" not in names
    assert mesh.weights == [0.0] * 53
    assert len(prim.targets) == 53
    assert all(set(t) == {"POSITION", "NORMAL"} for t in prim.targets)  # per-target normals

    # neutral = personalised instance at the fitted identity, converted mm -> m
    base = accessor(gltf, blob, prim.attributes.POSITION).astype(np.float64)
    expected = ict_sphere.instance() / 1000.0
    assert not np.allclose(ict_sphere.mean / 1000.0, expected, atol=1e-4)  # identity != 0
    np.testing.assert_allclose(base, expected, rtol=0, atol=ATOL_M)
    acc = gltf.accessors[prim.attributes.POSITION]
    np.testing.assert_array_equal(acc.min, base.min(0))
    np.testing.assert_array_equal(acc.max, base.max(0))

    # every target reproduces the model's expression instance
    for j in (0, 10, 26, 52):
        delta = accessor(gltf, blob, prim.targets[j]["POSITION"]).astype(np.float64)
        one_hot = np.zeros(53)
        one_hot[j] = 1.0
        np.testing.assert_allclose(base + delta, ict_sphere.instance(None, one_hot) / 1000.0,
                                   rtol=0, atol=ATOL_M)

    faces = accessor(gltf, blob, prim.indices).reshape(-1, 3)
    np.testing.assert_array_equal(faces, ict_sphere.faces)
    normals = accessor(gltf, blob, prim.attributes.NORMAL)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)
    # a sphere's outward normals point away from its centre
    assert np.all(np.sum(normals * (base - base.mean(0)), axis=1) > 0)

    anim = gltf.animations[0]
    channel, sampler = anim.channels[0], anim.samplers[0]
    assert channel.target.path == "weights" and channel.target.node == 0
    assert gltf.nodes[0].mesh == 0 and sampler.interpolation == "LINEAR"
    t = accessor(gltf, blob, sampler.input)[:, 0]
    np.testing.assert_array_equal(t, times.astype(np.float32))
    assert gltf.accessors[sampler.input].min == [0.0]
    assert gltf.accessors[sampler.input].max == [float(np.float32(11 / 30))]
    w = accessor(gltf, blob, sampler.output).reshape(12, 53)
    np.testing.assert_array_equal(w, weights.astype(np.float32))
    assert result.duration == pytest.approx(11 / 30)

    # every buffer view starts on a 4-byte boundary
    assert all((v.byteOffset or 0) % 4 == 0 for v in gltf.bufferViews)


def test_trimesh_reads_the_glb(tmp_path, ict_sphere):
    weights, times = _animation(ict_sphere)
    write_gltf(ict_sphere, weights, times, tmp_path / "face.glb")
    scene = trimesh.load(tmp_path / "face.glb", process=False)
    (geometry,) = scene.geometry.values()
    assert len(geometry.vertices) == ict_sphere.n_vertices
    assert len(geometry.faces) == len(ict_sphere.faces)
    np.testing.assert_allclose(geometry.vertices, ict_sphere.instance() / 1000.0, atol=ATOL_M)


def test_validator_accepts_glb_and_gltf(tmp_path, ict_sphere, gltf_validator):
    weights, times = _animation(ict_sphere)
    outputs = [tmp_path / "face.glb", tmp_path / "face.gltf", tmp_path / "embedded.gltf"]
    for path in outputs:
        write_gltf(ict_sphere, weights, times, path, embed_buffer=path.stem == "embedded")
        report = gltf_validator(path)
        issues = report["issues"]
        messages = [(m["code"], m["message"], m.get("pointer")) for m in issues["messages"]]
        assert issues["numErrors"] == 0, messages
        # the files are deterministic, so warnings would be a regression, not noise
        assert issues["numWarnings"] == 0, messages
        info = report["info"]
        assert info["hasMorphTargets"] and info["animationCount"] == 1
        assert info["totalVertexCount"] == ict_sphere.n_vertices
        assert info["totalTriangleCount"] == len(ict_sphere.faces)


def test_validator_catches_a_broken_file(tmp_path, ict_sphere, gltf_validator):
    # the validator test must be able to fail: a .gltf whose .bin is gone has an error
    weights, times = _animation(ict_sphere)
    write_gltf(ict_sphere, weights, times, tmp_path / "face.gltf")
    (tmp_path / "face.bin").unlink()
    assert gltf_validator(tmp_path / "face.gltf")["issues"]["numErrors"] >= 1


def test_live_link_round_trip_to_morph_weights(tmp_path, ict_sphere):
    rng = np.random.default_rng(4)
    weights = np.round(rng.uniform(size=(20, 52)), 6)
    csv = live_link_csv(tmp_path / "take.csv", weights, start="01:02:03:50", fps=60)
    mapped = map_curves_to_model(read_curves(csv, fps=60), ict_sphere)
    write_gltf(ict_sphere, mapped.weights, mapped.times, tmp_path / "take.glb")

    gltf, blob = load_gltf(tmp_path / "take.glb")
    names = gltf.meshes[0].extras["targetNames"]
    sampler = gltf.animations[0].samplers[0]
    w = accessor(gltf, blob, sampler.output).reshape(20, len(names))
    t = accessor(gltf, blob, sampler.input)[:, 0]
    np.testing.assert_allclose(t, np.arange(20) / 60, rtol=0, atol=1e-6)  # float32 seconds
    col = {n: i for i, n in enumerate(LIVE_LINK_NAMES)}
    for target, source in [("eyeBlink_L", "EyeBlinkLeft"), ("eyeBlink_R", "EyeBlinkRight"),
                           ("mouthSmile_L", "MouthSmileLeft"), ("jawOpen", "JawOpen"),
                           ("cheekPuff_R", "CheekPuff"), ("mouthLeft", "MouthLeft")]:
        np.testing.assert_array_equal(w[:, names.index(target)],
                                      weights[:, col[source]].astype(np.float32))


def test_basis_name_is_renamed(tmp_path):
    model = sphere_model(["jawOpen", "Basis", "eyeBlink_L"], subdivisions=1)
    result = write_gltf(model, np.zeros((2, 3)), [0.0, 1.0], tmp_path / "b.glb")
    assert result.renamed_targets == {"Basis": "Basis_expression"}
    gltf, _ = load_gltf(tmp_path / "b.glb")
    assert gltf.meshes[0].extras["targetNames"] == ["jawOpen", "Basis_expression", "eyeBlink_L"]


def test_zero_targets_are_dropped_only_when_asked_and_reported(tmp_path):
    model = sphere_model(["jawOpen", "empty", "eyeBlink_L"], subdivisions=1)
    basis = model.expression_basis.copy()
    basis[:, :, 1] = 0.0
    model = LinearFaceModel(model.mean, model.faces, model.identity_basis, basis,
                            expression_names=model.expression_names)
    weights = np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    kept = write_gltf(model, weights, [0.0, 0.5], tmp_path / "all.glb")
    assert kept.target_names == ["jawOpen", "empty", "eyeBlink_L"] and kept.dropped_targets == []
    dropped = write_gltf(model, weights, [0.0, 0.5], tmp_path / "some.glb",
                         drop_zero_targets=True)
    assert dropped.target_names == ["jawOpen", "eyeBlink_L"]
    assert dropped.dropped_targets == ["empty"]
    gltf, blob = load_gltf(tmp_path / "some.glb")
    w = accessor(gltf, blob, gltf.animations[0].samplers[0].output).reshape(2, 2)
    np.testing.assert_array_equal(w, np.float32([[0.1, 0.3], [0.4, 0.6]]))


@pytest.mark.parametrize(("weights", "times", "message"), [
    (np.zeros((3, 53)), [0.0, 0.1], r"shape \(T, n_ex\)"),
    (np.zeros((2, 53)), [0.1, 0.1], "increase strictly"),
    (np.zeros((2, 53)), [-1.0, 0.0], ">= 0"),
    (np.full((2, 53), np.nan), [0.0, 0.1], "NaN"),
])
def test_bad_arguments_write_nothing(tmp_path, ict_sphere, weights, times, message):
    with pytest.raises(InvalidInputError, match=message):
        write_gltf(ict_sphere, weights, times, tmp_path / "x.glb")
    assert list(tmp_path.iterdir()) == []


def test_wrong_suffix(tmp_path, ict_sphere):
    with pytest.raises(InvalidInputError, match=r"\.glb or \.gltf"):
        write_gltf(ict_sphere, np.zeros((1, 53)), [0.0], tmp_path / "x.obj")


def test_ict_light_model_exports_valid_glb(tmp_path, shared_data, gltf_validator):
    # The real ICT light model (26,719 vertices, 53 expressions), built straight from the
    # shared npz (centimetres -> mm), with a fixed identity: a full-size, valid file.
    with np.load(shared_data / "ict_facekit" / "ict_light.npz") as data:
        model = LinearFaceModel(
            10.0 * data["vertices"], data["faces"],
            10.0 * np.moveaxis(data["identity_basis"][:2], 0, 2),
            10.0 * np.moveaxis(data["expression_basis"], 0, 2),
            expression_names=[str(n) for n in data["expression_names"]],
            identity=[1.0, -1.0])
    weights = np.zeros((3, 53))
    weights[1, list(ICT_NAMES).index("jawOpen")] = 1.0
    result = write_gltf(model, weights, [0.0, 0.5, 1.0], tmp_path / "ict.glb")
    report = gltf_validator(tmp_path / "ict.glb")
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
    assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"][:5]
    assert report["info"]["totalVertexCount"] == 26719
    assert result.target_names == list(ICT_NAMES)
    gltf, blob = load_gltf(tmp_path / "ict.glb")
    base = accessor(gltf, blob, gltf.meshes[0].primitives[0].attributes.POSITION)
    np.testing.assert_allclose(base, model.instance() / 1000.0, rtol=0, atol=ATOL_M)
    # the ICT head is ~25 cm wide: metres, not millimetres
    assert 0.2 < np.ptp(base[:, 0]) < 0.3


def test_multilinear_model_with_a_nonzero_neutral(tmp_path):
    # Multilinear expression coefficients have a neutral ψ₀ ≠ 0; the file must still show
    # instance(θ, ψ) at weight ψ − ψ₀, and the rest pose (weights 0) must be the neutral.
    rng = np.random.default_rng(9)
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=90.0)
    n = len(sphere.vertices)
    model = MultilinearFaceModel(sphere.vertices, sphere.faces,
                                 rng.normal(scale=3.0, size=(n, 3, 2, 3)),
                                 neutral_expression=[1.0, 0.2, -0.3], identity=[0.5, 1.5],
                                 expression_names=["a", "b", "c"])
    psi = rng.normal(size=(4, 3))
    write_gltf(model, psi, np.arange(4) / 10, tmp_path / "ml.glb")
    gltf, blob = load_gltf(tmp_path / "ml.glb")
    prim = gltf.meshes[0].primitives[0]
    base = accessor(gltf, blob, prim.attributes.POSITION).astype(np.float64)
    deltas = np.stack([accessor(gltf, blob, t["POSITION"]) for t in prim.targets])
    w = accessor(gltf, blob, gltf.animations[0].samplers[0].output).reshape(4, 3)
    np.testing.assert_allclose(base, model.instance() / 1000, rtol=0, atol=ATOL_M)
    for t in range(4):
        shown = base + np.tensordot(w[t].astype(np.float64), deltas, axes=1)
        # float32 weights (~1e-7 relative) times offsets of a few cm
        np.testing.assert_allclose(shown, model.instance(None, psi[t]) / 1000, rtol=0,
                                   atol=1e-6)


def test_large_meshes_use_32_bit_indices(tmp_path, gltf_validator):
    # 16-bit indices stop at 65,534 (65,535 is the primitive-restart value)
    rng = np.random.default_rng(10)
    n = 70_000
    faces = rng.permutation(n)[: 3 * 5000].reshape(-1, 3)
    faces[0] = [n - 1, 0, 1]
    model = LinearFaceModel(rng.uniform(-90, 90, size=(n, 3)), faces, np.zeros((n, 3, 1)),
                            rng.normal(size=(n, 3, 1)), expression_names=["jawOpen"])
    write_gltf(model, np.array([[0.0], [1.0]]), [0.0, 1.0], tmp_path / "big.glb")
    gltf, blob = load_gltf(tmp_path / "big.glb")
    prim = gltf.meshes[0].primitives[0]
    assert gltf.accessors[prim.indices].componentType == 5125  # UNSIGNED_INT
    np.testing.assert_array_equal(accessor(gltf, blob, prim.indices).reshape(-1, 3), faces)
    report = gltf_validator(tmp_path / "big.glb")
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"][:5]
