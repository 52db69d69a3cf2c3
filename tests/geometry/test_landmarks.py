"""Landmark files and iBUG row conventions."""

from __future__ import annotations

import numpy as np
import pytest

from facefit.errors import FileFormatError, InvalidInputError
from facefit.geometry.landmarks import landmark_rows, read_landmarks


def test_read_landmarks_formats(tmp_path):
    pts = np.random.default_rng(0).normal(scale=40.0, size=(68, 3))  # spread like a face
    txt = tmp_path / "a.txt"
    np.savetxt(txt, pts)
    np.testing.assert_allclose(read_landmarks(txt), pts, atol=1e-12)
    npy = tmp_path / "a.npy"
    np.save(npy, pts[17:])
    np.testing.assert_allclose(read_landmarks(npy), pts[17:])
    pp = tmp_path / "a.pp"
    rows = "\n".join(
        f'<point x="{x}" y="{y}" z="{z}" active="{0 if i == 3 else 1}" name="{i}"/>'
        for i, (x, y, z) in enumerate(pts[:51])
    )
    pp.write_text(f"<!DOCTYPE PickedPoints>\n<PickedPoints>\n{rows}\n</PickedPoints>\n")
    got = read_landmarks(pp)
    assert got.shape == (51, 3)
    assert np.isnan(got[3]).all()  # inactive point keeps its row
    np.testing.assert_allclose(np.delete(got, 3, 0), np.delete(pts[:51], 3, 0))


def test_read_landmarks_errors(tmp_path):
    with pytest.raises(FileFormatError, match="not found"):
        read_landmarks(tmp_path / "none.txt")
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2\n3 4\n")
    with pytest.raises(FileFormatError, match=r"bad\.txt"):
        read_landmarks(bad)
    words = tmp_path / "w.txt"
    words.write_text("a b c\n")
    with pytest.raises(FileFormatError):
        read_landmarks(words)
    xml = tmp_path / "x.pp"
    xml.write_text("<PickedPoints><point x='1'/></PickedPoints>")
    with pytest.raises(FileFormatError, match="x/y/z"):
        read_landmarks(xml)
    other = tmp_path / "l.json"
    other.write_text("[]")
    with pytest.raises(FileFormatError, match="unsupported"):
        read_landmarks(other)


def test_landmark_rows():
    np.testing.assert_array_equal(landmark_rows(68), np.arange(68))
    np.testing.assert_array_equal(landmark_rows(51), np.arange(17, 68))
    with pytest.raises(InvalidInputError):
        landmark_rows(5)
