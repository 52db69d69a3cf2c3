"""Keyword options as frozen dataclasses, with unknown names and bad values rejected.

Values are checked against their field's default, so every options class gets the same
rules without repeating them: a field whose default is a bool must be a bool; one whose
default is an int must be an integer; one whose default is a float must be a finite real
number; a tuple of numbers must have the default's length and finite entries. Where the
default is non-negative the value must be too (weights, distances, iteration counts), and
:data:`UPPER_BOUNDS` caps the few options that have a natural maximum.

:func:`check_subdivision` bounds the subdivision levels of a model by the memory they need.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os

import numpy as np

from facefit.errors import InvalidInputError

#: Most midpoint-subdivision levels accepted at all (each multiplies the vertices by ~4).
MAX_SUBDIVIDE = 5
#: Largest value of an option, by name.
UPPER_BOUNDS: dict[str, float] = {"max_angle_deg": 180.0, "subdivide": MAX_SUBDIVIDE}
#: Bytes per vertex that a subdivided fit needs beyond copies of the per-vertex model data
#: (sparse Laplacian and Cholesky factor, correspondences, offsets).
FIT_BYTES_PER_VERTEX = 4096
#: Copies of the subdivided model's per-vertex data alive at the peak of pass 2 (the
#: subdivision keeps the previous level while building the next; the fit forms
#: instances and lifted Jacobians). With the default model, ``--subdivide 3`` peaked at
#: 3.1 GB against an estimate of 4.6 GB.
FIT_COPIES = 2.0


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)


def _check_value(cls_name: str, name: str, value, default) -> None:
    def fail(expected: str):
        raise InvalidInputError(f"option {name} of {cls_name} must be {expected}, got "
                                f"{value!r}")

    bound = UPPER_BOUNDS.get(name)
    if isinstance(default, bool):
        if not isinstance(value, bool | np.bool_):
            fail("True or False")
    elif isinstance(default, numbers.Integral) or isinstance(default, float):
        integral = isinstance(default, numbers.Integral)
        if not _is_real(value) or (integral and int(value) != value) \
                or not math.isfinite(value):
            fail("an integer" if integral else "a finite number")
        if default >= 0 and value < 0:
            fail("an integer >= 0" if integral else "a finite number >= 0")
        if bound is not None and value > bound:
            fail(f"at most {bound:g}")
    elif isinstance(default, tuple) and default and all(_is_real(d) for d in default):
        if not isinstance(value, tuple | list) or len(value) != len(default) \
                or not all(_is_real(v) and math.isfinite(v) for v in value):
            fail(f"{len(default)} finite numbers")
        if all(d >= 0 for d in default) and any(v < 0 for v in value):
            fail(f"{len(default)} finite numbers >= 0")


class KeywordOptions:
    """Mixin for an options dataclass: ``Options.from_kwargs(**options)``.

    The dataclass calls :meth:`__post_init__`, which validates every field (see the module
    docstring); a subclass that defines its own ``__post_init__`` should call this one.
    """

    @classmethod
    def from_kwargs(cls, **options):
        """Build the options, naming any unknown keyword and listing the valid ones."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise InvalidInputError(f"unknown option(s) {unknown}; valid options: "
                                    f"{sorted(names)}")
        return cls(**options)

    def __post_init__(self):
        for field in dataclasses.fields(self):
            if field.default is dataclasses.MISSING:
                continue
            value = getattr(self, field.name)
            _check_value(type(self).__name__, field.name, value, field.default)
            if isinstance(field.default, int) and not isinstance(field.default, bool):
                object.__setattr__(self, field.name, int(value))  # 10.0 -> 10


# ----------------------------------------------------------------- subdivision
def subdivided_size(faces: np.ndarray, n_vertices: int, levels: int) -> tuple[int, int]:
    """Vertices and triangles after ``levels`` midpoint subdivisions, without subdividing.

    Each level adds one vertex per edge and splits each triangle into four, so
    ``V' = V + E``, ``F' = 4F`` and ``E' = 2E + 3F``.

    Parameters
    ----------
    faces : (F, 3) int
    n_vertices : int
    levels : int

    Returns
    -------
    (int, int)
    """
    f = np.sort(np.asarray(faces, dtype=np.int64), axis=1)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [0, 2]]])
    n_edges = len(np.unique(edges[:, 0] * (n_vertices + 1) + edges[:, 1])) if len(f) else 0
    v, e, t = int(n_vertices), int(n_edges), len(f)
    for _ in range(int(levels)):
        v, e, t = v + e, 2 * e + 3 * t, 4 * t
    return v, t


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation (``MemAvailable``), or ``None``."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def subdivision_memory(model, levels: int) -> tuple[int, int]:
    """Estimated peak bytes of a fit on ``model`` subdivided ``levels`` times, and the
    subdivided vertex count.

    The model's per-vertex data (mean and bases, or the Tucker core) scale with the
    vertices; see :data:`FIT_COPIES` and :data:`FIT_BYTES_PER_VERTEX`.
    """
    n = model.n_vertices
    per_vertex = sum(a.nbytes for a in vars(model).values()
                     if isinstance(a, np.ndarray) and a.ndim >= 2 and a.shape[0] == n) / n
    vertices, _ = subdivided_size(model.faces, n, levels)
    return int(vertices * (FIT_COPIES * per_vertex + FIT_BYTES_PER_VERTEX)), vertices


def check_subdivision(model, levels, *, memory: int | None = None) -> int:
    """Refuse subdivision levels that are not an integer in ``0..MAX_SUBDIVIDE`` or whose
    fit would not fit in memory, before any work starts.

    Parameters
    ----------
    model : FaceModel
    levels : int
    memory : int, optional
        Bytes available; default :func:`available_memory`.

    Returns
    -------
    int
        ``levels``.

    Raises
    ------
    InvalidInputError
    """
    if not _is_real(levels) or int(levels) != levels or not 0 <= levels <= MAX_SUBDIVIDE:
        raise InvalidInputError(f"subdivide must be an integer from 0 to {MAX_SUBDIVIDE}, "
                                f"got {levels!r}")
    levels = int(levels)
    if levels == 0:
        return levels
    need, vertices = subdivision_memory(model, levels)
    memory = available_memory() if memory is None else memory
    if memory is not None and need > memory:
        fits = max((lv for lv in range(levels) if subdivision_memory(model, lv)[0] <= memory),
                   default=0)
        raise InvalidInputError(
            f"subdivide {levels}: model {model.name!r} would have {vertices:,} vertices and "
            f"the fit would need about {need / 1e9:.1f} GB, but {memory / 1e9:.1f} GB are "
            f"available; use subdivide {fits} or less")
    return levels
