"""``facefit models`` and ``facefit info``: the built-in models, one model's facts."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from facefit.cli._common import (
    _check_model_argument,
    handle_errors,
    out,
)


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


@handle_errors
def info_command(
    model: Annotated[str, typer.Argument(help="Built-in name or model file/folder.")],
    expressions: Annotated[Path | None, typer.Option(
        help="Expression blendshapes file (Surrey .bin).")] = None,
) -> None:
    """Print a model's size, components, expression names, landmarks and units."""
    from facefit.models import load_model

    _check_model_argument(model)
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
        table.add_row(escape(f"landmarks[{name}]"),
                      f"{int((ids >= 0).sum())} of {len(ids)} defined")
    table.add_row("regions", ", ".join(f"{k} ({len(v)})" for k, v in m.regions.items()) or "-")
    for key in ("source", "license"):
        if key in m.metadata:
            table.add_row(key, str(m.metadata[key]))
    out.print(table)
