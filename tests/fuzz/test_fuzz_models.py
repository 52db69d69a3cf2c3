"""Fault injection: damaged, inconsistent and malicious model files through ``facefit info``.

Classes: native ``.npz`` entries removed or mistyped (one case per entry), invalid values
(NaN bases, σ <= 0, lower > upper, ids out of range...), seeded byte-level damage
(truncation and byte flips), zip bombs, eos/Surrey files with NaN, and hostile pickles
(code execution, object arrays over file bytes, ``_reconstruct`` variants).
"""

from __future__ import annotations

import io
import json
import os
import pickle
import struct
import zipfile

import numpy as np
import pytest
from _fuzz_helpers import (
    assert_process_refused,
    assert_refused,
    invoke,
    run_subprocess,
    sfm_bytes,
    snapshot,
    tiny_model,
)

from facefit.models.native import model_arrays

pytestmark = pytest.mark.reliability


def native_arrays() -> dict[str, np.ndarray]:
    model = tiny_model(landmarks={"ibug68": np.r_[np.arange(60), -np.ones(8, int)]},
                       regions={"face": np.arange(100)})
    return model_arrays(model)


def write_npz(path, arrays, *, compress=True):
    (np.savez_compressed if compress else np.savez)(path, **arrays)
    return path


def check_info_refuses(tmp_path, path, *names):
    before = snapshot(tmp_path)
    result = invoke(["info", path])
    line = assert_refused(result, path.name, *names)
    assert snapshot(tmp_path) == before
    return line


# ------------------------------------------------------------ native: entries
REQUIRED = ["format_version", "kind", "mean", "faces", "identity_basis", "expression_basis",
            "identity_names", "expression_names", "identity_sigma", "identity_lower",
            "identity_upper", "expression_sigma", "expression_lower", "expression_upper",
            "identity", "metadata_json"]


@pytest.mark.parametrize("key", REQUIRED)
def test_native_missing_entry(tmp_path, key):
    arrays = native_arrays()
    del arrays[key]
    check_info_refuses(tmp_path, write_npz(tmp_path / "model.npz", arrays), key)


def _set(key, value):
    def mutate(a):
        a[key] = value(a) if callable(value) else value
    return mutate


def _poke(key, index, value):
    def mutate(a):
        a[key] = a[key].astype(np.float64)
        a[key][index] = value
    return mutate


NATIVE_VALUES = {
    "nan_mean": (_poke("mean", (3, 1), np.nan), "mean"),
    "inf_mean": (_poke("mean", (0, 0), np.inf), "mean"),
    "nan_identity_basis": (_poke("identity_basis", (5, 2, 1), np.nan), "identity basis"),
    "inf_expression_basis": (_poke("expression_basis", (7, 0, 3), -np.inf), "expression basis"),
    "nan_identity": (_poke("identity", 1, np.nan), "identity"),
    "nan_sigma": (_poke("identity_sigma", 0, np.nan), "sigma"),
    "negative_sigma": (_poke("identity_sigma", 2, -1.0), "sigma"),
    "zero_sigma": (_poke("expression_sigma", 1, 0.0), "sigma"),
    "lower_above_upper": (_poke("expression_lower", 0, 2.0), "bounds"),
    "nan_upper": (_poke("expression_upper", 3, np.nan), "upper"),
    "lower_plus_inf": (_poke("identity_lower", 0, np.inf), "bounds"),
    "sigma_length": (_set("identity_sigma", np.ones(7)), "equal lengths"),
    "version_text": (_set("format_version", np.array("one")), "format_version"),
    "version_future": (_set("format_version", np.array(99)), "version 99"),
    "version_vector": (_set("format_version", np.array([1, 2])), "format_version"),
    "kind_unknown": (_set("kind", np.array("cubic")), "cubic"),
    "kind_number": (_set("kind", np.array(3)), "kind"),
    "metadata_broken_json": (_set("metadata_json", np.array("{'name':")), "metadata_json"),
    "metadata_list": (_set("metadata_json", np.array("[1, 2]")), "JSON object"),
    "metadata_number": (_set("metadata_json", np.array(7.0)), "metadata_json"),
    "names_numeric": (_set("expression_names", np.arange(4)), "expression_names"),
    "names_count": (_set("expression_names", np.array(["a", "b"])), "expression"),
    "faces_float": (_set("faces", lambda a: a["faces"].astype(np.float64)), "faces"),
    "faces_out_of_range": (_set("faces", lambda a: a["faces"] + 1000), "faces"),
    "faces_negative": (_set("faces", lambda a: a["faces"] - 5), "faces"),
    "faces_quads": (_set("faces", lambda a: np.c_[a["faces"], a["faces"][:, :1]]), "faces"),
    "mean_2d_columns": (_set("mean", lambda a: a["mean"][:, :2]), "mean"),
    "basis_vertices": (_set("identity_basis", lambda a: a["identity_basis"][:10]), "basis"),
    "basis_flat": (_set("identity_basis", lambda a: a["identity_basis"][:, 0]), "identity_basis"),
    "landmark_out_of_range": (_set("landmarks/ibug68", lambda a: a["landmarks/ibug68"] + 500),
                              "ibug68"),
    "landmark_float": (_set("landmarks/ibug68", np.full(68, 0.5)), "landmarks/ibug68"),
    "region_2d": (_set("regions/face", np.zeros((2, 2), int)), "regions/face"),
    "identity_length": (_set("identity", np.zeros(9)), "identity"),
    "format_other": (_set("format", np.array("someone-else")), "someone-else"),
}


