"""HTML reports: structure, escaping, embedded pictures, number formatting, atomic writes."""

from __future__ import annotations

import base64
import io
from html.parser import HTMLParser
from pathlib import Path

import matplotlib
import numpy as np
import pytest
import trimesh
from PIL import Image

from facefit.errors import InvalidInputError
from facefit.output.html import (
    ReportImage,
    ReportSection,
    error_heatmap,
    format_value,
    write_html_report,
)
from facefit.render import png_bytes


class ReportParser(HTMLParser):
    """Collects what a reader would see: tags met, text per tag, images and table cells."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.tags: list[str] = []
        self.stack: list[str] = []
        self.text: dict[str, list[str]] = {}
        self.images: list[dict[str, str]] = []
        self.cells: list[str] = []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img":
            self.images.append(dict(attrs))
        elif tag not in ("meta", "br"):
            self.stack.append(tag)

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, (self.stack, tag)
        self.stack.pop()

    def handle_data(self, data):
        if self.stack and data.strip():
            self.text.setdefault(self.stack[-1], []).append(data)
            if self.stack[-1] in ("td", "th"):
                self.cells.append(data)


def parse(path: Path) -> ReportParser:
    parser = ReportParser()
    parser.feed(path.read_text(encoding="utf-8"))
    parser.close()
    assert parser.stack == []  # every element closed
    return parser


def sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=80.0)
    return np.asarray(m.vertices), np.asarray(m.faces)


def picture(width: int, height: int, value: int) -> np.ndarray:
    return np.full((height, width, 3), value, dtype=np.uint8)


@pytest.mark.parametrize(("value", "text"), [
    (1.23456, "1.23"),
    (0.312345, "0.312"),
    (12.3456, "12.3"),
    (1234.5678, "1235"),
    (0.0012345, "0.00123"),
    (0.00001234, "1.23e-05"),
    (-0.45678, "-0.457"),
    (0.0, "0"),
    (12, "12"),
    (np.int64(7), "7"),
    (np.float32(2.5), "2.50"),
    (float("nan"), "–"),
    (True, "yes"),
    ("p95", "p95"),
])
def test_format_value(value, text):
    assert format_value(value) == text


def test_report_structure_escaping_and_embedded_images(tmp_path: Path):
    title = 'Fit of <script>alert("x")</script> & co'
    front = ReportImage(caption="generic <fit> & more", png=png_bytes(picture(40, 30, 10)))
    side = ReportImage(caption="personalised", png=png_bytes(picture(25, 50, 200)))
    sections = [
        ReportSection(
            title="neutral <scan>",
            metrics={"generic": {"RMS (mm)": 1.23456, "p95 (mm)": 3.0},
                     "personalised": {"RMS (mm)": 0.312345, "note": "<ok>"}},
            images=[front, side],
            notes="First paragraph <b>.\n\nSecond & last.",
        ),
        ReportSection(title="smile", metrics={}, images=[]),
    ]
    summary = [{"scan": "neutral", "RMS (mm)": 0.0012345, "iterations": 12},
               {"scan": "smile", "time (s)": 123.456}]
    path = tmp_path / "out" / "report.html"
    write_html_report(path, title=title, summary=summary, sections=sections,
                      footer="facefit <0.1>")
    page = path.read_text(encoding="utf-8")
    assert "<script>" not in page and "src=\"http" not in page
    parsed = parse(path)
    assert "script" not in parsed.tags and "b" not in parsed.tags
    assert parsed.text["title"] == [title]
    assert parsed.text["h1"] == [title]
    assert parsed.text["h2"] == ["neutral <scan>", "smile"]
    assert parsed.text["figcaption"] == ["generic <fit> & more", "personalised"]
    assert parsed.text["p"] == ["First paragraph <b>.", "Second & last."]
    assert parsed.text["footer"] == ["facefit <0.1>"]
    # Summary columns in order of first appearance; missing cells are empty.
    assert parsed.cells[:4] == ["scan", "RMS (mm)", "iterations", "time (s)"]
    assert parsed.cells[4:7] == ["neutral", "0.00123", "12"]
    assert parsed.cells[7:9] == ["smile", "123"]
    for expected in ("1.23", "3.00", "0.312", "<ok>", "generic", "personalised"):
        assert expected in parsed.cells
    assert parsed.tags.count("table") == 2  # summary + one metrics table (smile has none)

    assert len(parsed.images) == 2
    for attrs, array in zip(parsed.images, (picture(40, 30, 10), picture(25, 50, 200)),
                            strict=True):
        prefix = "data:image/png;base64,"
        assert attrs["src"].startswith(prefix)
        decoded = Image.open(io.BytesIO(base64.b64decode(attrs["src"][len(prefix):])))
        assert decoded.size == (array.shape[1], array.shape[0])
        assert (int(attrs["width"]), int(attrs["height"])) == decoded.size
        np.testing.assert_array_equal(np.asarray(decoded), array)


def test_failed_report_leaves_the_old_file_and_no_debris(tmp_path: Path, monkeypatch):
    path = tmp_path / "report.html"
    write_html_report(path, title="old", summary=[], sections=[])
    before = path.read_bytes()

    broken = ReportSection("scan", images=[ReportImage("x", b"not a png")])
    with pytest.raises(InvalidInputError, match="not a PNG"):
        write_html_report(path, title="new", summary=[], sections=[broken])
    assert path.read_bytes() == before

    def fail_halfway(self, text, encoding=None):
        with open(self, "w", encoding=encoding) as stream:
            stream.write(text[: len(text) // 2])
        raise OSError("disk full")

    monkeypatch.setattr(Path, "write_text", fail_halfway)
    with pytest.raises(OSError, match="disk full"):
        write_html_report(path, title="new", summary=[{"a": 1}], sections=[])
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["report.html"]


@pytest.mark.parametrize("kwargs", [
    {"summary": [["not", "a", "mapping"]]},
    {"sections": ["not a section"]},
    {"sections": [ReportSection("s", metrics={"row": 3.0})]},
])
def test_bad_report_arguments(tmp_path: Path, kwargs):
    args = {"title": "t", "summary": [], "sections": [], **kwargs}
    with pytest.raises(InvalidInputError):
        write_html_report(tmp_path / "r.html", **args)
    assert not (tmp_path / "r.html").exists()


def test_error_heatmap_layout_colours_and_no_data():
    v, f = sphere()
    errors = np.full(len(v), 5.0)  # above vmax: every vertex gets the top colour
    errors[v[:, 1] > 40.0] = np.nan  # no data on the top cap
    size = 120
    image = error_heatmap(v, f, errors, vmax_mm=2.0, title="generic", size=size,
                          cmap="viridis")
    assert image.caption == "generic"
    pixels = np.asarray(Image.open(io.BytesIO(image.png)).convert("RGB")).astype(float)
    # Three views, the colour bar (110 px) and three 8 px gaps.
    assert pixels.shape == (size, 3 * size + 110 + 3 * 8, 3)
    front = pixels[:, :size]
    # The cap is grey (equal channels); the rest has viridis' top colour, dimmed by shading,
    # which scales all channels alike: compare chromaticity (channel ratios, 2 % for rounding).
    top, middle = front[15, size // 2], front[size // 2, size // 2]
    assert np.ptp(top) <= 1 and top[0] < 250
    expected = np.asarray(matplotlib.colormaps["viridis"](1.0)[:3])
    np.testing.assert_allclose(middle / middle.sum(), expected / expected.sum(), atol=0.02)
    assert (pixels[0, 0] == 255).all()


def test_error_heatmap_labels_its_colour_bar_as_asked():
    v, f = sphere()
    errors = np.zeros(len(v))
    pictures = [np.asarray(Image.open(io.BytesIO(error_heatmap(
        v, f, errors, vmax_mm=1.0, title="t", size=100, views=("front",), **kwargs).png)))
        for kwargs in ({}, {"label": "distance from the true vertex (mm)"})]
    # the same view, a differently lettered bar
    assert pictures[0].shape == pictures[1].shape
    np.testing.assert_array_equal(pictures[0][:, :100], pictures[1][:, :100])
    assert (pictures[0][:, 108:] != pictures[1][:, 108:]).any()


def test_error_heatmap_views_share_one_scale():
    v, f = sphere()
    v = v * [1.0, 1.0, 0.5]  # flat in depth: the side views are half as wide as the front
    image = error_heatmap(v, f, np.zeros(len(v)), vmax_mm=1.0, title="t", size=100)
    pixels = np.asarray(Image.open(io.BytesIO(image.png)).convert("RGB"))
    covered = (pixels != 255).any(axis=2)
    front_width = covered[:, :100].any(axis=0).sum()
    side_width = covered[:, 108:208].any(axis=0).sum()
    assert front_width == pytest.approx(90, abs=1)
    assert side_width == pytest.approx(45, abs=2)


@pytest.mark.parametrize("kwargs", [{"vmax_mm": 0.0}, {"vmax_mm": float("nan")},
                                    {"views": ()}, {"errors": np.zeros(3)}])
def test_error_heatmap_rejects_bad_arguments(kwargs):
    v, f = sphere()
    args = {"errors": np.zeros(len(v)), "vmax_mm": 1.0, "title": "t", **kwargs}
    with pytest.raises(InvalidInputError):
        error_heatmap(v, f, args.pop("errors"), **args)
