"""Output folders: the rules checked before any work, and the small writers they share.

The rules themselves (temporary twin renamed at the end, the manifest of what facefit wrote,
refusing ``.``, ``/``, ``$HOME`` and folders facefit did not create) live in
:mod:`facefit._atomic`, which the core's own writers (native models, glTF, mesh sequences,
curve CSVs) use as well.
"""

from __future__ import annotations

from collections.abc import Sequence
from os import PathLike
from pathlib import Path

import numpy as np
import trimesh

from facefit._atomic import check_output_folder as _check_output_folder

__all__ = ["check_output_folder", "unique_stems", "write_mesh"]


def check_output_folder(path: str | PathLike, *, marker: str,
                        overwrite: bool = False) -> Path:
    """Refuse, before any work, an output folder facefit may not write (see
    :func:`facefit._atomic.check_output_folder`: not ``.``, ``/`` or ``$HOME``, not a
    non-empty folder facefit did not create unless ``overwrite``, and writable).

    ``marker`` is a file every facefit output folder of this kind has (``report.json``).
    """
    return _check_output_folder(path, marker=marker, overwrite=overwrite)


def write_mesh(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Binary PLY (or any trimesh format by suffix) of ``(V, 3)`` vertices and ``(F, 3)`` faces."""
    trimesh.Trimesh(vertices, faces, process=False).export(path)


def unique_stems(fits: Sequence) -> list[str]:
    """File stems per scan or frame fit (anything with a ``name``), suffixed ``_2``,
    ``_3``... where two share a name."""
    seen: dict[str, int] = {}
    stems = []
    for fit in fits:
        count = seen.get(fit.name, 0) + 1
        seen[fit.name] = count
        stems.append(fit.name if count == 1 else f"{fit.name}_{count}")
    return stems
