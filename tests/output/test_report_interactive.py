"""Interactive reports: the 3D view's data, the tracking report's JSON and HTML."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest
import trimesh

from facefit.fitting.tracking import FrameFit, TrackingResult, TrackOptions
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity
from facefit.output.tracking_report import (
    VIEW_FRAMES,
    tracking_report_dict,
    write_tracking_report,
)
from facefit.output.viewer import (
    PLOTLY_JS,
    ViewerItem,
    ViewerLayer,
    _encode,
    mesh_viewer_html,
)


def decode(entry: dict) -> np.ndarray:
    """What the page's facefitDecode does: int16 times the scale, -32768 is NaN."""
    q = np.frombuffer(base64.b64decode(entry["b"]), dtype="<i2")
    return np.where(q == -32768, np.nan, q * entry["s"])


def test_encoding_round_trips_within_half_a_step():
    rng = np.random.default_rng(0)
    values = rng.uniform(-150, 150, size=3000)
    values[[3, 99]] = np.nan
    entry = _encode(values)
    back = decode(entry)
    np.testing.assert_array_equal(np.isnan(back), np.isnan(values))
    ok = np.isfinite(values)
    # one step is max|v| / 32767 ≈ 0.0046 mm for a 150 mm head: rounding is half of it
    assert np.abs(back[ok] - values[ok]).max() <= entry["s"] / 2 + 1e-12
    assert entry["s"] == pytest.approx(np.nanmax(np.abs(values)) / 32767)
    assert decode(_encode(np.zeros(4))).tolist() == [0.0] * 4


def _sphere(radius=50.0, subdivisions=2):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices), np.asarray(s.faces)


def viewer_data(page: str, div_id: str = "view3d") -> dict:
    match = re.search(rf'<script type="application/json" id="{div_id}-data">(.*?)</script>',
                      page, re.S)
    assert match, "viewer data block missing"
    return json.loads(match.group(1))


def test_viewer_carries_every_item_and_landmark_residuals():
    v, f = _sphere()
    items = []
    for k in range(3):
        moved = v * (1 + 0.01 * k)
        errors = np.full(len(v), 0.1 * k)
        errors[:5] = np.nan
        given = moved[:4] + np.array([0.0, 0.0, 2.0 + k])  # residuals 2, 3, 4 mm
        items.append(ViewerItem(f"item{k}", [ViewerLayer(
            moved, errors, moved[::7], np.full(len(moved[::7]), 0.5),
            landmarks_fitted=moved[:4], landmarks_given=given)]))
    page = mesh_viewer_html(items, [f], scene_titles=["fit"], div_id="view3d", vmax_mm=2.0)
    assert page.count("<option") == 3 and "item2</option>" in page
    data = viewer_data(page)
    assert len(data["items"]) == 3
    assert data["items"][0] is None  # the first item is the figure's own data
    mesh, _points, _fitted, given, lines = data["items"][2]  # one scene: five traces
    np.testing.assert_allclose(decode(mesh["xyz"]).reshape(-1, 3), v * 1.02, atol=0.01)
    colour = decode(mesh["c"])
    assert np.isnan(colour[:5]).all() and np.allclose(colour[5:], 0.2, atol=1e-4)
    assert given["t"] == ["4.00"] * 4
    assert decode(lines["xyz"]).reshape(-1, 3).shape == (12, 3)  # fitted, given, break
    assert data["nan"] < 0  # missing distances are drawn below zero, in grey


def frame_fits(n=4):
    v, f = _sphere(80.0, 3)
    fits = []
    rng = np.random.default_rng(1)
    for k in range(n):
        pose = Similarity.from_rotvec(1.0, [0.0, 0.05 * k, 0.0], [k, 0.0, 500.0])
        scan_v = pose.apply(v) + rng.normal(scale=0.2, size=v.shape)
        scan = Scan.from_arrays(scan_v / 1000.0, f, units="m")
        psi = np.array([0.1 * k, 0.5, 0.0])
        fits.append(FrameFit(f"f{k}", scan, pose, psi, v, {
            "fit_to_scan": {"rms": 0.2 + 0.1 * k, "median": 0.15, "p95": 0.4, "count": 10},
            "reinitialised": k == 0, "seconds": 0.5, "extra_key": np.float32(1.5)}))
    return fits, f


