"""``facefit export-livelink``: expression curves as an Apple Live Link Face CSV."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from facefit.cli._common import (
    Overwrite,
    Verbose,
    _setup_logging,
    handle_errors,
    out,
)


@handle_errors
def export_livelink_command(
    curves_file: Annotated[Path, typer.Argument(
        metavar="CURVES", help="Expression curves: a facefit coefficients.csv (or any CSV "
                               "animate reads).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="The Live Link Face CSV.")],
    fps: Annotated[float, typer.Option(
        help="Frame rate of the curves' rows and of the written timecodes.")] = 60.0,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Write expression curves as an Apple Live Link Face CSV (Unreal's importer, animate).

    ARKit names in any spelling (ARKit, Live Link, ICT _L/_R) become the 52 Live Link
    columns; shapes without a curve are 0, the head and eye rotations are written as 0.
    """
    from facefit.animation.curves import check_fps, read_curves
    from facefit.animation.livelink import write_live_link

    _setup_logging(verbose)
    check_fps(fps)
    curves = read_curves(curves_file, fps=fps)
    mapping = write_live_link(curves, output, fps=fps, overwrite=overwrite)
    used = len(curves.names) - len(mapping.unmapped)
    out.print(f"wrote {output}: {curves.n_frames} frames at {fps:g} fps "
              f"({curves.duration:.2f} s); {used} of {len(curves.names)} columns mapped onto "
              f"{len(mapping.target_names) - len(mapping.missing)} of "
              f"{len(mapping.target_names)} Live Link blendshapes", highlight=False,
              soft_wrap=True)
    if mapping.unmapped:
        out.print(f"unmapped columns (left out): {', '.join(mapping.unmapped)}",
                  highlight=False, soft_wrap=True)
