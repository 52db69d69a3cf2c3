"""Mesh sequences: one OBJ or PLY file per animation frame.

The output folder holds ``frame_00000.obj`` ... (zero-padded, in time order) and
``sequence.json``::

    {"format": "facefit-mesh-sequence", "version": 1, "fps": 30.0, "units": "mm",
     "mesh_format": "obj", "frames": ["frame_00000.obj", ...], "times": [0.0, ...],
     "model": "...", "expression_names": [...], "n_vertices": N, "n_faces": F}

The folder is written atomically: it appears complete or not at all.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import re
from os import PathLike
from pathlib import Path

import numpy as np

from facefit._atomic import atomic_path, check_output_folder
from facefit.animation.curves import check_fps, check_times, check_weights
from facefit.errors import InvalidInputError
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

SIDECAR = "sequence.json"
_UNITS = {"mm": 1.0, "m": 1e-3}


@dataclasses.dataclass(frozen=True)
class SequenceResult:
    """What :func:`write_mesh_sequence` wrote.

    Attributes
    ----------
    folder : Path
    files : list of Path
        The mesh files, in frame order.
    sidecar : Path
        ``sequence.json``.
    fps : float
    times : (T,) float64
        Seconds.
    units : str
    """

    folder: Path
    files: list[Path]
    sidecar: Path
    fps: float
    times: np.ndarray
    units: str


def _obj_text(vertices: np.ndarray, face_text: str) -> str:
    # One C-level %-format for all vertices instead of a Python loop over them.
    return ("v %.6f %.6f %.6f\n" * len(vertices)) % tuple(vertices.ravel()) + face_text


def _ply_bytes(vertices: np.ndarray, face_block: bytes, n_faces: int) -> bytes:
    header = ("ply\nformat binary_little_endian 1.0\ncomment facefit mesh sequence frame\n"
              f"element vertex {len(vertices)}\nproperty float x\nproperty float y\n"
              f"property float z\nelement face {n_faces}\n"
              "property list uchar int vertex_indices\nend_header\n").encode("ascii")
    return header + vertices.astype("<f4").tobytes() + face_block


def frame_instances(model: FaceModel, weights: np.ndarray, *, identity=None) -> np.ndarray:
    """Vertices ``(T, N, 3)`` mm: ``model.instance(identity, weights[t])`` for every frame."""
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 2 or weights.shape[1] != model.n_expression:
        raise InvalidInputError(f"weights must have shape (T, {model.n_expression}), "
                                f"got {weights.shape}")
    theta = model.identity_vector(identity)
    return np.stack([model.instance(theta, w) for w in weights])


def write_mesh_sequence(model: FaceModel, weights: np.ndarray, out_dir: str | PathLike, *,
                        format: str = "obj", fps: float = 30.0,
                        times: np.ndarray | None = None, identity=None,
                        units: str = "mm", prefix: str = "frame_",
                        overwrite: bool = False) -> SequenceResult:
    """Write ``model.instance(identity, weights[t])`` for every frame ``t`` as a mesh file.

    Parameters
    ----------
    model : FaceModel
    weights : (T, n_ex) array_like
        Expression weights per frame in the model's order.
    out_dir : str or PathLike
        The folder to create. An earlier sequence folder is re-used: the files facefit
        wrote there are replaced, anything else is kept (see :mod:`facefit._atomic`); any
        other non-empty folder is refused unless ``overwrite``.
    format : {"obj", "ply"}, keyword-only
        Text OBJ or binary little-endian PLY.
    fps : float, keyword-only
        Frame rate recorded in ``sequence.json`` (times default to ``t / fps``).
    times : (T,) array_like, optional, keyword-only
        Frame times in seconds, when not evenly spaced.
    identity : optional, keyword-only
        Defaults to the model's own.
    units : {"mm", "m"}, keyword-only
        Units of the written coordinates.
    prefix : str, keyword-only
        File name prefix (letters, digits, ``_``, ``-`` and ``.``).
    overwrite : bool, keyword-only
        Write into a non-empty folder facefit did not create (replacing only its own files).

    Returns
    -------
    SequenceResult
    """
    if format not in ("obj", "ply"):
        raise InvalidInputError(f"format must be 'obj' or 'ply', got {format!r}")
    if units not in _UNITS:
        raise InvalidInputError(f"units must be one of {sorted(_UNITS)}, got {units!r}")
    fps = check_fps(fps)
    if not isinstance(prefix, str) or not re.fullmatch(r"[A-Za-z0-9_.-]*", prefix) \
            or prefix.startswith("."):
        raise InvalidInputError(f"prefix must be letters, digits, '_', '-' or '.' (not "
                                f"first), got {prefix!r}")
    check_output_folder(out_dir, marker=SIDECAR, overwrite=overwrite)
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 2 or weights.shape[1] != model.n_expression or len(weights) == 0:
        raise InvalidInputError(f"weights must have shape (T >= 1, {model.n_expression}), "
                                f"got {weights.shape}")
    check_weights(weights)
    n = len(weights)
    times = (np.arange(n) / fps if times is None
             else np.asarray(times, dtype=np.float64).reshape(-1))
    if times.size != n:
        raise InvalidInputError(f"{times.size} times for {n} frames")
    check_times(times)

    width = max(5, len(str(n - 1)))
    names = [f"{prefix}{t:0{width}d}.{format}" for t in range(n)]
    scale = _UNITS[units]
    theta = model.identity_vector(identity)
    faces = model.faces
    if format == "obj":
        face_text = ("f %d %d %d\n" * len(faces)) % tuple((faces + 1).ravel())
    else:
        record = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
        record["n"] = 3
        record["v"] = faces
        face_block = record.tobytes()

    out_dir = Path(out_dir)
    with atomic_path(out_dir) as tmp:
        tmp.mkdir()
        for name, w in zip(names, weights, strict=True):
            vertices = model.instance(theta, w) * scale
            if format == "obj":
                (tmp / name).write_text(_obj_text(vertices, face_text), encoding="ascii")
            else:
                (tmp / name).write_bytes(_ply_bytes(vertices, face_block, len(faces)))
        sidecar = {
            "format": "facefit-mesh-sequence", "version": 1, "fps": float(fps),
            "units": units, "mesh_format": format, "frames": names,
            "times": times.tolist(), "model": model.name,
            "expression_names": list(model.expression_names),
            "n_vertices": model.n_vertices, "n_faces": len(faces),
        }
        (tmp / SIDECAR).write_text(json.dumps(sidecar, indent=1), encoding="utf-8")
    log.debug("wrote %d %s frames to %s", n, format.upper(), out_dir)
    return SequenceResult(out_dir, [out_dir / name for name in names], out_dir / SIDECAR,
                          float(fps), times, units)
