"""load_model / load_by_sniffing: unknown, empty and misnamed files."""

from __future__ import annotations

import pytest

import facefit
from facefit.errors import FileFormatError
from facefit.models.formats import load_by_sniffing


@pytest.mark.parametrize("name, content, message", [
    ("model.xyz", b"hello world, not a model", r"unknown model format: .*found extension "
                                               r"'.xyz' and first bytes 68 65 6c"),
    ("empty.dat", b"", "none \\(empty file\\)"),
    ("model.bin", b"\xff\xff\xff\xff" * 8, "expected an eos MorphableModel .* or a FaceWarehouse"),
    ("x.bin", b"\x01", "first bytes 01"),
    ("broken.npz", b"PK\x03\x04garbage", "broken.npz: expected an .npz \\(zip\\) archive"),
])
def test_unknown_or_damaged_files(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(FileFormatError, match=message) as info:
        facefit.load_model(path)
    assert name in str(info.value)


def test_missing_path_lists_builtin_names(tmp_path):
    with pytest.raises(FileFormatError,
                       match=r"no such file or folder \(built-in models: default\)"):
        facefit.load_model(tmp_path / "nope.bin")
    with pytest.raises(FileFormatError, match=r"no such file"):
        load_by_sniffing(tmp_path / "nope.bin")


def test_unknown_builtin_name_is_a_path_error():
    with pytest.raises(FileFormatError, match=r"sfm: no such file or folder"):
        facefit.load_model("sfm")
