"""Personalise many people at once on Dask distributed, resumably (``facefit batch``).

One task per person runs :func:`facefit.personalize` on a Dask worker and writes
``OUT/<person>/`` with :func:`facefit.fitting.outputs.write_personalization`, exactly as
``facefit personalize -o OUT/<person>`` does. The client keeps ``OUT/batch.json``,
``OUT/batch.csv`` (one row per person: status, error, time, headline metrics) and
``OUT/index.html`` (every report with a thumbnail, from ``OUT/thumbnails/``) up to date
as people finish.

The manifest is either a CSV with the columns of :data:`MANIFEST_COLUMNS` (one row per
scan; relative paths are relative to the CSV's folder) or a folder of person folders,
each holding that person's scans (files ending in one of
:data:`facefit.fitting.tracking.SCAN_SUFFIXES`) and optionally ``<scan>.lmk68.txt``.

Safety and resumption:

- a person whose folder is complete (its manifest lists ``report.json``, every file it
  lists is there, ``report.json`` is valid and names the same scans, model and options) is
  skipped;
- a person whose task raises records the error and does not stop the others; a task
  whose worker died (killed, out of memory) is resubmitted up to ``retries`` times;
- each person folder is assembled under a temporary name and renamed at the end
  (:func:`facefit._atomic.atomic_path`), so an interrupted batch leaves no half-written
  person folder; the temporary folders of killed workers are removed when the batch ends
  and by the next run;
- ``OUT`` itself is refused by the rules of :func:`facefit._atomic.check_output_folder`
  and lists what facefit wrote there in its ``.facefit-manifest.json``.

Dask is an optional dependency: ``pip install facefit[batch]``.
"""

from __future__ import annotations

import base64
import contextlib
import csv
import dataclasses
import datetime
import functools
import html
import io
import json
import logging
import os
import re
import resource
import socket
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from os import PathLike
from pathlib import Path
from urllib.parse import quote

from facefit._atomic import (
    MANIFEST,
    TEMP_TAG,
    _terminate_as_exception,
    _write_manifest,
    atomic_path,
    check_output_folder,
    read_manifest,
    remove_stale_temporaries,
)
from facefit.errors import FacefitError, FileFormatError, FittingError, InvalidInputError

log = logging.getLogger(__name__)

#: Columns of a CSV manifest, one row per scan; ``person`` and ``scan`` are required.
#: ``landmarks``: that scan's landmark file (empty: none); ``neutral``: the person's neutral
#: scan (a scan path or name, ``auto`` or ``none``: personalize's ``neutral=``) and
#: ``units`` (``auto``, ``mm``, ``cm``, ``m``) hold per person, on any of its rows (rows
#: that give them must agree).
MANIFEST_COLUMNS = ("person", "scan", "landmarks", "neutral", "units")
#: Files the batch writes into ``OUT`` beside the person folders.
BATCH_JSON, BATCH_CSV, INDEX_HTML, THUMBNAILS = ("batch.json", "batch.csv", "index.html",
                                                 "thumbnails")
#: Columns of ``batch.csv`` (and keys of each row ``personalize_many`` returns).
TABLE_COLUMNS = ("person", "status", "error", "seconds", "cpu_seconds", "attempts", "scans",
                 "generic_rms_mm", "personalized_rms_mm", "personalized_median_mm",
                 "worst_scan", "worst_personalized_rms_mm", "warnings", "peak_rss_mb",
                 "worker")
#: Environment of the worker processes of a local cluster: one thread for BLAS, OpenMP
#: (CHOLMOD) and libigl, so that N workers use N cores.
SINGLE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                     "MKL_NUM_THREADS": "1", "IGL_NUM_THREADS": "1"}
#: Width (pixels) of the thumbnails in ``index.html``.
THUMBNAIL_WIDTH = 480
UNITS = ("auto", "mm", "cm", "m")
_RESERVED = {BATCH_JSON, BATCH_CSV, INDEX_HTML, THUMBNAILS, MANIFEST}


