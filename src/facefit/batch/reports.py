"""What a finished person folder says: is it complete, and its headline figures."""

from __future__ import annotations

import json
from os import PathLike
from pathlib import Path

from facefit._atomic import read_manifest
from facefit.batch.manifest import Person


def options_record(options: dict) -> dict:
    """The options as ``report.json`` records them (after a JSON round trip)."""
    from facefit.fitting.personalize_options import PersonalizeOptions

    opts = PersonalizeOptions.from_kwargs(**options)
    record = {k: list(v) if isinstance(v, tuple) else v for k, v in vars(opts).items()}
    return json.loads(json.dumps(record))


def read_report(folder: Path) -> dict | None:
    """``folder/report.json`` when it parses as a facefit personalisation report, else
    ``None``."""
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
    report = read_report(folder)
    if report is None:
        return None
    try:
        paths = [Path(s["path"]) if s.get("path") else None for s in report["scans"]]
        same_model = report["model"]["name"] == model_name
        same_options = report["options"] == options_record(options)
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

