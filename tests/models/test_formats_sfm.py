"""eos / Surrey Face Model loader: the real SFM 3448 files and generated versions 2-4."""

from __future__ import annotations

import struct

import numpy as np
import pytest

import facefit
from facefit.errors import FileFormatError
from facefit.models.formats import sfm


@pytest.fixture(scope="module")
def sfm_dir(shared_data):
    return shared_data / "sfm"


@pytest.fixture(scope="module")
def decoded(sfm_dir):
    with np.load(sfm_dir / "sfm_3448_decoded.npz") as z:
        return {k: z[k] for k in z.files}


def test_real_model_matches_decoded_reference(sfm_dir, decoded):
    model = facefit.load_model(sfm_dir / "sfm_shape_3448.bin",
                               expressions=sfm_dir / "expression_blendshapes_3448.bin")
    assert (model.n_vertices, model.n_identity, model.n_expression) == (3448, 63, 6)
    assert model.expression_names == [str(s) for s in decoded["expression_names"]]
    np.testing.assert_array_equal(model.faces, decoded["triangles"])
    rng = np.random.default_rng(0)
    alpha, psi = rng.normal(size=63), rng.uniform(size=6)
    expected = (decoded["shape_mean"].astype(np.float64)
                + decoded["shape_rescaled_pca_basis"].astype(np.float64) @ alpha
                + psi @ decoded["expression_blendshapes"].astype(np.float64)).reshape(-1, 3)
    # README: the stored rescaled basis differs from sqrt-rescaling by <= 9.5e-7 per entry;
    # times |alpha| summed over 63 modes that stays far below the 1e-3 mm.
    np.testing.assert_allclose(model.instance(alpha, psi), expected, atol=1e-3, rtol=0)
    assert np.abs(expected - model.mean).max() > 10.0
    # README: outer eye corners (vertices 177, 610) are 92.4 mm apart in the mean
    assert np.linalg.norm(model.mean[177] - model.mean[610]) == pytest.approx(92.4, abs=0.1)
    assert model.expression_prior.upper.tolist() == [1.0] * 6
    assert model.landmarks == {}


def test_landmarks_option_reads_toml(sfm_dir):
    model = facefit.load_model(sfm_dir / "sfm_shape_3448.bin",
                               landmarks=sfm_dir / "ibug_to_sfm.txt")
    ids = model.landmarks["ibug68"]
    assert ids.shape == (68,) and model.n_expression == 0
    assert ids[8] == 33 and ids[30] == 114 and ids[36] == 177  # chin, nose tip, eye corner
    assert np.all(ids[:8] == -1)  # the contour landmarks have no fixed vertex


def test_truncated_real_file_names_offset(sfm_dir, tmp_path):
    data = (sfm_dir / "sfm_shape_3448.bin").read_bytes()
    path = tmp_path / "cut.bin"
    path.write_bytes(data[:100000])
    with pytest.raises(FileFormatError,
                       match=r"cut.bin: truncated: expected 2606688 bytes for shape model "
                             r"orthonormal basis at offset 41396, found 58604"):
        sfm.load_sfm(path)
    path.write_bytes(data + b"\0\0")
    with pytest.raises(FileFormatError, match=r"expected the file to end .* found 2 more bytes"):
        sfm.load_sfm(path)


def test_truncated_blendshapes(sfm_dir, tmp_path):
    data = (sfm_dir / "expression_blendshapes_3448.bin").read_bytes()
    (tmp_path / "bs.bin").write_bytes(data[:1000])
    with pytest.raises(FileFormatError, match=r"bs.bin: truncated: expected 41376 bytes for "
                                              r"deformation of blendshape 0 \('anger'\)"):
        sfm.load_sfm(sfm_dir / "sfm_shape_3448.bin", expressions=tmp_path / "bs.bin")


# --------------------------------------------------------------- generated files
def mat(a: np.ndarray) -> bytes:
    a = np.asarray(a, np.float32)
    a = a.reshape(len(a), 1) if a.ndim == 1 else a
    return struct.pack("<ii", *a.shape) + a.T.astype("<f4").tobytes()  # column-major


def tris(t) -> bytes:
    t = np.asarray(t, "<i4").reshape(-1, 3)
    return struct.pack("<Q", len(t)) + t.tobytes()


def pca(mean, basis, eigenvalues, triangles) -> bytes:
    return mat(mean) + mat(basis) + mat(eigenvalues) + tris(triangles)


def string(s: str) -> bytes:
    return struct.pack("<Q", len(s)) + s.encode()


def blendshapes(names, offsets) -> bytes:
    return struct.pack("<Q", len(names)) + b"".join(
        string(n) + mat(o) for n, o in zip(names, offsets, strict=True))


def toy(seed=0):
    rng = np.random.default_rng(seed)
    n = 5
    q, _ = np.linalg.qr(rng.normal(size=(3 * n, 4)))
    return dict(mean=rng.normal(size=3 * n) * 50, basis=q, ev=np.array([9.0, 4.0, 1.0, 0.25]),
                tri=np.array([[0, 1, 2], [2, 3, 4]]), uv=rng.uniform(size=(n, 2)))