@dataclasses.dataclass(frozen=True)
class Person:
    """One person of a batch.

    Attributes
    ----------
    name : str
        Folder name under ``OUT``.
    scans : tuple of str
        Absolute scan paths.
    landmarks : tuple of (str or None), or None
        A landmark file per scan (``None`` where a scan has none); ``None`` when no scan has.
    neutral : str or None
        personalize's ``neutral=``: a scan path or name, ``"auto"`` or ``None``.
    units : str
        Units of the scan files.
    """

    name: str
    scans: tuple[str, ...]
    landmarks: tuple[str | None, ...] | None = None
    neutral: str | None = "auto"
    units: str = "auto"


# ------------------------------------------------------------------------------ manifest
def _check_person_name(name: str, where: str) -> str:
    bad = (not name or name in (".", "..") or name.startswith(".") or name in _RESERVED
           or any(c in name for c in "/\\\0") or any(ord(c) < 32 for c in name))
    if bad:
        raise InvalidInputError(f"{where}: person {name!r} is not a usable folder name (no "
                                "'/', '\\', leading '.', control characters, or the names "
                                f"{', '.join(sorted(_RESERVED))})")
    return name


def _neutral_value(value: str) -> str | None:
    return None if value.lower() == "none" else value


def _read_csv_manifest(path: Path, *, units: str, neutral: str | None) -> list[Person]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise FileFormatError(path, f"not UTF-8 text ({exc.reason})") from None
    except OSError as exc:
        raise FileFormatError(path, f"cannot read ({exc.strerror or exc})") from None
    reader = csv.DictReader(io.StringIO(text))
    header = [h.strip() for h in (reader.fieldnames or [])]
    if not header:
        raise FileFormatError(path, "empty manifest: expected a header row with the columns "
                                    f"{', '.join(MANIFEST_COLUMNS)}")
    unknown = [h for h in header if h not in MANIFEST_COLUMNS]
    missing = [h for h in ("person", "scan") if h not in header]
    if unknown or missing:
        problem = (f"unknown column(s) {', '.join(map(repr, unknown))}" if unknown
                   else f"missing column(s) {', '.join(missing)}")
        raise FileFormatError(path, f"{problem}; the columns are {', '.join(MANIFEST_COLUMNS)} "
                                    "(person and scan required)")
    reader.fieldnames = header
    base = path.parent
    order: list[str] = []
    rows: dict[str, dict] = {}
    for line, row in enumerate(reader, start=2):
        if None in row:
            raise FileFormatError(path, f"line {line}: more fields than columns")
        values = {k: (v or "").strip() for k, v in row.items()}
        if not any(values.values()):
            continue
        where = f"{path}: line {line}"
        name = _check_person_name(values["person"], where)
        if not values["scan"]:
            raise InvalidInputError(f"{where}: empty scan")
        entry = rows.get(name)
        if entry is None:
            entry = rows[name] = {"scans": [], "landmarks": [], "neutral": None,
                                  "units": None}
            order.append(name)
        entry["scans"].append(str((base / values["scan"]).absolute()))
        mark = values.get("landmarks", "")
        entry["landmarks"].append(str((base / mark).absolute()) if mark else None)
        for key in ("neutral", "units"):
            value = values.get(key, "")
            if not value:
                continue
            if key == "units" and value not in UNITS:
                raise InvalidInputError(f"{where}: units must be one of {', '.join(UNITS)}; "
                                        f"got {value!r}")
            if entry[key] is not None and entry[key] != value:
                raise InvalidInputError(f"{where}: {key} {value!r} differs from "
                                        f"{entry[key]!r} on an earlier row of {name}; give "
                                        "one value per person")
            entry[key] = value
    if not order:
        raise FileFormatError(path, "manifest lists no scans")
    people = []
    for name in order:
        entry = rows[name]
        marks = entry["landmarks"]
        given = entry["neutral"]
        people.append(Person(
            name=name, scans=tuple(entry["scans"]),
            landmarks=tuple(marks) if any(m is not None for m in marks) else None,
            neutral=neutral if given is None else _neutral_value(given),
            units=entry["units"] or units))
    return people


