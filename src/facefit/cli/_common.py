"""What the ``facefit`` subcommands share: the consoles, logging, the one-line error
handling, option checks and types, progress bars."""

from __future__ import annotations

import functools
import logging
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.logging import RichHandler
from rich.markup import escape

from facefit.errors import FacefitError

console = Console(stderr=True)
out = Console()


def _setup_logging(verbose: bool) -> None:
    """facefit's messages (INFO, or DEBUG with ``-v``); other libraries' only from WARNING."""
    logging.basicConfig(
        level=logging.WARNING,
        format="%(message)s",
        handlers=[RichHandler(console=console, show_path=False, show_time=False)],
        force=True,
    )
    logging.getLogger("facefit").setLevel(logging.DEBUG if verbose else logging.INFO)


#: Values accepted by the ``--units`` options.
SCAN_UNITS = ("auto", "mm", "cm", "m")
SEQUENCE_UNITS = ("mm", "m")


def _choice(option: str, value: str, allowed: tuple[str, ...]) -> str:
    """``value`` when it is one of ``allowed``, else the one-line error naming the option."""
    if value not in allowed:
        raise FacefitError(f"{option} must be one of {', '.join(allowed)}; got {value!r}")
    return value


def _check_model_argument(name: str) -> None:
    """Fail early, saying what was looked for, when ``name`` is a folder holding no model."""
    path = Path(name)
    if not path.is_dir():
        return
    markers = ("generic_neutral_mesh.obj", "vertex_indices.json")
    if not any((path / m).is_file() for m in markers):
        raise FacefitError(
            f"{path}: folder is not a face model: a model folder is an ICT-FaceKit folder "
            f"({', '.join(markers)}, identity000.obj ...), found neither file; other models "
            "are files (facefit .npz, eos .bin, FLAME .pkl/.npz, BFM .h5, FaceWarehouse "
            ".bin) or built-in names (facefit models)")


def handle_errors(func):
    """Report facefit errors as one line and exit 1 instead of a traceback."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except FacefitError as exc:
            # escaped: a message may hold brackets (pip install "facefit[video]")
            console.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False,
                          soft_wrap=True)
            sys.exit(1)

    return wrapper


Verbose = Annotated[bool, typer.Option("--verbose", "-v", help="Show debug messages.")]
Overwrite = Annotated[bool, typer.Option(
    "--overwrite", help="Also write into an existing folder (or over a file) that facefit did "
                        "not create; only the files facefit writes are replaced.")]


NeutralScan = Annotated[str, typer.Option(
    help="The scan showing the neutral face, whose expression weights are held at 0 "
         "(auto: the scan whose name contains 'neutral'; none: no such scan).")]
Strict = Annotated[bool, typer.Option(
    "--strict", help="Fail (exit 1, nothing written) when any fit looks implausible; "
                     "otherwise such fits are reported and flagged in report.json.")]

#: Options of ``facefit personalize`` that ``facefit batch`` takes once for every person.
PersonalizeModel = Annotated[str, typer.Option(help="Built-in model name or model file.")]
PersonalizeUnits = Annotated[str, typer.Option(help="Scan units: auto, mm, cm or m.")]
PersonalizeSubdivide = Annotated[int, typer.Option(help="Subdivision levels for pass 2.")]


class _Progress:
    """A rich progress bar per fitting stage, fed by the ``progress`` callback."""

    def __init__(self):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

        self.bar = Progress("[progress.description]{task.description}", BarColumn(),
                            MofNCompleteColumn(), TimeElapsedColumn(), console=console,
                            transient=False)
        self.tasks: dict[str, int] = {}

    def __enter__(self):
        self.bar.__enter__()
        return self

    def __exit__(self, *exc):
        return self.bar.__exit__(*exc)

    def __call__(self, stage: str, done: int, total: int) -> None:
        if stage not in self.tasks:
            self.tasks[stage] = self.bar.add_task(stage, total=total)
        self.bar.update(self.tasks[stage], completed=done)


def _landmark_list(landmarks: list[Path] | None, n_inputs: int, what: str = "scan"
                   ) -> list | None:
    if not landmarks:
        return None
    if len(landmarks) != n_inputs:
        raise FacefitError(f"got {len(landmarks)} --landmarks file(s) for {n_inputs} "
                           f"{what}(s); give one per {what}, in {what} order")
    return [str(p) for p in landmarks]