def morphable(version: int, t, expression: bytes | None, landmarks: dict | None = None) -> bytes:
    out = struct.pack("<I", version) + pca(t["mean"], t["basis"], t["ev"], t["tri"])
    out += pca(np.zeros((0, 1)), np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((0, 3)))
    if version >= 2:
        out += b"\x01" if expression is None else b"\x00" + expression
    if version >= 3:
        if landmarks is None:
            out += b"\x01"
        else:
            out += b"\x00" + struct.pack("<Q", len(landmarks)) + b"".join(
                string(k) + struct.pack("<i", v) for k, v in landmarks.items())
    out += struct.pack("<Q", len(t["uv"])) + t["uv"].astype("<f8").tobytes()
    if version >= 4:
        out += tris([[0, 1, 2]])
    return out


def expected_identity(t, alpha):
    return (t["mean"] + (t["basis"] * np.sqrt(t["ev"])) @ alpha).reshape(-1, 3)


@pytest.mark.parametrize("version", [1, 2, 3, 4])
def test_generated_versions_without_expressions(tmp_path, version):
    t = toy(version)
    path = tmp_path / f"v{version}.bin"
    path.write_bytes(morphable(version, t, None, {"nose": 3} if version >= 3 else None))
    model = facefit.load_model(path)
    alpha = np.array([1.0, -0.5, 2.0, 0.3])
    # float32 storage: 1e-4 relative on values of O(100) mm
    np.testing.assert_allclose(model.instance(alpha), expected_identity(t, alpha), atol=1e-3)
    assert model.n_expression == 0
    assert model.metadata["source"].startswith(f"eos MorphableModel v{version}")


def test_generated_blendshape_variant(tmp_path):
    t = toy(5)
    offsets = np.random.default_rng(9).normal(size=(2, 15))
    path = tmp_path / "bs.bin"
    path.write_bytes(morphable(3, t, struct.pack("<i", 1) + blendshapes(["a", "bb"], offsets)))
    model = sfm.load_sfm(path)
    assert model.expression_names == ["a", "bb"]
    psi = np.array([0.5, 0.25])
    np.testing.assert_allclose(model.instance(np.zeros(4), psi),
                               (t["mean"] + psi @ offsets).reshape(-1, 3), atol=1e-3)


def test_generated_expression_pca_variant(tmp_path):
    t, e = toy(6), toy(7)
    path = tmp_path / "pca.bin"
    path.write_bytes(morphable(4, t, struct.pack("<i", 0)
                               + pca(e["mean"] * 0.01, e["basis"][:, :2], e["ev"][:2], e["tri"])))
    model = sfm.load_sfm(path)
    alpha, psi = np.array([0.1, 0.2, 0.3, 0.4]), np.array([1.5, -1.0])
    expected = expected_identity(t, alpha) + (
        e["mean"] * 0.01 + (e["basis"][:, :2] * np.sqrt(e["ev"][:2])) @ psi).reshape(-1, 3)
    np.testing.assert_allclose(model.instance(alpha, psi), expected, atol=1e-3)
    assert np.isinf(model.expression_prior.upper).all()  # PCA coefficients, not weights


@pytest.mark.parametrize("mutate, message", [
    (lambda b: struct.pack("<I", 0) + b[4:], "expected an eos MorphableModel class version 1..4 at "
                                             "offset 0, found 0"),
    (lambda b: struct.pack("<I", 9) + b[4:], "found 9"),
    (lambda b: b[:4] + struct.pack("<ii", -5, 1) + b[12:], "expected a matrix size, found -5 x 1"),
    (lambda b: b[:2], "expected 4 bytes for MorphableModel class version at offset 0, found 2"),
])
def test_corrupted_generated_files(tmp_path, mutate, message):
    path = tmp_path / "bad.bin"
    path.write_bytes(mutate(morphable(2, toy(), None)))
    with pytest.raises(FileFormatError, match=message):
        sfm.load_sfm(path)


def test_bad_variant_and_dimension_mismatch(tmp_path):
    t = toy()
    path = tmp_path / "variant.bin"
    path.write_bytes(morphable(2, t, struct.pack("<i", 7)))
    with pytest.raises(FileFormatError, match=r"variant 0 .* or 1 .* found 7"):
        sfm.load_sfm(path)
    path.write_bytes(morphable(2, t, None))
    (tmp_path / "bs.bin").write_bytes(blendshapes(["x"], [np.zeros(6)]))
    with pytest.raises(FileFormatError, match=r"bs.bin: expected blendshapes of dimension 15"):
        sfm.load_sfm(path, expressions=tmp_path / "bs.bin")


def test_bad_landmark_file(sfm_dir, tmp_path):
    (tmp_path / "lm.txt").write_text("[landmark_mappings]\n70 = 3\n")
    with pytest.raises(FileFormatError, match=r"lm.txt: expected 'ibug number \(1..68\)"):
        sfm.load_sfm(sfm_dir / "sfm_shape_3448.bin", landmarks=tmp_path / "lm.txt")
    (tmp_path / "lm.txt").write_text("= nope")
    with pytest.raises(FileFormatError, match=r"expected a TOML landmark mapping"):
        sfm.load_sfm(sfm_dir / "sfm_shape_3448.bin", landmarks=tmp_path / "lm.txt")