def _read_folder_manifest(path: Path, *, units: str, neutral: str | None) -> list[Person]:
    from facefit.fitting.tracking import SCAN_SUFFIXES

    people = []
    for folder in sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith(".")):
        name = _check_person_name(folder.name, str(path))
        scans = sorted(p for p in folder.iterdir()
                       if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES)
        if not scans:
            raise InvalidInputError(f"{folder}: person folder holds no scan files "
                                    f"({', '.join(SCAN_SUFFIXES)})")
        marks = [p.with_name(f"{p.stem}.lmk68.txt") for p in scans]
        marks = [str(m.absolute()) if m.is_file() else None for m in marks]
        people.append(Person(
            name=name, scans=tuple(str(p.absolute()) for p in scans),
            landmarks=tuple(marks) if any(m is not None for m in marks) else None,
            neutral=neutral, units=units))
    if not people:
        raise InvalidInputError(f"{path}: folder holds no person folders (one folder per "
                                "person, with its scans and optional <scan>.lmk68.txt)")
    return people


def read_batch_manifest(manifest: str | PathLike | Sequence[Person], *, units: str = "auto",
                        neutral: str | None = "auto") -> list[Person]:
    """The people of a batch manifest.

    Parameters
    ----------
    manifest : path or sequence of Person
        A CSV with the columns of :data:`MANIFEST_COLUMNS` (one row per scan), a folder of
        person folders, or the people themselves.
    units, neutral
        Defaults for people whose manifest rows give none (a folder manifest gives none).

    Returns
    -------
    list of Person
        In manifest order (folders: by name).

    Raises
    ------
    FacefitError
        Naming the file (and line) for an unreadable manifest, unknown columns, an unusable
        person name, disagreeing per-person values or duplicate people.
    """
    if units not in UNITS:
        raise InvalidInputError(f"units must be one of {', '.join(UNITS)}; got {units!r}")
    if not isinstance(manifest, str | PathLike):
        people = list(manifest)
        if not all(isinstance(p, Person) for p in people):
            raise InvalidInputError("manifest must be a CSV file, a folder or Person entries")
    else:
        path = Path(manifest)
        if path.is_dir():
            people = _read_folder_manifest(path, units=units, neutral=neutral)
        elif path.is_file():
            people = _read_csv_manifest(path, units=units, neutral=neutral)
        else:
            raise FileFormatError(path, "no such manifest (a CSV file or a folder of person "
                                        "folders)")
    names = [p.name for p in people]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise InvalidInputError(f"{manifest}: person(s) listed twice: {', '.join(duplicates)}")
    if not people:
        raise InvalidInputError(f"{manifest}: no people")
    return people


