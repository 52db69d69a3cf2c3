"""Pixel facts of the cameras: named views, framing, shared scales."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh
from _render_helpers import square

from facefit.render import camera_for, render, render_mesh, view_rotation


def test_front_view_puts_the_subjects_left_on_the_image_right():
    # A right triangle whose vertical edge lies at +X.
    v = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0]])
    mask = render(v, [[0, 1, 2]], width=100, height=100).mask
    cols = np.flatnonzero(mask.any(axis=0))
    left_col, right_col = mask[:, cols[0]].sum(), mask[:, cols[-1]].sum()
    assert right_col > 80 and left_col < 5
    # ... and its horizontal edge at -Y (down).
    rows = np.flatnonzero(mask.any(axis=1))
    assert mask[rows[-1]].sum() > 80 and mask[rows[0]].sum() < 5


@pytest.mark.parametrize(("view", "vertices", "full_edge"), [
    # Camera on the subject's left (+X): the face direction (+Z) points to the image left.
    ("left", [[0, 0, 0], [0, 0, 1], [0, 1, 1]], "left"),
    ("right", [[0, 0, 0], [0, 0, 1], [0, 1, 1]], "right"),
    # From above, +Z (the face) is at the bottom and +X stays on the right.
    ("top", [[0, 0, 0], [0, 0, 1], [1, 0, 1]], "bottom-left"),
    ("back", [[0, 0, 0], [1, 0, 0], [1, 1, 0]], "left"),
])
def test_named_views_orient_the_image(view, vertices, full_edge):
    mask = render(np.array(vertices, float), [[0, 1, 2]], view=view, width=100,
                  height=100).mask
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    edges = {"left": mask[:, cols[0]].sum(), "right": mask[:, cols[-1]].sum(),
             "top": mask[rows[0]].sum(), "bottom": mask[rows[-1]].sum()}
    for edge in full_edge.split("-"):
        assert edges[edge] > 80, edges


def test_view_rotation_is_orthonormal_and_matches_names():
    for view in ("front", "left", "right", "top", "bottom", "back", (33.0, 71.0)):
        rotation = view_rotation(view)
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(view_rotation("left"), view_rotation((90.0, 0.0)), atol=1e-12)
    # Rows: image right, image up, towards the viewer.
    np.testing.assert_allclose(view_rotation("front"), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(view_rotation("top")[1], [0, 0, -1], atol=1e-12)


def test_shared_camera_scale_across_views():
    box = trimesh.creation.box(extents=(4.0, 2.0, 1.0))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    cameras = [camera_for(v, view=view, width=100, height=100) for view in ("front", "left")]
    scale = min(c.pixels_per_unit for c in cameras)
    assert scale == pytest.approx(90 / 4)  # the 4-wide front view fills 90 % of the width
    masks = [render(v, f, camera=replace(c, pixels_per_unit=scale)).mask for c in cameras]
    # At 22.5 px per unit: front 4 x 2 units -> 90 x 45 px; left (Z across) 1 x 2 -> 22.5 x 45;
    # a span of n px covers n or n + 1 pixel centres depending on where its ends fall.
    assert masks[0].any(axis=0).sum() in (90, 91) and masks[0].any(axis=1).sum() in (45, 46)
    assert masks[1].any(axis=0).sum() in (22, 23, 24) and masks[1].any(axis=1).sum() in (45, 46)


def test_unreferenced_vertices_do_not_shrink_the_picture():
    v, f = square(0, 1, 0, 1)
    stray = np.concatenate([v, [[100.0, -50.0, 30.0]]])
    np.testing.assert_array_equal(render_mesh(stray, f, width=64, height=64),
                                  render_mesh(v, f, width=64, height=64))