@pytest.mark.parametrize("case", sorted(NATIVE_VALUES))
def test_native_invalid_value(tmp_path, case):
    mutate, words = NATIVE_VALUES[case]
    arrays = native_arrays()
    mutate(arrays)
    check_info_refuses(tmp_path, write_npz(tmp_path / "model.npz", arrays), words)


def test_native_object_array_is_not_unpickled(tmp_path):
    arrays = native_arrays()
    arrays["identity_names"] = np.array(["a", 1, None], dtype=object)
    path = tmp_path / "model.npz"
    np.savez(path, **arrays)
    check_info_refuses(tmp_path, path)


# ------------------------------------------------------------ native: bytes
@pytest.mark.parametrize("seed", range(12))
def test_native_truncated(tmp_path, seed):
    data = write_npz(tmp_path / "ok.npz", native_arrays()).read_bytes()
    cut = int(np.random.default_rng(seed).integers(1, len(data) - 1))
    path = tmp_path / "model.npz"
    path.write_bytes(data[:cut])
    (tmp_path / "ok.npz").unlink()
    check_info_refuses(tmp_path, path)


@pytest.mark.parametrize("seed", range(16))
def test_native_bytes_flipped(tmp_path, seed):
    """Random damage: either the file still loads (a byte that nothing reads) or it is
    refused cleanly; never a traceback."""
    rng = np.random.default_rng(100 + seed)
    data = bytearray(write_npz(tmp_path / "model.npz", native_arrays()).read_bytes())
    for pos in rng.integers(0, len(data), size=int(rng.integers(1, 6))):
        data[pos] ^= int(rng.integers(1, 256))
    path = tmp_path / "model.npz"
    path.write_bytes(bytes(data))
    result = invoke(["info", path])
    if result.exit_code != 0:
        assert_refused(result, "model.npz")


def test_native_deflate_stream_damaged_is_a_clean_error(tmp_path):
    """zlib.error from a damaged compressed member (issue 12, defect 4)."""
    path = write_npz(tmp_path / "model.npz", native_arrays())
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo("identity_basis.npy")
    data = bytearray(path.read_bytes())
    start = info.header_offset + 30 + len(info.filename) + len(info.extra) + 20
    data[start:start + 40] = bytes(40)
    path.write_bytes(bytes(data))
    check_info_refuses(tmp_path, path)


