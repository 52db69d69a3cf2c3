"""The ``facefit`` command line.

Every command turns a :class:`facefit.FacefitError` into a one-line message on stderr and
exit status 1; output files are written atomically, so a failed run leaves none behind.
"""

from __future__ import annotations

import functools
import logging
import sys
import time
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.logging import RichHandler
from rich.markup import escape
from rich.table import Table

from facefit.errors import FacefitError, FittingError

app = typer.Typer(
    name="facefit",
    help="Personalise statistical 3D face models to scans, then track and animate.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # click's plain help: flags show as flags (``--quick``), options with their value
    rich_markup_mode=None,
)
console = Console(stderr=True)
out = Console()


def _version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        out.print(f"facefit {version('facefit')}", highlight=False)
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[bool, typer.Option(
        "--version", callback=_version, is_eager=True,
        help="Print facefit's version and exit.")] = False,
) -> None:
    """Personalise statistical 3D face models to scans, then track and animate."""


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
        "--embed", help="For .gltf: embed the buffer instead of writing OUT.bin.")] = False,
    no_pose: Annotated[bool, typer.Option(
        "--no-pose", help="glTF: leave out the head pose of a coefficients.csv (rotation "
                          "and translation of the node).")] = False,
    no_target_normals: Annotated[bool, typer.Option(
        "--no-target-normals", help="glTF: leave the NORMAL offsets out of the morph targets "
                                    "(smaller file; shading then ignores expressions).")] = False,
    units: Annotated[str, typer.Option(
        help="Mesh sequences: mm or m (glTF is always in metres).")] = "mm",
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Animate a model with expression curves: a glTF morph-target rig or a mesh sequence.

    glTF positions are in metres (glTF's unit) and carry the head pose of a facefit
    coefficients.csv; mesh sequences are in millimetres unless --units m.
    """
    from facefit._atomic import check_output_folder
    from facefit.animation import (
        map_curves_to_model,
        read_curves,
        write_gltf,
        write_mesh_sequence,
    )
    from facefit.animation.curves import check_fps, head_pose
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
    _choice("--units", units, SEQUENCE_UNITS)
    if fmt == "gltf" and units != "mm":
        raise InvalidInputError("--units applies to mesh sequences; glTF is always in metres")
    check_fps(fps)
    _check_model_argument(model)
    if fmt == "gltf":
        check_gltf_output(output, embed_buffer=embed, overwrite=overwrite)
    else:
        check_output_folder(output, marker=SIDECAR, overwrite=overwrite)
    curves = read_curves(weights, fps=fps)
    face_model = load_model(model)
    mapped = map_curves_to_model(curves, face_model)
    if fmt == "gltf":
        pose = None if no_pose else head_pose(curves)
        result = write_gltf(face_model, mapped.weights, mapped.times, output,
                            embed_buffer=embed, overwrite=overwrite, head_pose=pose,
                            target_normals=not no_target_normals)
        written = " + ".join(str(f) for f in result.files)
        extras = [] if no_target_normals else ["target normals"]
        if pose is not None:
            extras.append("head pose")
        say(f"wrote {written} ({result.size_bytes / 1e6:.1f} MB): {result.n_vertices:,} "
            f"vertices, {len(result.target_names)} morph targets, {result.n_frames} keyframes "
            f"({result.duration:.2f} s), positions in metres"
            f"{'; with ' + ' and '.join(extras) if extras else ''}")
    else:
        kind = fmt.removesuffix("-seq")
        seq = write_mesh_sequence(face_model, mapped.weights, output, format=kind, fps=fps,
                                  times=mapped.times, overwrite=overwrite, units=units)
        say(f"wrote {output}: {len(seq.files)} {kind.upper()} frames + {seq.sidecar.name} "
            f"({face_model.n_vertices:,} vertices, {units})")
    used = len(curves.names) - len(mapped.unmapped)
    say(f"curves: {used} of {len(curves.names)} columns mapped onto "
        f"{face_model.n_expression - len(mapped.missing)} of {face_model.n_expression} "
        "expressions")
    if mapped.unmapped:
        say(f"unmapped columns (ignored): {', '.join(mapped.unmapped)}")


@app.command("export-livelink")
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
    from facefit.animation.curves import check_fps, read_curves, write_live_link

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
                        started: float | None = None, neutral: str | None = "auto",
                        strict: bool = False, **options) -> Path:
    """Load, personalise and write ``out_dir`` (shared by ``personalize`` and ``demo``).

    ``started`` (``time.perf_counter()`` at the command's start) makes the printed time the
    command's wall time.
    """
    from facefit._options import check_subdivision
    from facefit.fitting.personalize import PersonalizeOptions, personalize
    from facefit.models import load_model
    from facefit.output.folders import check_output_folder
    from facefit.output.personalization import write_personalization

    started = time.perf_counter() if started is None else started
    _choice("--units", units, SCAN_UNITS)
    _landmark_list(landmarks, len(scans))
    opts = PersonalizeOptions.from_kwargs(**options)  # bad values fail before any work
    check_output_folder(out_dir, marker="report.json", overwrite=overwrite)
    _check_model_argument(model_name)
    model = load_model(model_name)
    check_subdivision(model, opts.subdivide)  # memory estimate before the fit
    console.print(f"model [bold]{escape(model.name)}[/]: {model.n_vertices:,} vertices, "
                  f"{model.n_identity} identity / {model.n_expression} expression components")
    from facefit.output.personalization_report import attach_landmarks

    marks = _landmark_list(landmarks, len(scans))
    with _Progress() as progress:
        result = personalize(model, [str(s) for s in scans], marks, units=units,
                             neutral=neutral, progress=progress, **options)
        if strict and result.warnings:
            raise FittingError(f"--strict: {len(result.warnings)} implausible fit(s), nothing "
                               f"written; first: {result.warnings[0]}")
        attach_landmarks(result, marks)  # the report shows their residuals
        progress("writing", 0, 1)
        write_personalization(result, out_dir)
        progress("writing", 1, 1)
    table = Table("scan", "generic RMS (mm)", "personalised RMS (mm)", "personalised median",
                  title="fit → scan distance")
    for fit in result.fits:
        g = fit.metrics["generic"]["fit_to_scan"]
        p = fit.metrics["personalized"]["fit_to_scan"]
        table.add_row(escape(fit.name), f"{g['rms']:.3f}", f"{p['rms']:.3f}",
                      f"{p['median']:.3f}")
    out.print(table)
    stages = ", ".join(f"{k} {v:.1f}" for k, v in result.timings.items())
    out.print(f"personalised model: {out_dir / 'personalized.npz'}\n"
              f"identity fit:       {out_dir / 'identity.npz'}\n"
              f"fitted meshes:      {out_dir / 'fits'}\n"
              f"report:             {out_dir / 'report.html'} (and report.json)\n"
              f"time: {time.perf_counter() - started:.1f} s ({stages} s)", highlight=False)
    return out_dir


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


@app.command("personalize")
@handle_errors
def personalize_command(
    scans: Annotated[list[Path], typer.Argument(help="Scans of one person (PLY, OBJ, STL, "
                                                     "OFF, GLB, XYZ).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")],
    model: PersonalizeModel = "default",
    landmarks: Annotated[list[Path] | None, typer.Option(
        help="Landmark file per scan, in scan order (68 iBUG or inner 51 rows; "
             ".txt/.npy/.pp).")] = None,
    units: PersonalizeUnits = "auto",
    subdivide: PersonalizeSubdivide = 1,
    neutral: NeutralScan = "auto",
    strict: Strict = False,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Personalise a model to scans of one person (the paper's two-pass fit)."""
    started = time.perf_counter()
    _setup_logging(verbose)
    if subdivide < 0:
        raise FacefitError(f"--subdivide must be 0 or more levels, got {subdivide}")
    run_personalization(model, scans, landmarks, units, output, overwrite=overwrite,
                        started=started, subdivide=subdivide,
                        neutral=None if neutral.lower() == "none" else neutral, strict=strict)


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


@app.command("batch")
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
    strict: Strict = False,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Track expression and pose per frame with a fixed identity (e.g. a personalised model)."""
    import numpy as np

    from facefit.fitting.tracking import TrackOptions, expand_frames, track
    from facefit.output.folders import check_output_folder
    from facefit.output.tracking import write_tracking

    started = time.perf_counter()
    _setup_logging(verbose)
    _choice("--units", units, SCAN_UNITS)
    TrackOptions.from_kwargs(temporal_weight=temporal_weight)  # bad values fail first
    check_output_folder(output, marker="coefficients.csv", overwrite=overwrite)
    _check_model_argument(model)
    paths = expand_frames(frames)
    marks = _landmark_list(landmarks, len(paths), "frame")
    with _Progress() as progress:
        result = track(model, paths, landmarks=marks, units=units, progress=progress,
                       temporal_weight=temporal_weight)
        if strict and result.warnings:
            raise FittingError(f"--strict: {len(result.warnings)} implausible frame fit(s), "
                               f"nothing written; first: {result.warnings[0]}")
        progress("writing", 0, 1)
        write_tracking(result, output)
        progress("writing", 1, 1)
    table = Table("frame", "fit→scan RMS (mm)", "median (mm)", "main expressions")
    for fit in result.frames:
        stats = fit.metrics["fit_to_scan"]
        order = np.argsort(-fit.expression)[:3]
        top = ", ".join(f"{result.expression_names[i]} {fit.expression[i]:.2f}"
                        for i in order if fit.expression[i] > 0.01)
        table.add_row(escape(fit.name), f"{stats['rms']:.3f}", f"{stats['median']:.3f}",
                      escape(top) or "neutral")
    out.print(table)
    out.print(f"{len(result.frames)} frame(s) in {time.perf_counter() - started:.1f} s "
              f"(tracking {len(result.frames) / max(result.seconds, 1e-9):.1f} frames/s)\n"
              f"coefficients: {output / 'coefficients.csv'}\nfitted meshes: {output / 'fits'}\n"
              f"report:       {output / 'report.html'} (and report.json)", highlight=False)


@app.command("track-video")
@handle_errors
def track_video_command(
    video: Annotated[Path, typer.Argument(help="Video file (MP4, MOV, AVI, MKV ...) or a "
                                               "folder of images.")],
    model: Annotated[str, typer.Option(help="Model, e.g. OUT/personalized.npz, or default.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder.")],
    focal: Annotated[float | None, typer.Option(
        help="Focal length in pixels (overrides --fov).")] = None,
    fov: Annotated[float | None, typer.Option(
        help="Horizontal field of view in degrees [default: 50].")] = None,
    fps: Annotated[float | None, typer.Option(
        help="Frame rate of an image folder (default 30), or one replacing the video's.")
    ] = None,
    identity: Annotated[str, typer.Option(
        help="auto (keep a personalised model's identity, estimate a generic model's from "
             "the video), fixed or video.")] = "auto",
    preview: Annotated[bool, typer.Option(
        "--preview", help="Also write OUT/preview.mp4: the fitted mesh over the frames.")
    ] = False,
    livelink: Annotated[bool, typer.Option(
        "--livelink", help="Also write OUT/livelink.csv (Live Link Face CSV).")] = False,
    overwrite: Overwrite = False,
    verbose: Verbose = False,
) -> None:
    """Track head pose and expression through a video with MediaPipe face landmarks.

    Needs pip install "facefit[video]". Writes OUT/coefficients.csv (for facefit animate,
    with the head pose) and OUT/report.json (per frame: reprojection error, detection
    confidence, lost frames).
    """
    import numpy as np

    from facefit.fitting.video import VideoOptions, track_video
    from facefit.models import load_model
    from facefit.output.folders import check_output_folder
    from facefit.output.video import write_video_tracking
    from facefit.video.detector import import_mediapipe
    from facefit.video.source import import_av

    started = time.perf_counter()
    _setup_logging(verbose)
    if focal is not None and fov is not None:
        raise FacefitError("give --focal or --fov, not both")
    if focal is not None and not (np.isfinite(focal) and focal > 0):
        raise FacefitError(f"--focal must be a positive number of pixels, got {focal:g}")
    options = {"identity": identity}
    if focal is not None:
        options["focal"] = focal
    if fov is not None:
        options["fov_deg"] = fov
    VideoOptions.from_kwargs(**options)  # bad values fail before any work
    check_output_folder(output, marker="coefficients.csv", overwrite=overwrite)
    _check_model_argument(model)
    import_av(), import_mediapipe()  # the [video] extra, before loading anything
    face_model = load_model(model)
    with _Progress() as progress:
        result = track_video(face_model, video, fps=fps, progress=progress, **options)
        write_video_tracking(result, output, model=face_model, livelink=livelink,
                             preview=preview, options=options, progress=progress)
    summary = [f for f in result.frames if f["status"] == "fitted"]
    errors = np.array([f["reprojection_px"] for f in summary])
    t = result.timings
    n = len(result.frames)
    lost = n - len(summary)
    out.print(
        f"{n} frames ({len(summary)} fitted, {lost} without a face"
        f"{', interpolated' if lost else ''}); reprojection error per frame: median "
        f"{np.median(errors):.2f} px, p90 {np.percentile(errors, 90):.2f} px "
        f"({result.correspondence} landmarks, identity from the {result.identity_source}, "
        f"focal {result.camera.focal:.0f} px = {result.camera.fov_deg:.0f}° fov)\n"
        f"coefficients: {output / 'coefficients.csv'}\nreport:       {output / 'report.json'}"
        + (f"\nLive Link:    {output / 'livelink.csv'}" if livelink else "")
        + (f"\npreview:      {output / 'preview.mp4'}" if preview else "")
        + f"\ntime: {time.perf_counter() - started:.1f} s ({n / max(t['total'], 1e-9):.1f} "
        f"frames/s; decode {t['decode']:.1f}, landmarks {t['detector']:.1f}, identity "
        f"{t['identity']:.1f}, fit {t['fit']:.1f} s)", highlight=False)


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
    started = time.perf_counter()
    _setup_logging(verbose)
    folder, scans, landmarks = _example_scans()
    console.print(f"example scans: {escape(', '.join(s.name for s in scans))} "
                  f"(with 68 landmarks each) from {escape(str(folder))}", highlight=False)
    run_personalization("default", scans, landmarks, "auto", output, overwrite=overwrite,
                        started=started, **(DEMO_QUICK_OPTIONS if quick else {}))
    out.print(
        "\nWhat happened: pass 1 fitted one identity for the person and an expression and "
        "pose per scan (units detected per file); pass 2 added per-vertex offsets shared by "
        "all scans on the subdivided model, capturing detail the generic model cannot.\n"
        f"Open {escape(str(output / 'report.html'))} for an interactive 3D view of the fits "
        "over the scans and error heat maps (generic vs personalised). The fits/*.ply "
        "meshes lie in each scan's own frame and units, so they overlay the scans; use "
        "personalized.npz with --model (e.g. facefit track, facefit animate).",
        highlight=False, soft_wrap=True)


def main() -> None:  # pragma: no cover - console-script entry point
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
