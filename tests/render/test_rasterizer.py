"""Pixel facts of the software renderer: coverage, shading, colours, depth, points."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest
from _render_helpers import GREY, HEADLIGHT, grid, rgb8, square, unit_sphere

from facefit.errors import InvalidInputError
from facefit.render import rasterizer, render, render_mesh


def test_background_fills_the_corners_and_image_is_uint8():
    v, f = unit_sphere(3)
    background = (0.2, 0.4, 0.6)
    image = render_mesh(v, f, background=background, width=200, height=150)
    assert image.shape == (150, 200, 3) and image.dtype == np.uint8
    for corner in (image[0, 0], image[0, -1], image[-1, 0], image[-1, -1]):
        np.testing.assert_array_equal(corner, rgb8(background))


@pytest.mark.parametrize("view", ["front", "top", (35.0, -20.0)])
def test_sphere_silhouette_area_is_pi_r_squared(view):
    v, f = unit_sphere(5)
    result = render(v, f, view=view, width=480, height=400)
    radius_px = result.camera.pixels_per_unit  # unit sphere
    expected = np.pi * radius_px**2
    # An inscribed icosphere of 20k triangles loses ~0.03 % of the disc and pixel quantisation
    # along a ~1200 px boundary adds well under 0.1 %; 1 % would catch any real fault.
    assert result.mask.sum() == pytest.approx(expected, rel=0.01)
    # No holes: every pixel centre 1.5 px inside the disc is covered.
    h, w = result.mask.shape
    y, x = np.mgrid[:h, :w] + 0.5
    cx, cy = result.camera.project(np.zeros((1, 3)))[0][0]
    inner = np.hypot(x - cx, y - cy) < radius_px - 1.5
    assert result.mask[inner].all()
    # The fitted camera leaves the 5 % margin: the disc spans 90 % of the shorter side
    # (up to the polygon's projected extent, within 0.1 % of the sphere's diameter).
    assert 2 * radius_px == pytest.approx(0.9 * 400, rel=1e-3)


def test_front_facing_triangle_is_lit_brighter_than_an_oblique_one():
    tilt = np.radians(60.0)
    front = np.array([[-2.0, 0, 0], [-1.0, 0, 0], [-1.5, 1, 0]])
    # The same triangle rotated 60 degrees about +Y: its normal is (sin 60, 0, cos 60).
    oblique = np.array([[1.0, 0, 0], [1.0 + np.cos(tilt), 0, -np.sin(tilt)],
                        [1.0 + 0.5 * np.cos(tilt), 1, -0.5 * np.sin(tilt)]])
    v = np.concatenate([front, oblique])
    f = np.array([[0, 1, 2], [3, 4, 5]])
    for smooth in (True, False):
        result = render(v, f, color=GREY, light=HEADLIGHT, ambient=0.3, smooth=smooth)
        lit = result.image[result.face_index == 0].astype(float)
        grazing = result.image[result.face_index == 1].astype(float)
        assert len(lit) > 100 and len(grazing) > 100
        # Lambert: ambient + (1 - ambient) cos(angle) -> 1.0 and 0.3 + 0.7 * 0.5 = 0.65,
        # exact up to uint8 rounding (1 level).
        np.testing.assert_allclose(lit, 0.8 * 255 * 1.0, atol=1.0)
        np.testing.assert_allclose(grazing, 0.8 * 255 * 0.65, atol=1.0)


def test_default_light_shades_a_sphere_from_the_upper_left():
    v, f = unit_sphere(4)
    image = render_mesh(v, f, width=200, height=200).astype(float).mean(axis=2)
    upper_left, lower_right = image[60, 60], image[140, 140]
    assert upper_left > lower_right + 40


def test_scalars_map_to_the_colormap_ends_and_nan_is_grey():
    v1, f1 = square(-3, -1, 0, 2)
    v2, f2 = square(-1, 1, 0, 2)
    v3, f3 = square(1, 3, 0, 2)
    v = np.concatenate([v1, v2, v3])
    f = np.concatenate([f1, f2 + 4, f3 + 8])
    # Below vmin, above vmax (both clipped) and no data.
    scalars = np.concatenate([np.full(4, -5.0), np.full(4, 17.0), np.full(4, np.nan)])
    nan_color = (0.5, 0.6, 0.7)
    for cmap in ("magma", "viridis"):
        result = render(v, f, scalars=scalars, vmin=2.0, vmax=10.0, cmap=cmap,
                        nan_color=nan_color, light=HEADLIGHT, width=300, height=100)
        colormap = matplotlib.colormaps[cmap]
        row = result.image[50]
        np.testing.assert_allclose(row[50], rgb8(colormap(0.0)), atol=1)
        np.testing.assert_allclose(row[150], rgb8(colormap(1.0)), atol=1)
        np.testing.assert_allclose(row[250], rgb8(nan_color), atol=1)


def test_scalars_are_interpolated_linearly_across_a_triangle():
    v, f = square(0, 1, 0, 1)
    scalars = v[:, 0]  # 0 on the left edge, 1 on the right
    result = render(v, f, scalars=scalars, vmin=0.0, vmax=1.0, cmap="gray",
                    light=HEADLIGHT, width=200, height=200)
    # "gray" maps t to (t, t, t); pixel centres sample x linearly between the margins.
    row = result.image[100, :, 0].astype(float)
    cols = np.flatnonzero(result.mask[100])
    x = (cols + 0.5 - 100) / result.camera.pixels_per_unit + 0.5
    np.testing.assert_allclose(row[cols], 255 * x, atol=1.0)


def test_nearer_surface_wins_whatever_the_triangle_order():
    far_v, far_f = square(-1, 1, -1, 1, z=0.0)
    near_v, near_f = square(-0.5, 0.5, -0.5, 0.5, z=0.2)
    v = np.concatenate([far_v, near_v])
    scalars = np.array([0, 0, 0, 0, 1, 1, 1, 1], float)
    for f in (np.concatenate([far_f, near_f + 4]), np.concatenate([near_f + 4, far_f])):
        result = render(v, f, scalars=scalars, cmap="gray", vmin=0, vmax=1, light=HEADLIGHT,
                        width=100, height=100)
        assert (result.image[50, 50] == 255).all()  # near square, white
        assert (result.image[50, 10] == 0).all()  # far square, black
        # Front view: depth grows away from the viewer (-Z), relative to the bounds centre.
        assert result.depth[50, 50] == pytest.approx(-0.1, abs=1e-9)
        assert result.depth[50, 10] == pytest.approx(0.1, abs=1e-9)
        assert np.isinf(result.depth[0, 0]) and result.face_index[0, 0] == -1


def test_points_behind_the_surface_are_not_drawn():
    v, f = square(-1, 1, -1, 1)
    green = (0.0, 1.0, 0.0)
    points = np.array([[-0.5, 0.0, -0.3],  # behind the square
                       [0.5, 0.0, 0.3],  # in front of it
                       [0.0, 0.5, 0.0]])  # on it
    for view, hidden in (("front", 0), ("back", 1)):
        result = render(v, f, points=points, point_color=green, view=view, width=200,
                        height=200)
        xy, _ = result.camera.project(points)
        for i, (x, y) in enumerate(np.floor(xy).astype(int)):
            pixel = result.image[y, x]
            is_green = pixel[1] == 255 and pixel[0] == 0 and pixel[2] == 0
            assert is_green == (i != hidden), (view, i, pixel)


def test_points_on_a_steep_surface_are_drawn_and_points_just_behind_are_not():
    v, f = unit_sphere(5)
    # Near the rim on the visible side (azimuth 80 deg) and just beyond it (100 deg), at
    # different heights so that their dots do not overlap.
    azimuth = np.radians([80.0, 100.0])
    height = np.array([0.3, -0.3])
    ring = np.sqrt(1 - height**2)
    points = np.stack([ring * np.sin(azimuth), height, ring * np.cos(azimuth)], axis=1)
    result = render(v, f, points=points, point_color=(0, 1, 0), point_radius=1,
                    color=(0.8, 0.2, 0.2), width=300, height=300)
    xy, _ = result.camera.project(points)
    (x0, y0), (x1, y1) = np.floor(xy).astype(int)
    assert result.mask[y1, x1]  # the hidden point projects inside the silhouette
    assert tuple(result.image[y0, x0]) == (0, 255, 0)
    assert tuple(result.image[y1, x1]) != (0, 255, 0)


def test_a_dense_grid_renders_without_holes():
    for wave, view in ((0.0, "front"), (0.15, "front"), (0.0, (35.0, 25.0))):
        v, f = grid(100, wave)
        mask = render(v, f, view=view, width=480, height=480).mask
        # The silhouette of a (nearly) flat square is convex: every row and column of it must
        # be one unbroken run of covered pixels.
        for lines in (mask, mask.T):
            filled = lines.any(axis=1)
            first = np.argmax(lines, axis=1)
            last = lines.shape[1] - 1 - np.argmax(lines[:, ::-1], axis=1)
            runs = lines.sum(axis=1)
            np.testing.assert_array_equal(runs[filled], (last - first + 1)[filled])
        assert mask.mean() > 0.3


def test_large_mesh_matches_a_coarse_one():
    v, f = unit_sphere(7)  # 330k triangles, most smaller than a pixel
    coarse_v, coarse_f = unit_sphere(5)
    fine = render(v, f, width=300, height=300).mask
    coarse = render(coarse_v, coarse_f, width=300, height=300).mask
    assert (fine != coarse).sum() < 0.002 * fine.sum()


def test_chunked_rasterisation_matches_one_pass(monkeypatch):
    v, f = unit_sphere(3)
    one_pass = render(v, f, scalars=v[:, 0], view=(20.0, 30.0), width=160, height=120)
    # 50 candidates per chunk splits every size group into many chunks with odd seams.
    monkeypatch.setattr(rasterizer, "_CHUNK_CANDIDATES", 50)
    chunked = render(v, f, scalars=v[:, 0], view=(20.0, 30.0), width=160, height=120)
    np.testing.assert_array_equal(chunked.face_index, one_pass.face_index)
    np.testing.assert_array_equal(chunked.image, one_pass.image)


def test_empty_face_list_gives_background_only():
    v, _ = square(0, 1, 0, 1)
    result = render(v, np.zeros((0, 3), int), width=20, height=10)
    assert (result.image == 255).all() and not result.mask.any()


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"faces": [[0, 1, 5]]}, "face indices"),
    ({"view": "sideways"}, "unknown view"),
    ({"cmap": "no-such-map", "scalars": np.zeros(4)}, "colormap"),
    ({"scalars": np.zeros(3)}, "scalars"),
    ({"color": (1.0, 2.0, 0.0)}, "color"),
    ({"width": 0}, "width"),
    ({"points": np.zeros((2, 2))}, "points"),
    ({"vertices": np.full((4, 3), np.nan)}, "NaN"),
])
def test_bad_arguments_raise_invalid_input(kwargs, message):
    v, f = square(0, 1, 0, 1)
    args = {"vertices": v, "faces": f, **kwargs}
    with pytest.raises(InvalidInputError, match=message):
        render(args.pop("vertices"), args.pop("faces"), **args)