def test_npz_bomb_claimed_sizes(tmp_path):
    """Members claiming ~8 GiB uncompressed are refused before anything is inflated."""
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("format.npy", _npy(np.array("facefit-model")))
        archive.writestr("a.npy", b"x" * 64)
        archive.writestr("b.npy", b"y" * 64)
    data = bytearray(path.read_bytes())
    end = data.rfind(b"PK\x05\x06")
    offset = struct.unpack("<I", data[end + 16:end + 20])[0]
    while data[offset:offset + 4] == b"PK\x01\x02":
        name_len, extra_len, comment_len = struct.unpack("<HHH", data[offset + 28:offset + 34])
        data[offset + 24:offset + 28] = struct.pack("<I", 0xFFFFFFF0)  # uncompressed size
        offset += 46 + name_len + extra_len + comment_len
    path.write_bytes(bytes(data))
    check_info_refuses(tmp_path, path, "GiB")


def test_npz_bomb_real_ratio(tmp_path, monkeypatch):
    """A real high-ratio member (16 MiB of zeros in 16 kB) beyond the limit (lowered so
    the case stays small)."""
    from facefit.models import _files

    monkeypatch.setattr(_files, "MAX_NPZ_BYTES", 2**20)
    arrays = native_arrays()
    arrays["identity_basis"] = np.zeros((162, 3, 4096 + 3))[:, :, :3].copy()
    arrays["padding"] = np.zeros(2**21)
    path = write_npz(tmp_path / "bomb.npz", arrays)
    assert path.stat().st_size < 2**20
    check_info_refuses(tmp_path, path, "zip bomb")


def _npy(array) -> bytes:
    buffer = io.BytesIO()
    np.lib.format.write_array(buffer, array)
    return buffer.getvalue()


def test_npy_header_claims_more_than_member_holds(tmp_path):
    arrays = native_arrays()
    path = write_npz(tmp_path / "model.npz", arrays, compress=False)
    raw = _npy(arrays["mean"])
    header_len = struct.unpack("<H", raw[8:10])[0]
    header = raw[10:10 + header_len].decode("latin1")
    forged = header.replace(f"({len(arrays['mean'])}, 3)", "(100000000000, 3)")
    forged = forged.rstrip("\n").ljust(header_len - 1) + "\n"
    rebuilt = tmp_path / "forged.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(rebuilt, "w") as dst:
        for name in src.namelist():
            data = src.read(name)
            if name == "mean.npy":
                data = raw[:10] + forged.encode("latin1") + raw[10 + header_len:]
            dst.writestr(name, data)
    path.unlink()
    check_info_refuses(tmp_path, rebuilt, "mean.npy")


# ------------------------------------------------------------ eos / Surrey
def _sfm_case(kind: str):
    rng = np.random.default_rng(1)
    n = 6
    mean = rng.normal(size=3 * n) * 50
    basis = np.linalg.qr(rng.normal(size=(3 * n, 3)))[0]
    ev = np.array([4.0, 1.0, 0.25])
    tri = np.array([[0, 1, 2], [2, 3, 4], [3, 4, 5]])
    if kind == "nan_basis":
        basis[4, 1] = np.nan
    elif kind == "nan_mean":
        mean[2] = np.nan
    elif kind == "negative_eigenvalue":
        ev[1] = -1.0
    elif kind == "nan_eigenvalue":
        ev[0] = np.nan
    elif kind == "bad_triangle":
        tri[1, 2] = 99
    return sfm_bytes(mean, basis, ev, tri)


@pytest.mark.parametrize("kind", ["nan_basis", "nan_mean", "negative_eigenvalue",
                                  "nan_eigenvalue", "bad_triangle"])
def test_sfm_invalid_values(tmp_path, kind):
    path = tmp_path / "sfm_shape.bin"
    path.write_bytes(_sfm_case(kind))
    check_info_refuses(tmp_path, path)


@pytest.mark.parametrize("seed", range(6))
def test_sfm_truncated(tmp_path, seed):
    data = _sfm_case("valid")
    cut = int(np.random.default_rng(seed).integers(4, len(data) - 1))
    path = tmp_path / "sfm_shape.bin"
    path.write_bytes(data[:cut])
    check_info_refuses(tmp_path, path)


# ------------------------------------------------------------ malicious pickles
class _Reduce:
    def __init__(self, *value):
        self.value = value

    def __reduce__(self):
        return self.value


def _reconstruct():
    from numpy._core.multiarray import _reconstruct

    return _reconstruct


