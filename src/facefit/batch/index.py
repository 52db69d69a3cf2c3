"""The batch files of ``OUT`` beside the person folders: ``batch.json``, ``batch.csv``,
``index.html`` and ``thumbnails/``, and ``OUT``'s manifest of them."""

from __future__ import annotations

import base64
import csv
import datetime
import html
import io
import json
import re
from pathlib import Path
from urllib.parse import quote

from facefit._atomic import _write_manifest, atomic_path, read_manifest
from facefit.batch.manifest import BATCH_CSV, BATCH_JSON, INDEX_HTML, THUMBNAILS

#: Columns of ``batch.csv`` (and keys of each row ``personalize_many`` returns).
TABLE_COLUMNS = ("person", "status", "error", "seconds", "cpu_seconds", "attempts", "scans",
                 "generic_rms_mm", "personalized_rms_mm", "personalized_median_mm",
                 "worst_scan", "worst_personalized_rms_mm", "warnings", "peak_rss_mb",
                 "worker")
#: Width (pixels) of the thumbnails in ``index.html``.
THUMBNAIL_WIDTH = 480


_DATA_URI = re.compile(rb'src="data:image/png;base64,([A-Za-z0-9+/=]+)"')


def write_thumbnail(report_html: Path, target: Path, *, width: int = THUMBNAIL_WIDTH) -> bool:
    """Write a small PNG of the first scan's personalised heat map of ``report_html``.

    The report embeds its heat maps (generic, then personalised per scan) as PNG data URIs;
    the second one (or the first, when there is one) is scaled to ``width`` pixels.

    Returns
    -------
    bool
        Whether a thumbnail was written.
    """
    from PIL import Image

    try:
        with report_html.open("rb") as handle:
            text = handle.read()
    except OSError:
        return False
    found = _DATA_URI.findall(text, 0)[:2]
    if not found:
        return False
    try:
        image = Image.open(io.BytesIO(base64.b64decode(found[-1])))
        image.load()
    except (OSError, ValueError):
        return False
    height = max(1, round(image.height * width / max(image.width, 1)))
    image = image.convert("RGB").resize((width, height), Image.Resampling.LANCZOS)
    with atomic_path(target) as tmp:
        image.save(tmp, format="PNG", optimize=True)
    return True


def _format_cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def render_index(rows: list[dict], *, title: str, thumbnails: set[str]) -> str:
    """``index.html``: one row per person, linking its report, with its thumbnail."""
    head = ("person", "status", "scans", "generic RMS (mm)", "personalised RMS (mm)",
            "worst scan", "warnings", "time (s)", "error")
    cells = []
    for row in rows:
        name = row["person"]
        link = f"{quote(name)}/report.html"
        has_report = row["status"] in ("done", "skipped")
        label = html.escape(name)
        picture = ""
        if name in thumbnails:
            picture = (f'<a href="{link}"><img src="{THUMBNAILS}/{quote(name)}.png" '
                       f'width="{THUMBNAIL_WIDTH // 2}" alt="heat map of {label}"></a>')
        person = f'<a href="{link}">{label}</a>' if has_report else label
        worst = (f"{html.escape(str(row['worst_scan']))} "
                 f"({_format_cell(row['worst_personalized_rms_mm'])})"
                 if row.get("worst_scan") else "")
        values = [person, html.escape(row["status"]), _format_cell(row.get("scans")),
                  _format_cell(row.get("generic_rms_mm")),
                  _format_cell(row.get("personalized_rms_mm")), worst,
                  _format_cell(row.get("warnings")), _format_cell(row.get("seconds")),
                  html.escape(row.get("error") or "")]
        cells.append(f'<tr class="{html.escape(row["status"])}"><td>{picture}</td>'
                     + "".join(f"<td>{v}</td>" for v in values) + "</tr>")
    counts = status_counts(rows)
    summary = ", ".join(f"{v} {k}" for k, v in counts.items() if v)
    return (
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\">"
        f"<title>{html.escape(title)}</title><style>"
        "body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse}"
        "td,th{border:1px solid #ccc;padding:4px 8px;vertical-align:middle}"
        "tr.failed td{background:#fdd}tr.pending td,tr.interrupted td{color:#888}"
        "</style></head><body>"
        f"<h1>{html.escape(title)}</h1><p>{len(rows)} people: {html.escape(summary)}. "
        f"Per person: <a href=\"{BATCH_CSV}\">{BATCH_CSV}</a>, "
        f"<a href=\"{BATCH_JSON}\">{BATCH_JSON}</a>. Thumbnails: the first scan's "
        "personalised fit, coloured by its distance to the scan.</p>"
        "<table><tr><th></th>" + "".join(f"<th>{h}</th>" for h in head) + "</tr>"
        + "\n".join(cells) + "</table></body></html>\n")


def status_counts(rows: list[dict]) -> dict[str, int]:
    counts = {"done": 0, "skipped": 0, "failed": 0, "pending": 0, "interrupted": 0}
    for row in rows:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    return counts


def _write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


class BatchFolder:
    """``OUT``: its manifest and the batch files beside the person folders."""

    def __init__(self, out: Path, header: dict):
        self.out = out
        self.header = header
        self.thumbnails: set[str] = set()
        old = read_manifest(out) or {"files": [], "dirs": []}
        self.files = set(old["files"])
        self.dirs = set(old["dirs"])

    def record(self, *, files=(), dirs=()) -> None:
        self.files.update(files)
        self.dirs.update(dirs)
        _write_manifest(self.out, sorted(self.files), sorted(self.dirs))

    def thumbnail(self, name: str) -> None:
        """Make ``thumbnails/<name>.png`` here from the person's report."""
        target = self.out / THUMBNAILS / f"{name}.png"
        if write_thumbnail(self.out / name / "report.html", target):
            self.add_thumbnail(name)

    def add_thumbnail(self, name: str) -> None:
        """Record ``thumbnails/<name>.png`` (written by a worker) and show it."""
        self.thumbnails.add(name)
        self.record(files=[f"{THUMBNAILS}/{name}.png"], dirs=[THUMBNAILS])

    def write(self, rows: list[dict], *, finished: bool) -> None:
        data = dict(self.header, counts=status_counts(rows), finished=finished,
                    updated=now(), people=rows)
        _write_text(self.out / BATCH_JSON, json.dumps(data, indent=1))
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=TABLE_COLUMNS, extrasaction="ignore",
                                lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _format_csv(row.get(k)) for k in TABLE_COLUMNS})
        _write_text(self.out / BATCH_CSV, buffer.getvalue())
        source = self.header["manifest"] or f"{len(rows)} people"
        _write_text(self.out / INDEX_HTML, render_index(
            rows, title=f"facefit batch: {source}", thumbnails=self.thumbnails))


def _format_csv(value) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")

