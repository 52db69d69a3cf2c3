"""Write a personalisation result as the documented output folder.

``OUT/`` holds:

- ``personalized.npz``: the personalised model (native format, ``load_model``-able);
- ``identity.npz``: the identity fit (pass 1 and the identity refinement) without ``U*``;
- ``fits/<scan stem>.generic.ply`` and ``fits/<scan stem>.personalized.ply``: the fitted
  meshes of both passes in **that scan's own frame and units**, to overlay on the scan;
- ``report.json``: per scan, scan→fit and fit→scan distances (RMS/median/p95, mm) of both
  passes, poses, main expression weights, iterations and timings, and the landmarks the
  given annotations moved (``landmark_embedding``, :mod:`facefit.fitting.landmark_embedding`);
- ``report.html``: the same with an interactive 3D view of the fits over the scans, charts
  of the expression weights and the convergence, and error heat maps (generic vs
  personalised) per scan; ``plotly.min.js`` beside it draws the interactive parts
  (see :mod:`facefit.output.personalization_report`).

The folder is assembled under a temporary name and renamed at the end, so a failure
leaves no half-written output.
"""

from __future__ import annotations

import json
import logging
from concurrent.futures import ThreadPoolExecutor
from os import PathLike
from pathlib import Path

import numpy as np

from facefit._atomic import atomic_path
from facefit._runtime import with_fitting_runtime
from facefit.fitting.personalize import PersonalizationResult
from facefit.models.native import save_native
from facefit.output.folders import check_output_folder, unique_stems, write_mesh
from facefit.output.personalization_report import (
    scan_heatmaps,
    write_personalization_report,
)

__all__ = ["report_dict", "write_personalization"]

log = logging.getLogger(__name__)


def _top_expressions(names: list[str], weights: np.ndarray, count: int = 6) -> dict:
    order = np.argsort(-np.abs(weights))[:count]
    return {names[i]: round(float(weights[i]), 4) for i in order if abs(weights[i]) > 1e-3}


def report_dict(result: PersonalizationResult, stems: list[str]) -> dict:
    """The content of ``report.json``."""
    model = result.model
    scans = []
    for k, (fit, stem) in enumerate(zip(result.fits, stems, strict=True)):
        scans.append({
            "name": fit.name,
            "path": str(fit.scan.path) if fit.scan.path else None,
            "units": fit.scan.units,
            "scan_vertices": fit.scan.n_vertices,
            "generic": fit.metrics["generic"],
            "personalized": fit.metrics["personalized"],
            "pose_model_to_scan_mm": {
                "scale": fit.pose.scale, "rotation": fit.pose.rotation.tolist(),
                "translation": fit.pose.translation.tolist()},
            # every weight, by name: a neutral scan shows all zeros, not just "no top six"
            "expression": {name: round(float(w), 4)
                           for name, w in zip(model.expression_names, fit.expression,
                                              strict=True)},
            "main_expressions": _top_expressions(model.expression_names, fit.expression),
            "designated_neutral": k == result.neutral,
            "coverage": fit.metrics.get("coverage"),
            "landmarks": fit.metrics.get("landmarks"),
            # MediaPipe's points on a scan given without landmarks, against the final fit
            "automatic_landmarks": fit.metrics.get("automatic_landmarks"),
            "warnings": fit.warnings,
            "files": {"generic": f"fits/{stem}.generic.ply",
                      "personalized": f"fits/{stem}.personalized.ply"},
        })
    offsets = np.linalg.norm(result.offsets, axis=1)
    return {
        "facefit_report": 1,
        "model": {"name": result.identity_model.metadata.get("identity_fit_of"),
                  "vertices": result.identity_model.n_vertices,
                  "personalized_vertices": model.n_vertices,
                  "identity_components": model.n_identity,
                  "expressions": model.n_expression},
        "offsets_mm": {"rms": float(np.sqrt(np.mean(offsets**2))),
                       "max": float(offsets.max())},
        # as run: pass 1 may have been repeated (guided by automatic landmarks, or for
        # re-aligned scans)
        "iterations": {"pass1": sum(r["pass"].startswith("pass 1") for r in result.history),
                       "refinement": sum(r["pass"] == "refinement" for r in result.history),
                       "pass2": sum(r["pass"] == "pass 2" for r in result.history)},
        "timings_s": {k: round(v, 3) for k, v in result.timings.items()},
        "options": {k: list(v) if isinstance(v, tuple) else v
                    for k, v in vars(result.options).items()},
        "warnings": result.warnings,
        # the landmarks the given annotations moved to other vertices of the models
        "landmark_embedding": (result.landmark_embedding.summary()
                               if result.landmark_embedding is not None else None),
        "scans": scans,
        "history": result.history,
    }


@with_fitting_runtime
def write_personalization(result: PersonalizationResult, out_dir: str | PathLike) -> Path:
    """Write ``result`` as the output folder described in the module docstring.

    Returns
    -------
    Path
        The folder written.
    """
    out_dir = check_output_folder(out_dir, marker="report.json")
    stems = unique_stems(result.fits)
    # rendered in forked workers first: no process forks while the thread below runs
    heatmaps = scan_heatmaps(result)
    with atomic_path(out_dir) as tmp:
        (tmp / "fits").mkdir(parents=True)
        # The two models are compressed on a second thread while this one renders the
        # report (zlib releases the GIL: 0.9 s of the 4.3 s of writing, hidden on 2 cores).
        # float32 keeps the files at half the size; 1e-5 mm is far below any fit error.
        # The personalised model's bases are the source's subdivided: stored once, on
        # the coarse mesh (native format version 2; 7.0 MiB instead of 28 MB), with the
        # person's own expression shapes on the fine mesh as sparse detail in float16
        # (2^-11 of each value: 1 µm on a 2 mm correction; 0.6 instead of 1.2 MB)
        with ThreadPoolExecutor(max_workers=1) as pool:
            models = pool.submit(_save_models, result, tmp)
            for fit, stem in zip(result.fits, stems, strict=True):
                write_mesh(tmp / "fits" / f"{stem}.generic.ply",
                           fit.to_scan_units(fit.generic_vertices, fit.generic_pose),
                           result.identity_model.faces)
                write_mesh(tmp / "fits" / f"{stem}.personalized.ply",
                           fit.to_scan_units(fit.personalized_vertices), result.model.faces)
            report = report_dict(result, stems)
            (tmp / "report.json").write_text(json.dumps(report, indent=1))
            write_personalization_report(result, tmp, stems=stems, heatmaps=heatmaps)
            models.result()  # its error, if any, fails the folder
    log.info("wrote %s", out_dir)
    return out_dir


def _save_models(result: PersonalizationResult, folder: Path) -> None:
    save_native(result.model, folder / "personalized.npz", dtype=np.float32,
                detail_dtype=np.float16)
    save_native(result.identity_model, folder / "identity.npz", dtype=np.float32)