def _state_pickle(state, subtype=np.ndarray) -> bytes:
    return pickle.dumps({"v_template": _Reduce(_reconstruct(), (subtype, (0,), b"b"), state)},
                        protocol=2)


def _pickles(marker: str) -> dict[str, bytes]:
    touch = f"touch {marker}"
    cases = {
        "os_system": pickle.dumps({"v_template": _Reduce(os.system, (touch,))}, protocol=2),
        "posix_system": (b"\x80\x02cposix\nsystem\nX" + struct.pack("<I", len(touch))
                         + touch.encode() + b"\x85R."),
        "builtins_eval": b"\x80\x02cbuiltins\neval\nX\x06\x00\x00\x001+1+1\x85R.",
        "builtins_exec": (b"\x80\x02cbuiltins\nexec\nX" + struct.pack("<I", 30)
                          + f"open('{marker}','w').close()  ".encode()[:30] + b"\x85R."),
        "py2_builtin_eval": b"\x80\x02c__builtin__\neval\nX\x03\x00\x00\x001+1\x85R.",
        "builtins_getattr": b"\x80\x02cbuiltins\ngetattr\nq\x00.",
        "import": b"\x80\x02cbuiltins\n__import__\nX\x02\x00\x00\x00os\x85R.",
        "subprocess": b"\x80\x02csubprocess\nPopen\nX\x04\x00\x00\x00true\x85\x85R.",
        "numpy_load": b"\x80\x02cnumpy\nload\nX\x05\x00\x00\x00x.npy\x85R.",
        "numpy_frombuffer": b"\x80\x02cnumpy\nfrombuffer\nC\x08AAAAAAAA\x85R.",
        "ndarray_object_buffer": pickle.dumps(
            {"v_template": _Reduce(np.ndarray, ((10, 3), np.dtype("O"), b"A" * 240))},
            protocol=2),
        "ndarray_float_buffer": pickle.dumps(
            {"v_template": _Reduce(np.ndarray, ((10, 3), np.dtype("f8"), b"A" * 240))},
            protocol=2),
        "ndarray_newobj": b"\x80\x02cnumpy\nndarray\n)\x81.",
        "reconstruct_matrix": pickle.dumps({"v_template": np.eye(3).view(np.matrix)},
                                           protocol=2),
        "reconstruct_object_bytes": _state_pickle((1, (10, 3), np.dtype("O"), False,
                                                   b"A" * 240)),
        "reconstruct_object_list": _state_pickle((1, (2,), np.dtype("O"), False, [1, "x"])),
        "reconstruct_short_buffer": _state_pickle((1, (1000, 3), np.dtype("f8"), False,
                                                   b"\0" * 24)),
        "reconstruct_negative_shape": _state_pickle((1, (-5, 3), np.dtype("f8"), False, b"")),
        "reconstruct_float_shape": _state_pickle((1, (2.5,), np.dtype("f8"), False, b"\0" * 16)),
        "reconstruct_no_state": pickle.dumps(
            {"v_template": _Reduce(_reconstruct(), (np.ndarray, (0,), b"b"))}, protocol=2),
        "reconstruct_structured": pickle.dumps(
            {"v_template": np.zeros(3, dtype=[("a", "f8"), ("b", "O")])}, protocol=2),
        "reconstruct_void": pickle.dumps({"v_template": np.zeros(3, dtype="V8")}, protocol=2),
        "reconstruct_unicode": pickle.dumps({"v_template": np.array(["ab"])}, protocol=2),
        "reconstruct_datetime": pickle.dumps(
            {"v_template": np.array(["2020-01-01"], dtype="M8[D]")}, protocol=2),
        "scalar_object": pickle.dumps(
            {"v_template": _Reduce(np._core.multiarray.scalar, (np.dtype("O"), b"A" * 8))},
            protocol=2),
        "frombuffer_object": pickle.dumps({"v_template": np.array([1, None], dtype=object)},
                                          protocol=5),
        "codecs_rot13": (b"\x80\x02c_codecs\nencode\nX\x03\x00\x00\x00abcX\x05\x00\x00\x00"
                         b"rot13\x86R."),
        "copyreg_reconstructor": (b"\x80\x02ccopyreg\n_reconstructor\ncos\n_wrap_close\n"
                                  b"cbuiltins\nobject\nN\x87R."),
        "chumpy": b"\x80\x02cchumpy.ch\nCh\nq\x00)\x81q\x01.",
        "deep_nesting": b"\x80\x02" + b"]" * 5000 + b"e" * 4999 + b".",
        "truncated_binbytes": b"\x80\x03B\xff\xff\xff\x7fAAAA",
        "next_buffer": b"\x80\x05\x97.",
    }
    old = cases["reconstruct_object_bytes"]
    cases["reconstruct_py2_module"] = old.replace(b"numpy._core.multiarray",
                                                  b"numpy.core.multiarray")
    return cases


