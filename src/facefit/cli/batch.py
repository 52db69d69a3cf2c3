"""``facefit batch``: many people personalised, one Dask task each, resumable."""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from facefit.cli._common import (
    SCAN_UNITS,
    NeutralScan,
    Overwrite,
    PersonalizeModel,
    PersonalizeSubdivide,
    PersonalizeUnits,
    Strict,
    Verbose,
    _check_model_argument,
    _choice,
    _setup_logging,
    console,
    handle_errors,
    out,
)
from facefit.errors import FacefitError


class _BatchProgress:
    """One rich progress bar over the people of a batch (done / failed / running, ETA)."""

    def __init__(self):
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self.bar = Progress("people", BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[counts]}"), TimeElapsedColumn(),
                            TextColumn("ETA"), TimeRemainingColumn(), console=console)
        self.task = None

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        return self.bar.__exit__(*exc)

    def __call__(self, counts: dict) -> None:
        text = (f"{counts['done']} done, {counts['failed']} failed, {counts['running']} "
                f"running, {counts['skipped']} skipped")
        if self.task is None:
            self.task = self.bar.add_task("people", total=counts["total"], counts=text,
                                          completed=counts["skipped"])
        finished = counts["done"] + counts["failed"] + counts["skipped"]
        self.bar.update(self.task, completed=finished, counts=text)


@handle_errors
def batch_command(
    manifest: Annotated[Path, typer.Argument(
        help="CSV (columns person, scan, landmarks, neutral, units; one row per scan) or a "
             "folder of person folders (scans plus optional <scan>.lmk68.txt).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")],
    scheduler: Annotated[str, typer.Option(
        help="'local' (a LocalCluster on this machine) or a Dask scheduler address "
             "(tcp://host:8786), whose workers read the scans and write OUT at the same "
             "paths.")] = "local",
    workers: Annotated[int | None, typer.Option(
        help="Worker processes of the local cluster (default: one per CPU).")] = None,
    retries: Annotated[int, typer.Option(
        help="Resubmissions of a person whose worker died.")] = 2,
    model: PersonalizeModel = "default",
    units: PersonalizeUnits = "auto",
    subdivide: PersonalizeSubdivide = 1,
    neutral: NeutralScan = "auto",
    strict: Strict = False,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Personalise many people, one Dask task each; rerun to resume.

    OUT/<person>/ is what facefit personalize -o writes; OUT/batch.csv and batch.json hold
    each person's status, error, time and fit figures, OUT/index.html links the reports.
    A finished person is skipped on rerun. Exit status 1 when any person failed.
    --units and --neutral apply to people whose manifest rows give none.
    """
    from facefit.batch import BATCH_CSV, INDEX_HTML, personalize_many

    started = time.perf_counter()
    _setup_logging(verbose)
    try:  # importing distributed sets its loggers to INFO; only its warnings show here
        import distributed  # noqa: F401
    except ImportError:
        pass  # personalize_many says how to install it
    logging.getLogger("distributed").setLevel(logging.WARNING)
    _choice("--units", units, SCAN_UNITS)
    if workers is not None and workers < 1:
        raise FacefitError(f"--workers must be 1 or more, got {workers}")
    if retries < 0:
        raise FacefitError(f"--retries must be 0 or more, got {retries}")
    if subdivide < 0:
        raise FacefitError(f"--subdivide must be 0 or more levels, got {subdivide}")
    _check_model_argument(model)
    try:
        with _BatchProgress() as progress:
            rows = personalize_many(
                manifest, output, scheduler, model=model, units=units,
                neutral=None if neutral.lower() == "none" else neutral, workers=workers,
                retries=retries, overwrite=overwrite, strict=strict, progress=progress,
                subdivide=subdivide)
    except KeyboardInterrupt:
        console.print(f"interrupted: the people still running were cancelled; finished ones "
                      f"are in {escape(str(output))}; rerun the same command to resume",
                      highlight=False, soft_wrap=True)
        sys.exit(130)
    counts = {s: sum(r["status"] == s for r in rows) for s in ("done", "skipped", "failed")}
    for row in rows:
        if row["status"] == "failed":
            console.print(f"[bold red]failed:[/] {escape(row['person'])}: "
                          f"{escape(row['error'])}", highlight=False, soft_wrap=True)
    out.print(f"{len(rows)} people: {counts['done']} done, {counts['skipped']} skipped "
              f"(finished earlier), {counts['failed']} failed\n"
              f"table:  {output / BATCH_CSV} (and batch.json)\n"
              f"index:  {output / INDEX_HTML}\n"
              f"time: {time.perf_counter() - started:.1f} s", highlight=False)
    if counts["failed"]:
        sys.exit(1)
