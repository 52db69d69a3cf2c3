"""``facefit animate``: expression curves onto a model, as a glTF rig or a mesh sequence."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Annotated

import typer

from facefit.cli._common import (
    SEQUENCE_UNITS,
    Overwrite,
    Verbose,
    _check_model_argument,
    _choice,
    _setup_logging,
    handle_errors,
    out,
)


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
    from facefit.animation.curves import check_fps
    from facefit.animation.gltf import check_gltf_output, head_pose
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
