"""FaceWarehouse core tensor loader on small generated core.bin files."""

from __future__ import annotations

import numpy as np
import pytest

import facefit
from facefit.errors import FileFormatError, InvalidInputError
from facefit.models import MultilinearFaceModel
from facefit.models.formats import facewarehouse


def write_core(path, n_exp=4, n_id=3, n=5, seed=0) -> np.ndarray:
    data = np.random.default_rng(seed).normal(size=(n_exp, n_id, 3 * n)).astype(np.float32)
    path.write_bytes(np.array([n_exp, n_id, 3 * n], "<i4").tobytes() + data.astype("<f4").tobytes())
    return data.astype(np.float64)


def test_core_layout_and_bilinear_instance(tmp_path):
    core = write_core(tmp_path / "core.bin")
    faces = np.array([[0, 1, 2], [2, 3, 4]])
    model = facefit.load_model(tmp_path / "core.bin", faces=faces, scale=10.0)
    assert isinstance(model, MultilinearFaceModel)
    assert (model.n_vertices, model.n_identity, model.n_expression) == (5, 3, 4)
    w_id, w_exp = np.array([0.2, 0.5, 0.3]), np.array([1.0, 0.0, 0.5, -0.2])
    # FaceWarehouse: V = Cr x2 w_id x3 w_exp, header order (exp, id, 3N), xyz interleaved
    expected = 10.0 * np.einsum("eiv,i,e->v", core, w_id, w_exp).reshape(-1, 3)
    np.testing.assert_allclose(model.instance(w_id, w_exp), expected, atol=1e-9)
    np.testing.assert_array_equal(model.faces, faces)


def test_faces_from_obj_and_default_coefficients(tmp_path):
    write_core(tmp_path / "core.bin")
    obj = tmp_path / "topo.obj"
    obj.write_text("".join(f"v {i} 0 0\n" for i in range(5)) + "f 1 2 3 4\nf 3 4 5\n")
    model = facefit.load_model(tmp_path / "core.bin", faces=obj, identity=[1, 0, 0],
                               neutral_expression=[1, 0, 0, 0])
    np.testing.assert_array_equal(model.faces, [[0, 1, 2], [0, 2, 3], [2, 3, 4]])
    assert np.abs(model.instance()).max() > 0.1
    bad_obj = tmp_path / "bad.obj"
    bad_obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(FileFormatError, match=r"bad.obj: expected a mesh of 5 vertices"):
        facewarehouse.load_facewarehouse(tmp_path / "core.bin", faces=bad_obj)


def test_without_faces_warns(tmp_path, caplog):
    write_core(tmp_path / "core.bin")
    model = facewarehouse.load_facewarehouse(tmp_path / "core.bin")
    assert model.faces.shape == (0, 3)
    assert "without faces" in caplog.text
    with pytest.raises(InvalidInputError, match=r"faces must be an"):
        facewarehouse.load_facewarehouse(tmp_path / "core.bin", faces=np.zeros((2, 2)))


def test_truncated_core(tmp_path):
    write_core(tmp_path / "core.bin")
    data = (tmp_path / "core.bin").read_bytes()
    (tmp_path / "core.bin").write_bytes(data[:-8])
    # sniffed as FaceWarehouse by its plausible header even though the size is short
    with pytest.raises(FileFormatError, match=r"core.bin: truncated: expected 720 bytes for a "
                                              r"4 x 3 x 15 float32 core at offset 12, found 712"):
        facefit.load_model(tmp_path / "core.bin")


def test_bad_header(tmp_path):
    path = tmp_path / "x.bin"
    path.write_bytes(np.array([-1, 3, 15], "<i4").tobytes() + b"\0" * 64)
    with pytest.raises(FileFormatError, match=r"positive"):
        facewarehouse.load_facewarehouse(path)
