"""The picture helpers: colour bars, montages, PNG files."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib
import numpy as np
import pytest
from PIL import Image

from facefit.errors import InvalidInputError
from facefit.render import colorbar, hstack_images, png_bytes, save_png


def test_colorbar_runs_through_the_colormap_bottom_to_top():
    bar = colorbar(0.0, 5.0, cmap="viridis", label="distance to scan (mm)", height=300)
    assert bar.shape == (300, 110, 3) and bar.dtype == np.uint8
    column = bar[:, 22].astype(int)  # through the middle of the bar (axes at 10-30 % width)
    inside = np.flatnonzero((column != 255).any(axis=1))
    body = inside[3:-3]  # skip the black frame and its antialiased edge
    assert len(body) > 200
    t = (inside[-1] - body + 0.5) / (inside[-1] - inside[0] + 1)
    expected = np.rint(matplotlib.colormaps["viridis"](t)[:, :3] * 255)
    # The bar is drawn from 256 discrete levels resampled to ~250 rows, and viridis changes
    # by up to ~3 levels per row: allow 6.
    np.testing.assert_allclose(column[body], expected, atol=6)
    with pytest.raises(InvalidInputError):
        colorbar(1.0, 1.0)


def test_hstack_centres_vertically_and_pads():
    a = np.zeros((10, 4, 3), np.uint8)
    b = np.full((6, 3, 3), 100, np.uint8)
    out = hstack_images([a, b], pad=2, background=(255, 0, 0))
    assert out.shape == (10, 9, 3)
    np.testing.assert_array_equal(out[:, 4:6], np.broadcast_to([255, 0, 0], (10, 2, 3)))
    assert (out[2:8, 6:] == 100).all() and (out[:2, 6:] == [255, 0, 0]).all()


def test_png_round_trip_and_atomic_save(tmp_path: Path, monkeypatch):
    image = np.random.default_rng(0).integers(0, 256, (17, 23, 3), dtype=np.uint8)
    decoded = np.asarray(Image.open(io.BytesIO(png_bytes(image))))
    np.testing.assert_array_equal(decoded, image)
    target = tmp_path / "sub" / "picture.png"
    save_png(image, target)
    np.testing.assert_array_equal(np.asarray(Image.open(target)), image)

    before = target.read_bytes()

    def fail_halfway(self, data):
        with open(self, "wb") as stream:
            stream.write(data[: len(data) // 2])
        raise OSError("disk full")

    monkeypatch.setattr(Path, "write_bytes", fail_halfway)
    with pytest.raises(OSError, match="disk full"):
        save_png(image[::-1].copy(), target)
    assert target.read_bytes() == before
    assert sorted(p.name for p in target.parent.iterdir()) == ["picture.png"]
    with pytest.raises(InvalidInputError):
        png_bytes(image.astype(np.float32))
