"""BFM 2017 .h5 loader on small generated files in the statismo layout."""

from __future__ import annotations

import builtins

import numpy as np
import pytest

import facefit
from facefit.errors import FileFormatError
from facefit.models.formats import bfm

h5py = pytest.importorskip("h5py")  # in the test extra, so CI always runs these


def write_bfm(path, *, n=6, k=3, k_ex=2, seed=0, expression=True):
    rng = np.random.default_rng(seed)
    parts = {}
    with h5py.File(path, "w") as h5:
        for group, kk in (("shape", k), ("expression", k_ex)):
            if group == "expression" and not expression:
                continue
            q, _ = np.linalg.qr(rng.normal(size=(3 * n, kk)))
            mean = rng.normal(size=3 * n) * (40.0 if group == "shape" else 1.0)
            var = np.sort(rng.uniform(1, 100, size=kk))[::-1]
            h5[f"{group}/model/mean"] = mean.astype(np.float32)
            h5[f"{group}/model/pcaBasis"] = q.astype(np.float32)
            h5[f"{group}/model/pcaVariance"] = var.astype(np.float32)
            h5[f"{group}/representer/points"] = mean.reshape(n, 3).T.astype(np.float32)
            parts[group] = tuple(a.astype(np.float32).astype(float) for a in (mean, q, var))
        h5["shape/representer/cells"] = np.array([[0, 1, 2], [2, 3, 4], [3, 4, 5]]).T
        h5["color/model/mean"] = np.zeros(3 * n, np.float32)  # ignored
    return parts


def test_generated_file_matches_scalismo_formula(tmp_path):
    path = tmp_path / "model2017.h5"
    parts = write_bfm(path)
    model = facefit.load_model(path)
    assert (model.n_vertices, model.n_identity, model.n_expression) == (6, 3, 2)
    np.testing.assert_array_equal(model.faces, [[0, 1, 2], [2, 3, 4], [3, 4, 5]])
    alpha, psi = np.array([1.0, -0.5, 2.0]), np.array([0.7, -1.1])
    (ms, us, vs), (me, ue, ve) = parts["shape"], parts["expression"]
    expected = ms + me + us @ (np.sqrt(vs) * alpha) + ue @ (np.sqrt(ve) * psi)
    np.testing.assert_allclose(model.instance(alpha, psi), expected.reshape(-1, 3), atol=1e-9)
    assert np.isinf(model.expression_prior.upper).all()


def test_shape_only_file(tmp_path):
    write_bfm(tmp_path / "s.h5", expression=False)
    assert bfm.load_bfm(tmp_path / "s.h5").n_expression == 0


def test_missing_dataset_and_mismatch(tmp_path):
    path = tmp_path / "bad.h5"
    write_bfm(path)
    with h5py.File(path, "a") as h5:
        del h5["shape/model/pcaVariance"]
        h5["shape/model/pcaVariance"] = np.ones(5)
    with pytest.raises(FileFormatError, match=r"bad.h5: shape: expected mean \(18,\), pcaBasis "
                                              r"\(18, K\) and pcaVariance \(K,\), found"):
        bfm.load_bfm(path)
    with h5py.File(path, "a") as h5:
        del h5["shape/model/pcaVariance"]
        h5["shape/model/pcaVariance"] = np.ones(3)
        del h5["shape/representer/cells"]
    with pytest.raises(FileFormatError, match=r"expected dataset 'shape/representer/cells'"):
        bfm.load_bfm(path)


def test_not_hdf5_and_truncated(tmp_path):
    path = tmp_path / "model.h5"
    write_bfm(path)
    data = path.read_bytes()
    path.write_bytes(data[:600])
    with pytest.raises(FileFormatError, match=r"model.h5: expected an HDF5 file"):
        facefit.load_model(path)


def test_missing_h5py_gives_install_hint(tmp_path, monkeypatch):
    path = tmp_path / "m.h5"
    write_bfm(path)
    real_import = builtins.__import__

    def no_h5py(name, *args, **kwargs):
        if name == "h5py":
            raise ImportError("No module named 'h5py'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_h5py)
    with pytest.raises(FileFormatError, match=r"needs the optional dependency h5py: pip install "
                                              r"'facefit\[bfm\]'"):
        bfm.load_bfm(path)
