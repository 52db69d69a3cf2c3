"""The personalisation report's pictures (facefit.output.personalization_report)."""

from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import trimesh
from PIL import Image

from facefit.output.personalization_report import scan_heatmaps


def _result(count: int):
    """A stand-in for a PersonalizationResult: ``count`` fits of a sphere, each with its
    own error field (what scan_heatmaps reads of a result)."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.faces)
    fits = [SimpleNamespace(name=f"scan{k}", generic_vertices=v, personalized_vertices=v,
                            generic_errors=np.abs(v[:, 0]) / 25.0 * (k + 1),
                            personalized_errors=np.abs(v[:, 1]) / 50.0 * (k + 1))
            for k in range(count)]
    faces = SimpleNamespace(faces=f)
    return SimpleNamespace(fits=fits, model=faces, identity_model=faces)


def test_heatmaps_from_workers_are_those_of_one_process_in_scan_order():
    result = _result(3)
    serial = scan_heatmaps(result, jobs=1)
    forked = scan_heatmaps(result, jobs=2)
    assert [[i.caption for i in pair] for pair in forked] == [
        [f"scan{k}: generic (pass 1)", f"scan{k}: personalised (pass 2)"] for k in range(3)]
    for a, b in zip(serial, forked, strict=True):
        assert [i.png for i in a] == [i.png for i in b]
    # the scans differ (their errors grow with k), so the order is checked, not assumed
    first, last = (np.asarray(Image.open(io.BytesIO(forked[k][0].png))) for k in (0, 2))
    assert first.shape == last.shape and not np.array_equal(first, last)