# ------------------------------------------------------------------------------ worker
@functools.lru_cache(maxsize=2)
def _cached_model(name: str):
    from facefit.models import load_model

    return load_model(name)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MB).

    Linux: ``VmHWM`` of ``/proc/self/status``, the peak of this process image
    (``ru_maxrss`` would also count the process that spawned it, which a worker started by
    fork and exec inherits); elsewhere ``ru_maxrss`` (kB on Linux, bytes on macOS).
    """
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024.0 / (1024.0 if sys.platform == "darwin" else 1.0)


def personalize_person(person: Person, folder: str, *, model: str = "default",
                       overwrite: bool = False, strict: bool = False,
                       options: dict | None = None) -> dict:
    """Personalise one person into ``folder`` as ``facefit personalize -o folder`` does.

    This is the task each Dask worker runs. Errors about the input (and any other
    exception) are returned, not raised, so they are recorded and not retried. ``strict``:
    a personalisation with warnings (implausible fits) fails and writes nothing.

    Returns
    -------
    dict
        ``status`` ("done" or "failed"), ``error``, ``seconds`` (wall), ``cpu_seconds``
        (this process's CPU time meanwhile), ``peak_rss_mb`` (this worker process's peak so
        far), ``worker`` (host:pid).
    """
    from threadpoolctl import threadpool_limits

    from facefit._options import check_subdivision
    from facefit.fitting.outputs import write_personalization
    from facefit.fitting.personalize import PersonalizeOptions, personalize
    from facefit.fitting.report import attach_landmarks

    started, cpu = time.perf_counter(), time.process_time()
    options = dict(options or {})
    status, error = "done", ""
    try:
        opts = PersonalizeOptions.from_kwargs(**options)
        target = check_output_folder(folder, marker="report.json", overwrite=overwrite)
        face_model = _cached_model(model)
        check_subdivision(face_model, opts.subdivide)
        marks = list(person.landmarks) if person.landmarks is not None else None
        with threadpool_limits(limits=1):
            result = personalize(face_model, list(person.scans), marks, units=person.units,
                                 neutral=person.neutral, **options)
            if strict and result.warnings:
                raise FittingError(f"strict: {len(result.warnings)} implausible fit(s), "
                                   f"nothing written; first: {result.warnings[0]}")
            attach_landmarks(result, marks)
            write_personalization(result, target)
    except FacefitError as exc:
        status, error = "failed", str(exc)
    except Exception as exc:  # a bug or a resource problem: recorded, the batch goes on
        log.exception("personalising %s failed", person.name)
        status, error = "failed", f"{type(exc).__name__}: {exc}"
    return {"status": status, "error": error, "seconds": time.perf_counter() - started,
            "cpu_seconds": time.process_time() - cpu, "peak_rss_mb": peak_rss_mb(),
            "worker": f"{socket.gethostname()}:{os.getpid()}"}


# ------------------------------------------------------------------------------ results
def _options_record(options: dict) -> dict:
    """The options as ``report.json`` records them (after a JSON round trip)."""
    from facefit.fitting.personalize import PersonalizeOptions

    opts = PersonalizeOptions.from_kwargs(**options)
    record = {k: list(v) if isinstance(v, tuple) else v for k, v in vars(opts).items()}
    return json.loads(json.dumps(record))


def _read_report(folder: Path) -> dict | None:
    try:
        report = json.loads((folder / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(report, dict) or report.get("facefit_report") != 1 \
            or not isinstance(report.get("scans"), list):
        return None
    return report


def finished_report(folder: str | PathLike, person: Person, *, model_name: str,
                    options: dict, strict: bool = False) -> dict | None:
    """``report.json`` of ``folder`` when it holds a complete personalisation of ``person``
    with the same model and options, else ``None``.

    Complete: its manifest lists ``report.json`` and every listed file is there, and
    ``report.json`` parses, is a facefit report, and names the person's scans in order
    (and, when ``strict``, has no warnings).
    """
    folder = Path(folder)
    manifest = read_manifest(folder)
    if manifest is None or "report.json" not in manifest["files"]:
        return None
    if not all((folder / f).is_file() for f in manifest["files"]):
        return None
    report = _read_report(folder)
    if report is None:
        return None
    try:
        paths = [Path(s["path"]) if s.get("path") else None for s in report["scans"]]
        same_model = report["model"]["name"] == model_name
        same_options = report["options"] == _options_record(options)
    except (KeyError, TypeError, AttributeError):
        return None
    if paths != [Path(s) for s in person.scans] or not same_model or not same_options:
        return None
    if strict and report.get("warnings"):
        return None
    return report


def headline_metrics(report: dict) -> dict:
    """Per-person figures for ``batch.csv`` from a ``report.json`` (means over the scans of
    the fit→scan distances, in mm; the worst scan by personalised RMS; the number of
    warnings about implausible fits)."""
    scans = report["scans"]

    def mean(label, key):
        return round(sum(s[label]["fit_to_scan"][key] for s in scans) / len(scans), 4)

    worst = max(scans, key=lambda s: s["personalized"]["fit_to_scan"]["rms"])
    return {"scans": len(scans), "generic_rms_mm": mean("generic", "rms"),
            "personalized_rms_mm": mean("personalized", "rms"),
            "personalized_median_mm": mean("personalized", "median"),
            "worst_scan": worst["name"],
            "worst_personalized_rms_mm": round(worst["personalized"]["fit_to_scan"]["rms"], 4),
            "warnings": len(report.get("warnings") or [])}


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
    counts = _counts(rows)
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


def _counts(rows: list[dict]) -> dict[str, int]:
    counts = {"done": 0, "skipped": 0, "failed": 0, "pending": 0, "interrupted": 0}
    for row in rows:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    return counts


def _write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


class _BatchFolder:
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
        target = self.out / THUMBNAILS / f"{name}.png"
        if write_thumbnail(self.out / name / "report.html", target):
            self.thumbnails.add(name)
            self.record(files=[f"{THUMBNAILS}/{name}.png"], dirs=[THUMBNAILS])

    def write(self, rows: list[dict], *, finished: bool) -> None:
        data = dict(self.header, counts=_counts(rows), finished=finished,
                    updated=_now(), people=rows)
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


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


# ------------------------------------------------------------------------------ cluster
def _missing_dask() -> FacefitError:
    return FacefitError("facefit batch needs Dask: pip install 'facefit[batch]' "
                        "(dask[distributed])")


@contextlib.contextmanager
def local_cluster(workers: int | None = None):
    """A ``distributed.Client`` on a new ``LocalCluster`` as ``facefit batch`` starts it.

    ``workers`` processes (default: the CPU count) of one thread each, with BLAS, OpenMP and
    libigl pinned to one thread (:data:`SINGLE_THREAD_ENV`), ignoring SIGINT (Ctrl-C stops
    the batch through its client, see :mod:`facefit._batch_worker`); the scheduler gives each
    worker one task at a time and reports a task whose worker died at once, so that
    :func:`personalize_many` counts and retries it. Closed (workers stopped) on exit.

    Yields
    ------
    distributed.Client
    """
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError:
        raise _missing_dask() from None
    config = {"distributed.scheduler.allowed-failures": 0,
              "distributed.scheduler.worker-saturation": 1.0}
    with dask.config.set(config):
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1,
                               processes=True, dashboard_address=":0",
                               env=dict(SINGLE_THREAD_ENV), preload=["facefit._batch_worker"])
        try:
            client = Client(cluster)
        except BaseException:
            cluster.close()
            raise
        try:
            yield client
        finally:
            with contextlib.suppress(Exception):
                client.close()
            with contextlib.suppress(Exception):
                cluster.close()


@contextlib.contextmanager
def _client(client, *, workers: int):
    """The client to run on: the one given, one connected to an address, or a new
    :func:`local_cluster` (closed after)."""
    if client is not None and not isinstance(client, str):
        yield client
        return
    if client is None or client == "local":
        with local_cluster(workers) as local:
            yield local
        return
    try:
        from distributed import Client
    except ImportError:
        raise _missing_dask() from None
    try:
        connected = Client(client, timeout="20s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise FacefitError(f"cannot reach the Dask scheduler at {client}: {exc}") from None
    try:
        yield connected
    finally:
        connected.close()


def _empty_row(name: str, status: str = "pending") -> dict:
    row = dict.fromkeys(TABLE_COLUMNS)
    row.update(person=name, status=status, error="", attempts=0)
    return row


def _previous_rows(out: Path) -> dict[str, dict]:
    try:
        data = json.loads((out / BATCH_JSON).read_text(encoding="utf-8"))
        return {r["person"]: r for r in data["people"] if isinstance(r, dict)}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


#: ``progress(counts)`` with ``done, skipped, failed, running, pending, total`` people.
BatchProgress = Callable[[dict], None]


def personalize_many(manifest: str | PathLike | Sequence[Person], out: str | PathLike,
                     client=None, *, model: str = "default", units: str = "auto",
                     neutral: str | None = "auto", workers: int | None = None,
                     retries: int = 2, overwrite: bool = False, strict: bool = False,
                     progress: BatchProgress | None = None, **options) -> list[dict]:
    """Personalise every person of ``manifest`` into ``out/<person>/``, one Dask task each.

    Parameters
    ----------
    manifest : path or sequence of Person
        A CSV (columns :data:`MANIFEST_COLUMNS`, one row per scan), a folder of person
        folders (scans plus optional ``<scan>.lmk68.txt``), or :class:`Person` entries.
    out : path
        The batch folder: ``out/<person>/`` as ``facefit personalize`` writes it, plus
        ``batch.json``, ``batch.csv``, ``index.html`` and ``thumbnails/``. Workers write
        the person folders, so on a cluster it must be a path they share.
    client : distributed.Client or str, optional
        Where to run: ``None`` or ``"local"`` starts a ``LocalCluster`` of ``workers``
        single-threaded processes; a scheduler address (``"tcp://host:8786"``) or a
        ``Client`` uses that cluster, whose workers must read the scans at their paths.
    model : str
        Built-in model name or model file (the same for every person).
    units, neutral
        Defaults for people whose manifest rows give none (see :func:`facefit.personalize`).
    workers : int, optional
        Worker processes of a local cluster (default: the CPU count, at most one per person
        to do).
    retries : int
        Times a person's task is resubmitted after its worker died (on an existing cluster,
        on top of the scheduler's own ``distributed.scheduler.allowed-failures``).
    overwrite : bool
        Also write into an ``out`` (and person folders) that facefit did not create; only
        facefit's files are replaced.
    strict : bool
        A person whose fits look implausible (warnings) fails and gets no folder.
    progress : callable, optional
        ``progress(counts)`` while the batch runs (see :data:`BatchProgress`).
    **options
        Fields of :class:`facefit.fitting.personalize.PersonalizeOptions`, for everyone.

    Returns
    -------
    list of dict
        One row per person in manifest order, keyed by :data:`TABLE_COLUMNS`: ``status``
        is ``done``, ``skipped`` (finished by an earlier run), ``failed`` (``error`` says
        why) or ``interrupted``.

    Raises
    ------
    FacefitError
        Bad manifest, options, model or output folder (before any task runs).
    KeyboardInterrupt
        After cancelling the tasks and writing ``batch.json``: rerun to resume.
    """
    from facefit._options import check_subdivision
    from facefit.fitting.personalize import PersonalizeOptions

    opts = PersonalizeOptions.from_kwargs(**options)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise InvalidInputError(f"retries must be an integer >= 0, got {retries!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise InvalidInputError(f"workers must be an integer >= 1, got {workers!r}")
    people = read_batch_manifest(manifest, units=units, neutral=neutral)
    out = check_output_folder(out, marker=BATCH_JSON, overwrite=overwrite)
    face_model = _cached_model(str(model))
    check_subdivision(face_model, opts.subdivide)
    if client is None or client == "local":
        try:
            import distributed  # noqa: F401
        except ImportError:
            raise _missing_dask() from None

    previous = _previous_rows(out)
    rows = {p.name: _empty_row(p.name) for p in people}
    todo: list[Person] = []
    for person in people:
        report = finished_report(out / person.name, person, model_name=face_model.name,
                                 options=options, strict=strict)
        if report is None:
            todo.append(person)
            continue
        row = rows[person.name]
        row.update(headline_metrics(report), status="skipped")
        old = previous.get(person.name, {})
        for key in ("seconds", "cpu_seconds", "attempts", "peak_rss_mb", "worker"):
            row[key] = old.get(key, row[key])
    log.info("batch of %d people: %d finished earlier, %d to do", len(people),
             len(people) - len(todo), len(todo))
    header = {"facefit_batch": 1,
              "manifest": str(manifest) if isinstance(manifest, str | PathLike) else None,
              "model": str(model), "options": _options_record(options), "strict": strict,
              "started": _now()}

    def table() -> list[dict]:
        return [rows[p.name] for p in people]

    def prepare() -> _BatchFolder:
        """OUT with its manifest, thumbnails of the finished people and the batch files."""
        out.mkdir(parents=True, exist_ok=True)
        folder = _BatchFolder(out, header)
        folder.record(files=[BATCH_JSON, BATCH_CSV, INDEX_HTML],
                      dirs=[p.name for p in people])
        for person in people:
            if rows[person.name]["status"] != "skipped":
                continue
            if (out / THUMBNAILS / f"{person.name}.png").is_file():
                folder.thumbnails.add(person.name)
            else:
                folder.thumbnail(person.name)
        folder.write(table(), finished=not todo)
        return folder

    if not todo:
        prepare()
        if progress is not None:
            progress(_progress_counts(rows, running=0))
        return table()
    n_workers = workers or max(1, min(os.cpu_count() or 1, len(todo)))
    try:
        # the cluster first: an unreachable scheduler leaves no output behind
        with _terminate_as_exception(), _client(client, workers=n_workers) as dask_client:
            _run(dask_client, todo, rows, prepare(), table, model=str(model),
                 overwrite=overwrite, strict=strict, options=options, retries=retries,
                 progress=progress)
    finally:
        # after a local cluster is closed its killed workers' temporary folders can go
        if out.is_dir():
            _remove_temporaries(out, todo)
    return table()


def _progress_counts(rows: dict[str, dict], *, running: int) -> dict:
    counts = _counts(list(rows.values()))
    return {"done": counts["done"], "skipped": counts["skipped"], "failed": counts["failed"],
            "running": running, "pending": counts["pending"] - running,
            "total": len(rows)}


def _run(client, todo: list[Person], rows: dict, folder: _BatchFolder, table,
         *, model: str, overwrite: bool, strict: bool, options: dict, retries: int,
         progress: BatchProgress | None) -> None:
    """Submit one task per person, collect them, retry those whose worker died."""
    from distributed import wait

    out = folder.out
    tag = uuid.uuid4().hex[:8]
    futures: dict = {}  # future -> person

    def submit(person: Person) -> None:
        row = rows[person.name]
        row["attempts"] += 1
        key = f"personalize-{person.name}-{tag}-{row['attempts']}"
        future = client.submit(personalize_person, person, str(out / person.name),
                               model=model, overwrite=overwrite, strict=strict,
                               options=options, key=key, pure=False)
        futures[future] = person

    def running() -> int:
        try:
            busy = {k for keys in client.processing().values() for k in keys}
        except Exception:  # the scheduler is busy or gone: only the bar suffers
            return 0
        return sum(1 for f in futures if f.key in busy)

    for person in todo:
        submit(person)
    try:
        while futures:
            try:
                finished = wait(list(futures), timeout=0.5, return_when="FIRST_COMPLETED").done
            except TimeoutError:
                finished = ()
            for future in finished:
                person = futures.pop(future)
                row = rows[person.name]
                try:
                    outcome = future.result()
                    future.release()  # the scheduler may forget it
                except Exception as exc:  # the worker died or the task was lost
                    if row["attempts"] <= retries:
                        log.warning("%s: %s (attempt %d); retrying", person.name,
                                    _describe(exc), row["attempts"])
                        submit(person)
                        continue
                    outcome = {"status": "failed", "error": f"gave up after {row['attempts']} "
                                                            f"attempt(s): {_describe(exc)}"}
                row.update({k: v for k, v in outcome.items() if k in row})
                if row["status"] == "done":
                    report = _read_report(out / person.name)
                    if report is not None:
                        row.update(headline_metrics(report))
                    folder.thumbnail(person.name)
                    log.info("%s: done in %.1f s", person.name, row["seconds"])
                else:
                    log.warning("%s: failed (the error is in batch.csv)", person.name)
                folder.write(table(), finished=not futures)
            if progress is not None:
                progress(_progress_counts(rows, running=running()))
    except BaseException:
        # Ctrl-C, SIGTERM, a lost scheduler: stop the tasks, record where the batch stands.
        with contextlib.suppress(Exception):
            client.cancel(list(futures))
        for person in futures.values():
            rows[person.name]["status"] = "interrupted"
        folder.write(table(), finished=False)
        raise


def _remove_temporaries(out: Path, people: list[Person]) -> None:
    """Temporary folders of workers that were killed (their process is gone)."""
    for person in people:
        remove_stale_temporaries(out / person.name)
    leftover = [p.name for p in out.glob(f".*.{TEMP_TAG}*")]
    if leftover:
        log.debug("temporary folders still in use: %s", ", ".join(leftover))


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__
