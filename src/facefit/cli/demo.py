"""``facefit demo``: the default model personalised to the bundled example scans."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from facefit.cli._common import (
    Overwrite,
    Verbose,
    _setup_logging,
    console,
    handle_errors,
    out,
)
from facefit.cli.personalize import run_personalization

#: ``--quick``: enough iterations for the personalised fit to beat the generic one on every
#: example scan, in about half the time of the defaults.
DEMO_QUICK_OPTIONS = {"pass1_iterations": 5, "refinement_iterations": 5, "pass2_iterations": 3}


def _example_scans() -> tuple[Path, list[Path], list[Path]]:
    """The bundled example folder, its scans and their landmark files (in ``truth.json`` order)."""
    import json
    from importlib.resources import files

    from facefit.errors import FileFormatError

    folder = Path(str(files("facefit") / "examples"))
    truth = folder / "truth.json"
    if not truth.is_file():
        raise FileFormatError(truth, "the bundled example scans are missing from this install")
    try:
        entries = json.loads(truth.read_text())["scans"]
        scans = [folder / e["file"] for e in entries]
        landmarks = [folder / e["landmarks"] for e in entries]
    except (ValueError, KeyError, TypeError) as exc:
        raise FileFormatError(truth, f"expected a 'scans' list with 'file' and 'landmarks' "
                                     f"entries: {exc}") from exc
    return folder, scans, landmarks


@handle_errors
def demo_command(
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")],
    quick: Annotated[bool, typer.Option(
        "--quick", help="Fewer iterations (faster, slightly less accurate).")] = False,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Personalise the default model to the bundled example scans and write the results.

    Three scans (neutral, smile, open jaw) of one synthetic person, posed randomly, one in metres.
    """
    started = time.perf_counter()
    _setup_logging(verbose)
    folder, scans, landmarks = _example_scans()
    console.print(f"example scans: {escape(', '.join(s.name for s in scans))} "
                  f"(with 68 landmarks each) from {escape(str(folder))}", highlight=False)
    run_personalization("default", scans, landmarks, "auto", output, overwrite=overwrite,
                        started=started, **(DEMO_QUICK_OPTIONS if quick else {}))
    out.print(
        "\nWhat happened: pass 1 fitted one identity for the person and an expression and "
        "pose per scan (units detected per file), then refined that identity beside a smooth "
        "stand-in for the person's detail, so that it does not bend to imitate it; pass 2 "
        "added per-vertex offsets shared by "
        "all scans on the subdivided model, capturing detail the generic model cannot.\n"
        f"Open {escape(str(output / 'report.html'))} for an interactive 3D view of the fits "
        "over the scans and error heat maps (generic vs personalised). The fits/*.ply "
        "meshes lie in each scan's own frame and units, so they overlay the scans; use "
        "personalized.npz with --model (e.g. facefit track, facefit animate).",
        highlight=False, soft_wrap=True)
