"""Reading expression curves (coefficients.csv, Live Link Face CSV) and mapping them."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from _animation_helpers import coefficients_csv, live_link_csv

from facefit.animation.curves import ExpressionCurves, map_curves_to_model, read_curves
from facefit.animation.names import ICT_NAMES, LIVE_LINK_NAMES, LIVE_LINK_POSE_NAMES
from facefit.errors import FileFormatError, InvalidInputError


def test_live_link_csv(tmp_path):
    rng = np.random.default_rng(1)
    weights = rng.uniform(size=(5, 52))
    path = live_link_csv(tmp_path / "take.csv", weights, start="19:29:39:58", fps=60)
    curves = read_curves(path, fps=60)
    assert curves.fmt == "live_link"
    assert curves.names == list(LIVE_LINK_NAMES)
    assert curves.pose_names == list(LIVE_LINK_POSE_NAMES)
    # cells carry 6 decimals
    np.testing.assert_allclose(curves.weights, weights, rtol=0, atol=5e-7)
    # frames 58, 59, then 00..02 of the next second, each +0.25 sub-frame: steps of 1/60 s
    np.testing.assert_allclose(curves.times, np.arange(5) / 60, rtol=0, atol=1e-9)
    assert curves.frames[2] == "19:29:40:00.250"


def test_live_link_csv_with_bom_and_crlf(tmp_path):
    # files saved on Windows: a UTF-8 byte-order mark and CRLF line ends
    path = live_link_csv(tmp_path / "take.csv", np.full((2, 52), 0.5), fps=60)
    path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes().replace(b"\n", b"\r\n"))
    curves = read_curves(path, fps=60)
    assert curves.names[0] == "EyeBlinkLeft" and curves.n_frames == 2
    np.testing.assert_array_equal(curves.weights, 0.5)


def test_live_link_subframes_give_uneven_times(tmp_path):
    path = live_link_csv(tmp_path / "take.csv", np.zeros((3, 52)), start="00:00:01:00",
                         fps=30, subframes=np.array([0.0, 0.5, 0.1]))
    curves = read_curves(path, fps=30)
    np.testing.assert_allclose(curves.times, [0.0, 1.5 / 30, 2.1 / 30], rtol=0, atol=1e-12)


def test_coefficients_csv(tmp_path):
    weights = np.array([[0.0, 0.5], [1.0, 0.25], [0.5, 0.0]])
    path = coefficients_csv(tmp_path / "coefficients.csv", ["jawOpen", "eyeBlink_L"], weights)
    curves = read_curves(path, fps=25)
    assert curves.fmt == "facefit"
    assert curves.names == ["jawOpen", "eyeBlink_L"]
    assert curves.frames == ["scan000", "scan001", "scan002"]
    np.testing.assert_array_equal(curves.weights, weights)
    np.testing.assert_allclose(curves.times, [0, 0.04, 0.08], rtol=0, atol=1e-15)
    np.testing.assert_array_equal(curves.pose[0], [1.0, 0.01, 0, 0, 1.5, -2, 3])


def test_coefficients_csv_with_time_column(tmp_path):
    path = tmp_path / "c.csv"
    path.write_text("frame,time,scale,rotvec_x,rotvec_y,rotvec_z,translation_x,translation_y,"
                    "translation_z,jawOpen\na,0.0,1,0,0,0,0,0,0,0.1\nb,0.5,1,0,0,0,0,0,0,0.2\n")
    curves = read_curves(path)
    np.testing.assert_array_equal(curves.times, [0.0, 0.5])
    assert curves.names == ["jawOpen"]


def test_mapping_live_link_onto_an_ict_model(tmp_path, ict_sphere, caplog):
    weights = np.random.default_rng(2).uniform(size=(4, 52))
    curves = read_curves(live_link_csv(tmp_path / "t.csv", weights), fps=60)
    with caplog.at_level(logging.WARNING):
        mapped = map_curves_to_model(curves, ict_sphere)
    assert mapped.unmapped == ["TongueOut"]
    assert "TongueOut" in caplog.text          # reported, not silently dropped
    assert mapped.missing == []
    assert mapped.weights.shape == (4, 53)
    col = {n: i for i, n in enumerate(LIVE_LINK_NAMES)}
    ex = {n: i for i, n in enumerate(ICT_NAMES)}
    # the CSV cells carry 6 decimals
    for target, source in [("eyeBlink_L", "EyeBlinkLeft"), ("mouthSmile_R", "MouthSmileRight"),
                           ("jawLeft", "JawLeft"), ("browInnerUp_L", "BrowInnerUp"),
                           ("browInnerUp_R", "BrowInnerUp")]:
        np.testing.assert_allclose(mapped.weights[:, ex[target]], weights[:, col[source]],
                                   rtol=0, atol=5e-7)


def test_mapping_with_no_common_name_is_an_error(ict_sphere):
    curves = ExpressionCurves(np.arange(2.0), ["foo", "bar"], np.zeros((2, 2)), source="x.csv")
    with pytest.raises(InvalidInputError, match=r"x\.csv: none of the 2 curve columns"):
        map_curves_to_model(curves, ict_sphere)


HEADER = ("frame,scale,rotvec_x,rotvec_y,rotvec_z,translation_x,translation_y,translation_z,"
          "jawOpen,eyeBlink_L")


@pytest.mark.parametrize(("text", "message"), [
    ("", "empty file"),
    (HEADER + "\n", "no data rows"),
    (HEADER.replace("rotvec_y,", "") + "\na,1,0,0,0,0,0,0,0\n",
     r"missing column\(s\) \['rotvec_y'\]"),
    (HEADER + "\na,1,0,0,0,0,0,0,0.5,0.1\nb,1,0,0,0,0,0,0,nan,0.2\n",
     r"row 2 \(line 3\), column 'jawOpen': expected a finite number, found 'nan'"),
    (HEADER + "\na,1,0,0,0,0,0,0,0.5,zero\n",
     r"row 1 \(line 2\), column 'eyeBlink_L': expected a number, found 'zero'"),
    (HEADER + "\na,1,0,0,0,0,0,0,0.5,\n", r"column 'eyeBlink_L': expected a number, found ''"),
    (HEADER + "\na,1,0,0,0,0,0,0,0.5\n", r"row 1 \(line 2\): expected 10 fields .* found 9"),
    ("frame,time," + HEADER[6:] + "\na,0.5,1,0,0,0,0,0,0,0,0\nb,0.2,1,0,0,0,0,0,0,0,0\n",
     r"row 2 \(line 3\), column 'time': time must increase"),
    ("a,b,c\n1,2,3\n", "expected a facefit coefficients.csv .* or a Live Link Face CSV"),
    (HEADER + ",jawOpen\na,1,0,0,0,0,0,0,0,0,0\n", "duplicate column"),
])
def test_bad_coefficient_csvs(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(FileFormatError, match=message) as info:
        read_curves(path)
    assert str(path) in str(info.value)


def _live_link_text(tmp_path, edit) -> str:
    path = live_link_csv(tmp_path / "ok.csv", np.full((3, 52), 0.5), start="10:00:00:00", fps=30)
    lines = path.read_text().splitlines()
    return "\n".join(edit(lines)) + "\n"


@pytest.mark.parametrize(("edit", "message"), [
    # drop the EyeBlinkLeft column (third) everywhere
    (lambda ls: [",".join(c for i, c in enumerate(line.split(",")) if i != 2) for line in ls],
     r"missing Live Link Face blendshape column\(s\) EyeBlinkLeft \(1 of 52\)"),
    # swap two rows: time goes backwards
    (lambda ls: [ls[0], ls[2], ls[1], ls[3]],
     r"row 2 \(line 3\), column 'Timecode': time must increase"),
    # a repeated timecode is not increasing either (glTF needs strictly increasing times)
    (lambda ls: [ls[0], ls[1], ls[1], ls[2]], r"row 2 \(line 3\), column 'Timecode'"),
    (lambda ls: [ls[0], ls[1].replace("10:00:00:00.250", "10:00:00.250"), *ls[2:]],
     r"row 1 \(line 2\), column 'Timecode': expected HH:MM:SS:FF.fff, found '10:00:00.250'"),
    # frame 45 cannot exist at 30 fps: the user passed the wrong --fps
    (lambda ls: [ls[0], ls[1].replace("10:00:00:00.250", "10:00:00:45.250"), *ls[2:]],
     r"not a valid timecode at 30 fps"),
    (lambda ls: [ls[0], ls[1].replace(",0.500000,", ",NaN,", 1), *ls[2:]],
     r"row 1 \(line 2\), column 'EyeBlinkLeft': expected a finite number, found 'NaN'"),
])
def test_bad_live_link_csvs(tmp_path, edit, message):
    path = tmp_path / "bad.csv"
    path.write_text(_live_link_text(tmp_path, edit))
    with pytest.raises(FileFormatError, match=message) as info:
        read_curves(path, fps=30)
    assert str(path) in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileFormatError, match="no such file"):
        read_curves(tmp_path / "nope.csv")


def test_bad_fps(tmp_path):
    with pytest.raises(InvalidInputError, match="fps"):
        read_curves(tmp_path / "x.csv", fps=0)
