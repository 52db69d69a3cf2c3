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

import numpy as np
import typer
from rich.console import Console
from rich.logging import RichHandler
from rich.markup import escape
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
Overwrite = Annotated[bool, typer.Option(
    "--overwrite", help="Also write into an existing folder (or over a file) that facefit did "
                        "not create; only the files facefit writes are replaced.")]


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
        table.add_row(escape(f"landmarks[{name}]"),
                      f"{int((ids >= 0).sum())} of {len(ids)} defined")
    table.add_row("regions", ", ".join(f"{k} ({len(v)})" for k, v in m.regions.items()) or "-")
    for key in ("source", "license"):
        if key in m.metadata:
            table.add_row(key, str(m.metadata[key]))
    out.print(table)


@app.command("animate")
@handle_errors
def animate_command(
    model: Annotated[str, typer.Option(
        "--model", "-m", help="Model: built-in name or file (e.g. personalized.npz).")],
    weights: Annotated[Path, typer.Option(
        "--weights", "-w",
        help="Expression curves: facefit coefficients.csv or a Live Link Face CSV.")],
    output: Annotated[Path, typer.Option(
        "--output", "-o", help="OUT.glb, OUT.gltf, or a folder for a mesh sequence.")],
    fps: Annotated[float, typer.Option(
        help="Frame rate of coefficients.csv rows / of Live Link timecodes.")] = 30.0,
    fmt: Annotated[str | None, typer.Option(
        "--format", help="gltf, obj-seq or ply-seq (default: from the -o suffix).")] = None,
    embed: Annotated[bool, typer.Option(
        help="For .gltf: embed the buffer instead of writing OUT.bin.")] = False,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Animate a model with expression curves: a glTF morph-target rig or a mesh sequence.

    glTF positions are in metres (glTF's unit); mesh sequences stay in millimetres.
    """
    from facefit._atomic import check_output_folder
    from facefit.animation import (
        map_curves_to_model,
        read_curves,
        write_gltf,
        write_mesh_sequence,
    )
    from facefit.animation.gltf import check_gltf_output
    from facefit.animation.sequences import SIDECAR
    from facefit.errors import InvalidInputError
    from facefit.models import load_model

    _setup_logging(verbose)
    say = functools.partial(out.print, highlight=False, soft_wrap=True)
    suffix = output.suffix.lower()
    if fmt is None:
        if suffix not in (".glb", ".gltf"):
            raise InvalidInputError(f"cannot tell the format from {output}: use a .glb or "
                                    ".gltf name, or pass --format obj-seq|ply-seq")
        fmt = "gltf"
    if fmt not in ("gltf", "obj-seq", "ply-seq"):
        raise InvalidInputError(f"--format must be gltf, obj-seq or ply-seq, got {fmt!r}")
    if fmt == "gltf" and suffix not in (".glb", ".gltf"):
        raise InvalidInputError(f"--format gltf needs an output ending in .glb or .gltf, "
                                f"got {output}")
    if fmt != "gltf" and (suffix in (".glb", ".gltf") or output.is_file()):
        raise InvalidInputError(f"--format {fmt} writes a folder; {output} is a file name")
    if fmt == "gltf":
        check_gltf_output(output, embed_buffer=embed, overwrite=overwrite)
    else:
        check_output_folder(output, marker=SIDECAR, overwrite=overwrite)
    curves = read_curves(weights, fps=fps)
    face_model = load_model(model)
    mapped = map_curves_to_model(curves, face_model)
    if fmt == "gltf":
        result = write_gltf(face_model, mapped.weights, mapped.times, output,
                            embed_buffer=embed, overwrite=overwrite)
        written = " + ".join(str(f) for f in result.files)
        say(f"wrote {written}: {result.n_vertices:,} vertices, "
            f"{len(result.target_names)} morph targets, {result.n_frames} keyframes "
            f"({result.duration:.2f} s), positions in metres")
    else:
        kind = fmt.removesuffix("-seq")
        seq = write_mesh_sequence(face_model, mapped.weights, output, format=kind, fps=fps,
                                  times=mapped.times, overwrite=overwrite)
        say(f"wrote {output}: {len(seq.files)} {kind.upper()} frames + {seq.sidecar.name} "
            f"({face_model.n_vertices:,} vertices, mm)")
    used = len(curves.names) - len(mapped.unmapped)
    say(f"curves: {used} of {len(curves.names)} columns mapped onto "
        f"{face_model.n_expression - len(mapped.missing)} of {face_model.n_expression} "
        "expressions")
    if mapped.unmapped:
        say(f"unmapped columns (ignored): {', '.join(mapped.unmapped)}")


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


def run_personalization(model_name: str, scans: list[Path], landmarks: list[Path] | None,
                        units: str, out_dir: Path, *, overwrite: bool = False,
                        **options) -> Path:
    """Load, personalise and write ``out_dir`` (shared by ``personalize`` and ``demo``)."""
    from facefit._options import check_subdivision
    from facefit.fitting.outputs import check_output_folder, write_personalization
    from facefit.fitting.personalize import PersonalizeOptions, personalize
    from facefit.models import load_model

    opts = PersonalizeOptions.from_kwargs(**options)  # bad values fail before any work
    check_output_folder(out_dir, marker="report.json", overwrite=overwrite)
    model = load_model(model_name)
    check_subdivision(model, opts.subdivide)  # memory estimate before the fit
    console.print(f"model [bold]{escape(model.name)}[/]: {model.n_vertices:,} vertices, "
                  f"{model.n_identity} identity / {model.n_expression} expression components")
    with _Progress() as progress:
        result = personalize(model, [str(s) for s in scans],
                             _landmark_list(landmarks, len(scans)), units=units,
                             progress=progress, **options)
    write_personalization(result, out_dir)
    table = Table("scan", "generic RMS (mm)", "personalised RMS (mm)", "personalised median",
                  title="fit → scan distance")
    for fit in result.fits:
        g = fit.metrics["generic"]["fit_to_scan"]
        p = fit.metrics["personalized"]["fit_to_scan"]
        table.add_row(escape(fit.name), f"{g['rms']:.3f}", f"{p['rms']:.3f}",
                      f"{p['median']:.3f}")
    out.print(table)
    total = sum(result.timings.values())
    out.print(f"personalised model: {out_dir / 'personalized.npz'}\n"
              f"identity fit:       {out_dir / 'identity.npz'}\n"
              f"fitted meshes:      {out_dir / 'fits'}\n"
              f"report:             {out_dir / 'report.html'} (and report.json)\n"
              f"time: {total:.1f} s")
    return out_dir


@app.command("personalize")
@handle_errors
def personalize_command(
    scans: Annotated[list[Path], typer.Argument(help="Scans of one person (PLY, OBJ, STL, "
                                                     "OFF, GLB, XYZ).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")],
    model: Annotated[str, typer.Option(help="Built-in model name or model file.")] = "default",
    landmarks: Annotated[list[Path] | None, typer.Option(
        help="Landmark file per scan, in scan order (68 iBUG or inner 51 rows; "
             ".txt/.npy/.pp).")] = None,
    units: Annotated[str, typer.Option(help="Scan units: auto, mm, cm or m.")] = "auto",
    subdivide: Annotated[int, typer.Option(help="Subdivision levels for pass 2.")] = 1,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Personalise a model to scans of one person (the paper's two-pass fit)."""
    _setup_logging(verbose)
    run_personalization(model, scans, landmarks, units, output, overwrite=overwrite,
                        subdivide=subdivide)


@app.command("track")
@handle_errors
def track_command(
    frames: Annotated[list[str], typer.Argument(help="Frame files, folders or glob patterns "
                                                     "(meshes or point clouds).")],
    model: Annotated[str, typer.Option(help="Model to track with, e.g. OUT/personalized.npz.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")],
    landmarks: Annotated[list[Path] | None, typer.Option(
        help="Landmark file per frame, in frame order.")] = None,
    units: Annotated[str, typer.Option(help="Frame units: auto, mm, cm or m.")] = "auto",
    temporal_weight: Annotated[float, typer.Option(
        help="Temporal smoothness of the expression weights (0: off).")] = 0.0,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Track expression and pose per frame with a fixed identity (e.g. a personalised model)."""
    from facefit.fitting.outputs import check_output_folder
    from facefit.fitting.tracking import TrackOptions, expand_frames, track, write_tracking

    _setup_logging(verbose)
    TrackOptions.from_kwargs(temporal_weight=temporal_weight)  # bad values fail first
    check_output_folder(output, marker="coefficients.csv", overwrite=overwrite)
    paths = expand_frames(frames)
    with _Progress() as progress:
        result = track(model, paths, landmarks=_landmark_list(landmarks, len(paths), "frame"),
                       units=units, progress=progress, temporal_weight=temporal_weight)
    write_tracking(result, output)
    table = Table("frame", "fit→scan RMS (mm)", "median (mm)", "main expressions")
    for fit in result.frames:
        stats = fit.metrics["fit_to_scan"]
        order = np.argsort(-fit.expression)[:3]
        top = ", ".join(f"{result.expression_names[i]} {fit.expression[i]:.2f}"
                        for i in order if fit.expression[i] > 0.01)
        table.add_row(escape(fit.name), f"{stats['rms']:.3f}", f"{stats['median']:.3f}",
                      escape(top) or "neutral")
    out.print(table)
    out.print(f"{len(result.frames)} frame(s) in {result.seconds:.1f} s "
              f"({len(result.frames) / max(result.seconds, 1e-9):.1f} frames/s)\n"
              f"coefficients: {output / 'coefficients.csv'}\nfitted meshes: {output / 'fits'}")


#: ``--quick``: enough iterations for the personalised fit to beat the generic one on every
#: example scan, in about half the time of the defaults.
DEMO_QUICK_OPTIONS = {"pass1_iterations": 5, "pass2_iterations": 3}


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


@app.command("demo")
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
    _setup_logging(verbose)
    folder, scans, landmarks = _example_scans()
    console.print(f"example scans: {escape(', '.join(s.name for s in scans))} "
                  f"(with 68 landmarks each) from {escape(str(folder))}", highlight=False)
    run_personalization("default", scans, landmarks, "auto", output, overwrite=overwrite,
                        **(DEMO_QUICK_OPTIONS if quick else {}))
    out.print(
        "\nWhat happened: pass 1 fitted one identity for the person and an expression and "
        "pose per scan (units detected per file); pass 2 added per-vertex offsets shared by "
        "all scans on the subdivided model, capturing detail the generic model cannot.\n"
        f"Open {escape(str(output / 'report.html'))} for error heat maps (generic vs "
        "personalised). The fits/*.ply meshes lie in each scan's own frame and units, so "
        "they overlay the scans; use personalized.npz with --model (e.g. facefit track, "
        "facefit animate).", highlight=False, soft_wrap=True)


def main() -> None:  # pragma: no cover - console-script entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