PICKLE_CASES = sorted(_pickles("MARKER"))


@pytest.mark.parametrize("case", PICKLE_CASES)
def test_malicious_pickle_is_refused_without_running(tmp_path, case):
    marker = tmp_path / "pwned"
    path = tmp_path / "generic_model.pkl"
    path.write_bytes(_pickles(str(marker))[case])
    before = snapshot(tmp_path)
    assert_refused(invoke(["info", path]), "generic_model.pkl")
    assert not marker.exists()
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("case", ["ndarray_object_buffer", "reconstruct_object_bytes",
                                  "reconstruct_short_buffer", "scalar_object",
                                  "reconstruct_py2_module"])
def test_memory_unsafe_pickles_in_a_subprocess(tmp_path, case):
    """The issue's segfault (exit 139): now exit 1 with one error line, in a real process."""
    path = tmp_path / "g.pkl"
    path.write_bytes(_pickles(str(tmp_path / "pwned"))[case])
    assert_process_refused(run_subprocess(["info", path]), "g.pkl")


def test_valid_flame_pickle_still_loads(tmp_path):
    """The refusals above are not blanket ones: a FLAME-layout pickle of plain arrays (and
    a sparse regressor) loads, through the same command."""
    import scipy.sparse as sp

    rng = np.random.default_rng(0)
    table = {"v_template": rng.normal(size=(12, 3)) * 0.05,
             "f": rng.integers(0, 12, size=(8, 3)).astype(np.uint32),
             "shapedirs": rng.normal(size=(12, 3, 6)) * 1e-3,
             "J_regressor": sp.csc_matrix(np.eye(5, 12)),
             "weights": np.asfortranarray(rng.uniform(size=(12, 5)))}
    path = tmp_path / "generic_model.pkl"
    path.write_bytes(pickle.dumps(table, protocol=2))
    from facefit.models.formats.flame import load_flame, restricted_load

    model = load_flame(path, n_shape=4)
    np.testing.assert_allclose(model.mean, table["v_template"] * 1000.0, atol=1e-12)
    loaded = restricted_load(path)
    np.testing.assert_array_equal(loaded["weights"], table["weights"])
    np.testing.assert_array_equal(loaded["J_regressor"].toarray(), np.eye(5, 12))


def test_sparse_matrix_with_indices_out_of_range_is_refused(tmp_path):
    import scipy.sparse as sp

    matrix = sp.csc_matrix(np.eye(3))
    matrix.indices = np.array([0, 1, 7], dtype=np.int32)  # row 7 of a 3-row matrix
    path = tmp_path / "generic_model.pkl"
    path.write_bytes(pickle.dumps({"v_template": np.zeros((3, 3)), "J": matrix}, protocol=2))
    line = assert_refused(invoke(["info", path]), "generic_model.pkl")
    assert "csc_matrix" in line


def test_manifest_like_json_in_model_metadata_is_inert(tmp_path):
    """Names read from a model file never become paths: a metadata name with '../' only
    ever appears as text."""
    arrays = native_arrays()
    arrays["metadata_json"] = np.array(json.dumps({"name": "../../../etc/evil"}))
    path = write_npz(tmp_path / "model.npz", arrays)
    before = snapshot(tmp_path)
    result = invoke(["info", path])
    assert result.exit_code == 0, result.output
    assert "../../../etc/evil" in result.stdout
    assert snapshot(tmp_path) == before
