"""The people of a batch: CSV manifests and folders of person folders.

A CSV manifest has the columns of :data:`MANIFEST_COLUMNS` (one row per scan; relative
paths are relative to the CSV's folder); a folder manifest holds one folder per person,
with that person's scans (files ending in one of
:data:`facefit.geometry.scan.SCAN_SUFFIXES`) and optionally ``<scan>.lmk68.txt``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from collections.abc import Sequence
from os import PathLike
from pathlib import Path

from facefit._atomic import MANIFEST
from facefit.errors import FileFormatError, InvalidInputError

#: Columns of a CSV manifest, one row per scan; ``person`` and ``scan`` are required.
#: ``landmarks``: that scan's landmark file (empty: none); ``neutral``: the person's neutral
#: scan (a scan path or name, ``auto`` or ``none``: personalize's ``neutral=``) and
#: ``units`` (``auto``, ``mm``, ``cm``, ``m``) hold per person, on any of its rows (rows
#: that give them must agree).
MANIFEST_COLUMNS = ("person", "scan", "landmarks", "neutral", "units")
#: Files the batch writes into ``OUT`` beside the person folders.
BATCH_JSON, BATCH_CSV, INDEX_HTML, THUMBNAILS = ("batch.json", "batch.csv", "index.html",
                                                 "thumbnails")
#: Folder of ``OUT`` holding the one copy of the files every person folder has alike
#: (``plotly.min.js``), which the person folders' copies are hard links to.
SHARED_FILES = ".facefit-shared"
UNITS = ("auto", "mm", "cm", "m")
_RESERVED = {BATCH_JSON, BATCH_CSV, INDEX_HTML, THUMBNAILS, MANIFEST, SHARED_FILES}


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
    from facefit.geometry.scan import SCAN_SUFFIXES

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