def test_tracking_report_json_holds_every_frame(tmp_path):
    fits, faces = frame_fits()
    result = TrackingResult(fits, ["jawOpen", "smile", "blink"], faces, TrackOptions(), 2.0)
    result.warnings = ["f3: something to know"]  # the lead may add warnings to the result
    report = tracking_report_dict(result, [f.name for f in fits])
    assert report["kind"] == "tracking" and len(report["frames"]) == 4
    frame = report["frames"][2]
    assert frame["expression"] == {"jawOpen": 0.2, "smile": 0.5, "blink": 0.0}
    assert frame["fit_to_scan"]["rms"] == pytest.approx(0.4)
    assert frame["extra_key"] == 1.5  # metrics keys beyond the known ones pass through
    np.testing.assert_allclose(frame["pose_model_to_frame_mm"]["rotvec"], [0, 0.1, 0])
    np.testing.assert_allclose(frame["pose_model_to_frame_mm"]["translation"], [2, 0, 500])
    assert frame["units"] == "m" and frame["file"] == "fits/f2.ply"
    assert report["warnings"] == ["f3: something to know"]
    json.dumps(report, allow_nan=False)  # plain JSON, no numpy types or NaN


def test_tracking_report_html(tmp_path):
    fits, faces = frame_fits(VIEW_FRAMES + 5)
    result = TrackingResult(fits, ["jawOpen", "smile", "blink"], faces, TrackOptions(), 2.0)
    path = write_tracking_report(result, tmp_path)
    page = path.read_text(encoding="utf-8")
    assert (tmp_path / PLOTLY_JS).stat().st_size > 1_000_000  # plotly.js, once, beside it
    assert f'<script src="{PLOTLY_JS}"' in page and page.count("<script src=") == 1
    assert json.loads((tmp_path / "report.json").read_text())["kind"] == "tracking"
    data = viewer_data(page)
    # evenly spaced frames plus the worst one (the last here, RMS grows with k)
    assert len(data["items"]) == VIEW_FRAMES
    assert data["items"][0] is None
    first = decode(data["items"][1][0]["c"])
    # the model sits on its noisy frame: fit → frame distances ~0.2 mm noise, never > 1.5
    assert np.nanmedian(first) < 0.4 and np.nanmax(first) < 1.5
    points = decode(data["items"][1][1]["xyz"]).reshape(-1, 3)
    # frame points are drawn in the model frame (mm), not in metres of the frame
    assert np.median(np.linalg.norm(points, axis=1)) == pytest.approx(80.0, abs=1.0)
    for div in ("fitstats", "pose", "curves"):
        assert f'id="{div}"' in page
    assert "f14" in page and "fits/f14.ply" in page



def test_attach_landmarks_in_mm_and_ibug_order(tmp_path):
    from types import SimpleNamespace

    from facefit.geometry.landmarks import INNER51_ROWS
    from facefit.output.personalization_report import attach_landmarks

    rng = np.random.default_rng(3)
    inner = rng.uniform(-0.05, 0.05, size=(51, 3))  # a 51-point file, in metres
    np.savetxt(tmp_path / "inner.txt", inner)
    full = rng.uniform(-50, 50, size=(68, 3))
    fits = [SimpleNamespace(scan=SimpleNamespace(to_mm=1000.0)),
            SimpleNamespace(scan=SimpleNamespace(to_mm=1.0)),
            SimpleNamespace(scan=SimpleNamespace(to_mm=1.0))]
    attach_landmarks(SimpleNamespace(fits=fits), [str(tmp_path / "inner.txt"), full, None])
    assert fits[0].landmarks.shape == (68, 3)
    np.testing.assert_allclose(fits[0].landmarks[INNER51_ROWS], inner * 1000.0, atol=1e-9)
    assert np.isnan(fits[0].landmarks[:17]).all()  # the jaw line is not in the file
    np.testing.assert_allclose(fits[1].landmarks, full)
    assert not hasattr(fits[2], "landmarks")


def test_tracking_view_greys_vertices_outside_the_fit(tmp_path):
    fits, faces = frame_fits(2)
    result = TrackingResult(fits, ["jawOpen", "smile", "blink"], faces, TrackOptions(), 1.0)
    mask = np.ones(len(fits[0].vertices), dtype=bool)
    mask[:100] = False
    result.candidates = mask  # what the tracker fits; masked regions carry no data
    page = write_tracking_report(result, tmp_path).read_text(encoding="utf-8")
    colour = decode(viewer_data(page)["items"][1][0]["c"])
    assert np.isnan(colour[:100]).all() and np.isfinite(colour[100:]).mean() > 0.9
