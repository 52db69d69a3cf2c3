"""The ``facefit`` command line.

Every command turns a :class:`facefit.FacefitError` into a one-line message on stderr and
exit status 1; output files are written atomically, so a failed run leaves none behind.
"""

from __future__ import annotations

import functools
import logging
import sys
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.logging import RichHandler
from rich.table import Table

from facefit.errors import FacefitError

app = typer.Typer(
    name="facefit",
    help="Personalise statistical 3D face models to scans, then track and animate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console(stderr=True)
out = Console()


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(message)s",
        handlers=[RichHandler(console=console, show_path=False, show_time=False)],
        force=True,
    )


def handle_errors(func):
    """Report facefit errors as one line and exit 1 instead of a traceback."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except FacefitError as exc:
            console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            sys.exit(1)

    return wrapper


Verbose = Annotated[bool, typer.Option("--verbose", "-v", help="Show debug messages.")]


@app.command("models")
@handle_errors
def models_command() -> None:
    """List the built-in models."""
    from facefit.models import BUILTIN_MODELS, load_model

    table = Table("name", "vertices", "identity", "expressions", "source")
    for name in BUILTIN_MODELS:
        model = load_model(name)
        table.add_row(name, str(model.n_vertices), str(model.n_identity),
                      str(model.n_expression), str(model.metadata.get("source", "")))
    out.print(table)


@app.command("info")
@handle_errors
def info_command(
    model: Annotated[str, typer.Argument(help="Built-in name or model file/folder.")],
    expressions: Annotated[Path | None, typer.Option(
        help="Expression blendshapes file (Surrey .bin).")] = None,
) -> None:
    """Print a model's size, components, expression names, landmarks and units."""
    from facefit.models import load_model

    options = {"expressions": expressions} if expressions else {}
    m = load_model(model, **options)
    table = Table(show_header=False, title=f"{m.name} ({m.kind})")
    table.add_row("vertices", f"{m.n_vertices:,}")
    table.add_row("triangles", f"{len(m.faces):,}")
    table.add_row("units", "millimetres (+Y up, face looking +Z)")
    extent = m.mean.max(0) - m.mean.min(0)
    table.add_row("extent (mm)", " × ".join(f"{e:.1f}" for e in extent))
    table.add_row("identity components", str(m.n_identity))
    table.add_row("expression components", str(m.n_expression))
    table.add_row("expressions", ", ".join(m.expression_names) or "-")
    for name, ids in m.landmarks.items():
        table.add_row(f"landmarks[{name}]", f"{int((ids >= 0).sum())} of {len(ids)} defined")
    table.add_row("regions", ", ".join(f"{k} ({len(v)})" for k, v in m.regions.items()) or "-")
    for key in ("source", "license"):
        if key in m.metadata:
            table.add_row(key, str(m.metadata[key]))
    out.print(table)


def main() -> None:  # pragma: no cover - console-script entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
