"""Distance summaries and fit ↔ scan distances (mm)."""

from __future__ import annotations

import numpy as np
import pytest

from facefit.fitting.metrics import distance_summary, points_to_surface, surface_distance_stats
from facefit.geometry.scan import Scan


def test_distance_summary_numbers():
    d = np.array([3.0, 4.0, np.nan, 0.0, 5.0, np.inf])
    s = distance_summary(d)
    assert s["count"] == 4  # NaN and inf (not comparable) are left out
    assert s["rms"] == pytest.approx(np.sqrt((9 + 16 + 0 + 25) / 4))
    assert s["median"] == pytest.approx(3.5)
    assert s["p95"] == pytest.approx(np.percentile([0.0, 3.0, 4.0, 5.0], 95))
    empty = distance_summary(np.array([np.nan]))
    assert empty["count"] == 0 and np.isnan(empty["rms"])


def grid(n: int = 15, spacing: float = 5.0):
    x, y = np.meshgrid(np.arange(n) * spacing, np.arange(n) * spacing)
    v = np.c_[x.ravel(), y.ravel(), np.zeros(n * n)]
    ids = np.arange(n * n).reshape(n, n)
    a, b = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel()
    c, d = ids[1:, 1:].ravel(), ids[1:, :-1].ravel()
    interior = np.zeros((n, n), bool)
    interior[1:-1, 1:-1] = True
    return v, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]), interior.ravel()


def test_points_to_surface_is_point_to_triangle():
    v, f, _ = grid()
    points = np.array([[10.0, 10.0, 0.7], [2.0, 3.0, -1.5], [-3.0, 0.0, 4.0]])
    # The third point is beyond the x = 0 edge: its distance is to the edge, not the plane.
    np.testing.assert_allclose(points_to_surface(points, v, f), [0.7, 1.5, 5.0], atol=1e-12)


def test_surface_distance_stats_of_a_shifted_copy():
    v, f, interior = grid()
    scan = Scan.from_arrays(v, f)
    shift = 0.7
    fit = v + np.array([0.0, 0.0, shift])
    mask = np.ones(len(v), bool)
    mask[:5] = False  # masked fit vertices are not compared
    stats = surface_distance_stats(scan, fit, f, mask)
    for side in ("scan_to_fit", "fit_to_scan"):
        assert stats[side]["rms"] == pytest.approx(shift, abs=1e-9)
        assert stats[side]["median"] == pytest.approx(shift, abs=1e-9)
        assert stats[side]["p95"] == pytest.approx(shift, abs=1e-9)
    # Only pairs away from the borders count: the rim vertices' closest points lie on the
    # other mesh's border, so exactly the interior vertices (unmasked, for the fit) remain.
    assert stats["scan_to_fit"]["count"] == int(interior.sum())
    assert stats["fit_to_scan"]["count"] == int((interior & mask).sum())
