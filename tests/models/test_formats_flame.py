"""FLAME loader on generated files in FLAME's layout, and the restricted unpickler."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
import scipy.sparse as sp

import facefit
from facefit.errors import FileFormatError, InvalidInputError
from facefit.models.formats import flame


def flame_dict(n=12, n_shape=4, n_expr=2, seed=0) -> dict:
    """A dict with the keys and dtypes of FLAME 2020's generic_model.pkl, in metres."""
    rng = np.random.default_rng(seed)
    return {
        "v_template": rng.normal(size=(n, 3)) * 0.05,
        "f": rng.integers(0, n, size=(8, 3)).astype(np.uint32),
        "shapedirs": rng.normal(size=(n, 3, n_shape + n_expr)) * 1e-3,
        "posedirs": rng.normal(size=(n, 3, 36)),
        "J_regressor": sp.csc_matrix(rng.uniform(size=(5, n)) * (rng.uniform(size=(5, n)) > 0.7)),
        "weights": rng.uniform(size=(n, 5)),
        "kintree_table": np.array([[2**32 - 1, 0, 1, 1, 1], [0, 1, 2, 3, 4]], dtype=np.int64),
        "bs_style": "lbs",
        "bs_type": "lrotmin",
        "scalars": [np.float64(1.5), np.int32(3)],
    }


@pytest.fixture
def flame_pkl(tmp_path):
    table = flame_dict()
    path = tmp_path / "generic_model.pkl"
    with open(path, "wb") as f:
        pickle.dump(table, f, protocol=2)  # the original files are Python 2 protocol-2 pickles
    return path, table


def test_pkl_loads_and_matches_flame_formula(flame_pkl):
    path, table = flame_pkl
    model = facefit.load_model(path, n_shape=4)
    assert (model.n_identity, model.n_expression) == (4, 2)
    beta, psi = np.array([1.0, -2.0, 0.5, 0.1]), np.array([0.3, -1.0])
    expected = (table["v_template"] + table["shapedirs"] @ np.r_[beta, psi]) * 1000.0  # m -> mm
    np.testing.assert_allclose(model.instance(beta, psi), expected, atol=1e-9)
    np.testing.assert_array_equal(model.faces, table["f"].astype(np.int64))
    assert np.isinf(model.expression_prior.upper).all()  # PCA expression coefficients


def test_sparse_matrix_and_scalars_unpickle(flame_pkl):
    path, table = flame_pkl
    loaded = flame.restricted_load(path)
    assert sp.issparse(loaded["J_regressor"])
    np.testing.assert_array_equal(loaded["J_regressor"].toarray(), table["J_regressor"].toarray())
    assert loaded["scalars"][0] == 1.5 and loaded["scalars"][1] == 3


def test_npz_variant(tmp_path):
    table = flame_dict(seed=3)
    np.savez(tmp_path / "flame.npz", **{k: table[k] for k in ("v_template", "shapedirs", "f")})
    model = facefit.load_model(tmp_path / "flame.npz", n_shape=6)
    assert (model.n_identity, model.n_expression) == (6, 0)
    np.testing.assert_allclose(model.mean, table["v_template"] * 1000.0, atol=1e-12)


def test_n_shape_option_is_validated(flame_pkl):
    with pytest.raises(InvalidInputError, match=r"n_shape must be an integer in 0..6"):
        flame.load_flame(flame_pkl[0])  # default 300 > 6 columns
    with pytest.raises(InvalidInputError, match=r"unknown option\(s\) \['shape'\]"):
        facefit.load_model(flame_pkl[0], shape=3)


class Exploit:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_without_running(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": Exploit(marker)}, protocol=2))
    with pytest.raises(FileFormatError, match=r"evil.pkl: refused to unpickle (posix|os)\.system"):
        facefit.load_model(path)
    assert not marker.exists()
    # the same payload is harmful with the plain unpickler (so the test can fail)
    pickle.loads(path.read_bytes())
    assert marker.exists()


def test_builtins_eval_is_refused(tmp_path):
    path = tmp_path / "eval.pkl"
    path.write_bytes(b"\x80\x02cbuiltins\neval\nX\x06\x00\x00\x001+1+1\x85R.")
    with pytest.raises(FileFormatError, match=r"refused to unpickle builtins.eval"):
        flame.load_flame(path)


def test_chumpy_objects_get_a_conversion_hint(tmp_path):
    path = tmp_path / "chumpy.pkl"
    path.write_bytes(b"\x80\x02cchumpy.ch\nCh\nq\x00)\x81q\x01.")
    with pytest.raises(FileFormatError, match=r"chumpy objects \(chumpy.ch.Ch\).*convert"):
        flame.load_flame(path)


def test_bad_content(tmp_path):
    path = tmp_path / "m.pkl"
    path.write_bytes(pickle.dumps([1, 2], protocol=2))
    with pytest.raises(FileFormatError, match=r"expected a dict of FLAME arrays, found list"):
        flame.load_flame(path)
    table = flame_dict()
    table["shapedirs"] = table["shapedirs"][:5]
    path.write_bytes(pickle.dumps(table, protocol=2))
    with pytest.raises(FileFormatError, match=r"expected shapedirs of shape \(12, 3, K\)"):
        flame.load_flame(path, n_shape=2)
    path.write_bytes(pickle.dumps(flame_dict(), protocol=2)[:200])
    with pytest.raises(FileFormatError, match=r"m.pkl: expected a pickle of numpy arrays"):
        flame.load_flame(path)
