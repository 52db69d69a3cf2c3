"""`facefit track-video` on the shared real videos and on bad input (needs facefit[video]).

Real clips (``../shared/data/video``, 512×512): every frame gets a fit, the median of the
per-frame mean reprojection error is at most 2 px (issue 13; measured 1.55 px on d12),
jawOpen and the blinks move, and the outputs feed ``animate`` (glTF with the head pose)
and Live Link.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os

import numpy as np
import pytest
from typer.testing import CliRunner

from facefit.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def video_extra():
    missing = [m for m in ("mediapipe", "av") if importlib.util.find_spec(m) is None]
    if missing:
        message = f"{', '.join(missing)} not installed (pip install \"facefit[video]\")"
        if os.environ.get("FACEFIT_REQUIRE_VIDEO"):
            pytest.fail(message)
        pytest.skip(message)


@pytest.fixture(scope="module")
def d12_run(video_extra, shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("video") / "out"
    result = runner.invoke(app, ["track-video", str(shared_data / "video" / "d12.mp4"),
                                 "--model", "default", "-o", str(out), "--livelink",
                                 "--preview"])
    assert result.exit_code == 0, result.output
    return out


def test_real_video_every_frame_fitted(d12_run):
    rows = list(csv.DictReader(open(d12_run / "coefficients.csv")))
    report = json.loads((d12_run / "report.json").read_text())
    assert len(rows) == 183 == len(report["frames"])
    assert all(f["status"] == "fitted" for f in report["frames"])
    errors = np.array([f["reprojection_px"] for f in report["frames"]])
    assert np.median(errors) <= 2.0
    assert report["frames"][0]["detection_confidence"] > 0.5
    for name in ("jawOpen", "eyeBlinkLeft", "eyeBlinkRight"):
        values = np.array([float(r[name]) for r in rows])
        assert values.max() - values.min() > 0.3, name
    # head pose in the camera frame: in front of the camera, a few decimetres away
    z = np.array([float(r["translation_z"]) for r in rows])
    assert np.all((z < -150) & (z > -1500))


def test_outputs_feed_animate_and_live_link(d12_run, tmp_path):
    from facefit.animation.curves import read_curves

    glb = tmp_path / "take.glb"
    result = runner.invoke(app, ["animate", "--model", "default", "--weights",
                                 str(d12_run / "coefficients.csv"), "-o", str(glb)])
    assert result.exit_code == 0, result.output
    assert "head pose" in result.output
    curves = read_curves(d12_run / "livelink.csv", fps=25)
    assert curves.n_frames == 183
    head = curves.pose[:, curves.pose_names.index("HeadYaw")]
    assert np.ptp(head) > 0.02  # the head turns (radians)
    jaw = curves.weights[:, curves.names.index("JawOpen")]
    rows = list(csv.DictReader(open(d12_run / "coefficients.csv")))
    np.testing.assert_allclose(jaw, [float(r["jawOpen"]) for r in rows], atol=1e-6)


def test_preview_has_every_frame(d12_run):
    import av

    with av.open(str(d12_run / "preview.mp4")) as container:
        frames = sum(1 for _ in container.decode(video=0))
    assert frames == 183


def _fails(args, out):
    result = runner.invoke(app, args)
    assert result.exit_code == 1, result.output
    lines = [line for line in result.output.strip().splitlines() if line.strip()]
    assert lines[-1].startswith("error:") and "Traceback" not in result.output
    assert not out.exists() and not list(out.parent.glob(f".{out.name}.facefit-tmp-*"))
    return lines[-1]


def test_bad_input_one_line_errors(video_extra, tmp_path):
    out = tmp_path / "out"
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    assert "empty" in _fails(["track-video", str(empty), "--model", "default", "-o",
                              str(out)], out)
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"this is not a video" * 100)
    assert "cannot be read as a video" in _fails(
        ["track-video", str(garbage), "--model", "default", "-o", str(out)], out)
    assert "no such" in _fails(["track-video", str(tmp_path / "nope.mp4"), "--model",
                                "default", "-o", str(out)], out)
    folder = tmp_path / "frames"
    folder.mkdir()
    assert "holds no images" in _fails(["track-video", str(folder), "--model", "default",
                                        "-o", str(out)], out)
    from PIL import Image

    for k in range(3):
        Image.new("RGB", (128, 128), (90, 120, 150)).save(folder / f"{k:03d}.png")
    assert "no face found in any of its 3 frame(s)" in _fails(
        ["track-video", str(folder), "--model", "default", "-o", str(out)], out)
    assert "--focal or --fov" in _fails(["track-video", str(folder), "--model", "default",
                                         "-o", str(out), "--focal", "500", "--fov", "40"],
                                        out)


def test_missing_extra_is_one_line(monkeypatch, tmp_path):
    import facefit.video.detector as detector
    from facefit.errors import FacefitError

    def missing():
        raise FacefitError('face landmarks need MediaPipe, which is not installed: '
                           'pip install "facefit[video]"')

    monkeypatch.setattr(detector, "import_mediapipe", missing)
    folder = tmp_path / "frames"
    folder.mkdir()
    out = tmp_path / "out"
    line = _fails(["track-video", str(folder), "--model", "default", "-o", str(out)], out)
    assert line.endswith('pip install "facefit[video]"')


def test_interrupted_run_leaves_no_output(video_extra, shared_data, monkeypatch, tmp_path):
    import facefit.video.preview as preview

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(preview, "write_preview", interrupt)
    out = tmp_path / "out"
    result = runner.invoke(app, ["track-video", str(shared_data / "video" / "d12.mp4"),
                                 "--model", "default", "-o", str(out), "--preview"])
    assert result.exit_code != 0
    assert not out.exists() and not list(tmp_path.glob(".out.facefit-tmp-*"))
