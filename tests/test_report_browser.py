"""The HTML reports in a real browser: headless Chromium opens each from ``file://``.

For the reports of ``facefit demo`` (personalisation) and ``facefit track``: every plotly
figure is drawn, the 3D view gets its WebGL canvas and shows the colour-mapped mesh (not a
blank canvas), switching the scan or frame in the picker redraws it, and no console error
or uncaught exception occurs on the way.

Skips when no Chromium is installed (Debian: ``apt-get install chromium``); CI installs it
and sets ``FACEFIT_REQUIRE_BROWSER=1``, which turns the skip into a failure.
"""

from __future__ import annotations

import io
import os
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
from _browser import REPORT_READY, Browser, find_chromium
from PIL import Image
from typer.testing import CliRunner

from facefit.cli import app

runner = CliRunner()
EXAMPLES = Path(str(files("facefit") / "examples"))


@pytest.fixture(scope="module")
def chromium() -> str:
    executable = find_chromium()
    if executable is None:
        message = "chromium not found (apt-get install chromium, or set FACEFIT_CHROMIUM)"
        if os.environ.get("FACEFIT_REQUIRE_BROWSER"):
            pytest.fail(message)
        pytest.skip(message)
    return executable


@pytest.fixture(scope="module")
def reports(tmp_path_factory, chromium) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("reports")
    demo = root / "demo"
    result = runner.invoke(app, ["demo", "-o", str(demo), "--quick"])
    assert result.exit_code == 0, result.output
    track = root / "track"
    result = runner.invoke(app, ["track", *(str(p) for p in sorted(EXAMPLES.glob("*.ply"))),
                                 "--model", str(demo / "personalized.npz"), "-o", str(track)])
    assert result.exit_code == 0, result.output
    return {"personalisation": demo / "report.html", "tracking": track / "report.html"}


def coloured_fraction(png: bytes) -> float:
    """Share of pixels in colour-map colours: saturated, unlike white, grey and black."""
    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    spread = rgb.max(axis=2) - rgb.min(axis=2)
    return float(np.mean(spread > 40))


@pytest.mark.parametrize("kind", ["personalisation", "tracking"])
def test_report_renders_in_chromium(reports, chromium, kind, tmp_path):
    with Browser(chromium) as browser:
        browser.open(reports[kind].as_uri())
        browser.wait_for(REPORT_READY)
        browser.next_frames()
        scenes = 2 if kind == "personalisation" else 1
        assert browser.evaluate("document.querySelectorAll('#view3d .gl-container canvas')"
                                ".length") >= 1
        assert browser.evaluate("Object.keys(document.getElementById('view3d')._fullLayout)"
                                ".filter(k => /^scene\\d*$/.test(k)).length") == scenes
        first = browser.screenshot("#view3d")
        (tmp_path / f"{kind}.png").write_bytes(first)
        # the mesh in YlOrRd covers a good part of the view (measured: 9-15 %); a blank
        # or all-grey canvas has none, the colour bar alone ~1 %
        assert coloured_fraction(first) > 0.03, tmp_path / f"{kind}.png"

        # another scan / frame from the picker: the view redraws with its data
        first_x = "Array.from(document.getElementById('view3d')._fullData[0].x.slice(0, 3))"
        before = browser.evaluate(first_x)
        browser.evaluate("(() => { const s = document.getElementById('view3d-pick');"
                         " s.value = String(s.options.length - 1);"
                         " s.dispatchEvent(new Event('change')); return true; })()")
        browser.next_frames()
        after = browser.evaluate(first_x)
        assert before != after
        assert coloured_fraction(browser.screenshot("#view3d")) > 0.03
        # and back to the first, which the page kept from the figure itself
        browser.evaluate("(() => { const s = document.getElementById('view3d-pick');"
                         " s.value = '0'; s.dispatchEvent(new Event('change')); return true; })()")
        browser.next_frames()
        assert browser.evaluate(first_x) == before
        assert coloured_fraction(browser.screenshot("#view3d")) > 0.03
        # the scan points start hidden; the legend shows them
        hidden = browser.evaluate("document.getElementById('view3d').data[1].visible")
        assert hidden == "legendonly"
        assert browser.errors() == []
