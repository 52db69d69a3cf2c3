"""facefit's native .npz format: exact round trips and clear errors on bad files."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

import facefit
from facefit.errors import FileFormatError, InvalidInputError
from facefit.models.native import is_native, load_native, model_arrays, save_native


def assert_same_model(back, model, dtype):
    assert type(back) is type(model) and back.kind == model.kind
    arrays, again = model_arrays(model, dtype=dtype), model_arrays(back, dtype=dtype)
    assert sorted(arrays) == sorted(again)
    for key, value in arrays.items():
        np.testing.assert_array_equal(again[key], value, err_msg=key)
    # floating-point geometry comes back as float64 holding exactly the stored values
    assert back.mean.dtype == np.float64
    np.testing.assert_array_equal(back.mean, model.mean.astype(dtype).astype(np.float64))
    assert back.metadata == model.metadata
    assert back.identity_names == model.identity_names
    assert back.expression_names == model.expression_names
    for name in ("landmarks", "regions"):
        table, other = getattr(model, name), getattr(back, name)
        assert sorted(table) == sorted(other)
        for key in table:
            np.testing.assert_array_equal(other[key], table[key])
    for what in ("identity_prior", "expression_prior"):
        for field in ("sigma", "lower", "upper"):
            np.testing.assert_array_equal(getattr(getattr(back, what), field),
                                          getattr(getattr(model, what), field))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_round_trip_is_exact(any_model, tmp_path, dtype):
    path = tmp_path / "model.npz"
    save_native(any_model, path, dtype=dtype)
    assert is_native(path)
    back = load_native(path)
    assert_same_model(back, any_model, dtype)
    if dtype is np.float64:
        np.testing.assert_array_equal(back.instance(), any_model.instance())
    again = facefit.load_model(path)  # the registry finds native files too
    np.testing.assert_array_equal(again.instance(), back.instance())


def test_save_method_and_missing_suffix(any_model, tmp_path):
    any_model.save(tmp_path / "noext")
    assert (tmp_path / "noext.npz").is_file()
    assert_same_model(load_native(tmp_path / "noext.npz"), any_model, np.float64)


def test_native_takes_no_options(linear_model, tmp_path):
    linear_model.save(tmp_path / "m.npz")
    with pytest.raises(InvalidInputError, match=r"takes no loader options; got \['expressions'\]"):
        facefit.load_model(tmp_path / "m.npz", expressions="x.bin")


def test_truncated_file(linear_model, tmp_path):
    path = tmp_path / "m.npz"
    linear_model.save(path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match=r"m.npz") as info:
        load_native(path)
    assert "not a readable .npz" in str(info.value)


def test_corrupted_member(linear_model, tmp_path):
    path = tmp_path / "m.npz"
    save_native(linear_model, path, compress=False)
    data = bytearray(path.read_bytes())
    start = data.find(b"\x93NUMPY", data.find(b"mean.npy"))  # header of the mean array
    data[start:start + 6] = b"garbag"
    path.write_bytes(bytes(data))
    with pytest.raises(FileFormatError, match=r"m.npz"):
        load_native(path)


def test_foreign_npz(tmp_path):
    path = tmp_path / "foreign.npz"
    np.savez(path, something=np.zeros(3))
    with pytest.raises(FileFormatError, match=r"foreign.npz: expected a 'facefit-model' archive"):
        load_native(path)
    with pytest.raises(FileFormatError, match=r"foreign.npz: expected a facefit, ICT light or "
                                              r"FLAME .npz, found an archive holding "
                                              r"\['something'\]"):
        facefit.load_model(path)


def test_inconsistent_arrays_and_missing_keys(linear_model, tmp_path):
    arrays = model_arrays(linear_model)
    bad = dict(arrays, identity_basis=arrays["identity_basis"][:5])
    np.savez(tmp_path / "shape.npz", **bad)
    with pytest.raises(FileFormatError, match=r"shape.npz: identity basis must have shape"):
        load_native(tmp_path / "shape.npz")
    del bad["identity_basis"]
    np.savez(tmp_path / "missing.npz", **bad)
    with pytest.raises(FileFormatError, match=r"missing array 'identity_basis'"):
        load_native(tmp_path / "missing.npz")
    np.savez(tmp_path / "kind.npz", **dict(arrays, kind=np.array("tensorial")))
    with pytest.raises(FileFormatError, match=r"found 'tensorial'"):
        load_native(tmp_path / "kind.npz")
    np.savez(tmp_path / "newer.npz", **dict(arrays, format_version=np.array(99)))
    with pytest.raises(FileFormatError, match=r"format version 99 is newer"):
        load_native(tmp_path / "newer.npz")


def test_pickled_entries_are_refused(linear_model, tmp_path):
    arrays = model_arrays(linear_model)
    arrays["metadata_json"] = np.array([{"evil": 1}], dtype=object)
    np.savez(tmp_path / "obj.npz", **arrays)
    with pytest.raises(FileFormatError, match=r"obj.npz"):
        load_native(tmp_path / "obj.npz")


def test_missing_file_and_metadata_json(tmp_path):
    with pytest.raises(FileFormatError, match=r"no such file"):
        facefit.load_model(tmp_path / "nothing.npz")
    with zipfile.ZipFile(tmp_path / "z.npz", "w") as archive:
        archive.writestr("format.npy", b"not numpy")
    with pytest.raises(FileFormatError, match=r"z.npz"):
        load_native(tmp_path / "z.npz")
    assert json.loads(str(model_arrays(_tiny())["metadata_json"])) == {}


def _tiny():
    return facefit.LinearFaceModel(np.zeros((3, 3)), [[0, 1, 2]], np.zeros((3, 3, 1)),
                                   np.zeros((3, 3, 0)))
