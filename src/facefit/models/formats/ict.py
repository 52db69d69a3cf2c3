"""ICT-FaceKit ("ICT Face Model Light") loaders: the kit's OBJ folder and a repacked ``.npz``.

The kit forms an instance as ``neutral + Σ w_id[i] (identity_i - neutral) + Σ w_ex[j]
(expression_j - neutral)`` with ``w_id ~ N(0, 1)`` (each ``identityNNN.obj`` is neutral plus
one PCA mode already scaled by its standard deviation) and ``w_ex`` ARKit-style blendshape
weights in ``[0, 1]``. Both loaders build exactly that as a :class:`LinearFaceModel`, with the
geometry converted from centimetres to millimetres.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from os import PathLike
from pathlib import Path

import numpy as np

from facefit.errors import FileFormatError, InvalidInputError
from facefit.models._files import blamed_on, read_npz
from facefit.models.coefficients import CoefficientPrior
from facefit.models.formats.obj import parse_obj_vertices, read_obj
from facefit.models.linear import LinearFaceModel

log = logging.getLogger(__name__)

CM_TO_MM = 10.0
N_VERTICES = 26719

#: Vertex ranges ``[start, stop)`` of the ICT Face Model Light topology, from the tables of
#: the ICT-FaceKit README (github.com/ICT-VGL/ICT-FaceKit, commit da5f95a, README.md,
#: "Geometries" / "Face areas" / eyeball parts; the README writes them inclusive as
#: ``[first:last]``). ``vertex_indices.json`` does not hold them, so they live here.
ICT_VERTEX_RANGES: dict[str, tuple[int, int]] = {
    "face": (0, 9409),
    "head_and_neck": (9409, 11248),
    "mouth_socket": (11248, 13294),
    "eye_socket_left": (13294, 13678),
    "eye_socket_right": (13678, 14062),
    "gums_and_tongue": (14062, 17039),
    "teeth": (17039, 21451),
    "eyeball_left": (21451, 23021),
    "eyeball_right": (23021, 24591),
    "lacrimal_fluid_left": (24591, 24795),
    "lacrimal_fluid_right": (24795, 24999),
    "eye_blend_left": (24999, 25023),
    "eye_blend_right": (25023, 25047),
    "eye_occlusion_left": (25047, 25199),
    "eye_occlusion_right": (25199, 25351),
    "eyelashes_left": (25351, 26035),
    "eyelashes_right": (26035, 26719),
    "narrow_face_area": (0, 6706),
    "sclera_left": (21451, 22221),
    "iris_left": (22221, 23021),
    "sclera_right": (23021, 23791),
    "iris_right": (23791, 24591),
}

#: facefit's standard region names as unions of ICT ranges. The kit does not separate
#: scalp, ears and neck (all are ``head_and_neck``), so those standard names are absent; it
#: has no lips range either (``lips`` is derived from the landmarks in :func:`ict_regions`).
#: ``head_and_neck``, ``narrow_face_area`` and the eye overlay layers (transparent in the
#: kit's renders, to be excluded from fitting) keep their own names.
STANDARD_REGIONS: dict[str, tuple[str, ...]] = {
    "face": ("face",),
    "narrow_face_area": ("narrow_face_area",),
    "head_and_neck": ("head_and_neck",),
    "eye_cavities": ("eye_socket_left", "eye_socket_right"),
    "mouth_interior": ("mouth_socket", "gums_and_tongue"),
    "eyeballs": ("eyeball_left", "eyeball_right"),
    "eyeball_left": ("eyeball_left",),
    "eyeball_right": ("eyeball_right",),
    "teeth": ("teeth",),
    "eyelashes": ("eyelashes_left", "eyelashes_right"),
    "eye_overlays": ("lacrimal_fluid_left", "lacrimal_fluid_right", "eye_blend_left",
                     "eye_blend_right", "eye_occlusion_left", "eye_occlusion_right"),
}

METADATA = {
    "name": "ICT-FaceKit light",
    "source": "ICT-FaceKit (github.com/ICT-VGL/ICT-FaceKit), ICT Face Model Light",
    "license": "MIT (Copyright (c) 2020 USC Institute for Creative Technologies)",
    "citation": "Li et al., Learning Formation of Physically-Based Face Attributes, CVPR 2020",
    "source_units": "cm",
}


def points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd test of ``(P, 2)`` points against a closed ``(K, 2)`` polygon → ``(P,)`` bool."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    x, y = points[:, :1], points[:, 1:]
    crosses = (a[:, 1] > y) != (b[:, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return np.count_nonzero(crosses & (x < x_cross), axis=1) % 2 == 1


def ict_regions(mean: np.ndarray, ibug68: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Standard regions of the ICT light topology as ``(R,)`` int64 vertex ids.

    Parameters
    ----------
    mean : (N, 3) float
        The neutral mesh (any units); no regions unless ``N`` is the light model's 26,719.
    ibug68 : (68,) int, optional
        Landmark vertex ids. The kit has no lips range, so ``lips`` is derived: the face
        vertices whose front view (x, y) falls inside the outer lip contour (iBUG 49–60),
        plus the contour's own vertices.
    """
    if len(mean) != N_VERTICES:
        return {}
    regions = {name: np.concatenate([np.arange(*ICT_VERTEX_RANGES[part]) for part in parts])
               for name, parts in STANDARD_REGIONS.items()}
    if ibug68 is not None:
        face = regions["face"]
        outer_lip = ibug68[48:60]
        inside = face[points_in_polygon(mean[face, :2], mean[outer_lip, :2])]
        regions["lips"] = np.union1d(inside, outer_lip)
    return regions


def _read_config(folder: Path) -> dict:
    path = folder / "vertex_indices.json"
    try:
        config = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise FileFormatError(path, "no such file (an ICT-FaceKit folder needs "
                                    "vertex_indices.json)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FileFormatError(path, f"expected the kit's JSON config, found unreadable "
                                    f"content ({exc})") from None
    if not isinstance(config, dict) or not isinstance(config.get("expressions"), list):
        found = (f"keys {list(config)[:5]}" if isinstance(config, dict)
                 else f"a JSON {type(config).__name__}")
        raise FileFormatError(path, f"expected a JSON object with an 'expressions' list, "
                                    f"found {found}")
    return config


def _landmarks(source: Path, ids, n_vertices: int) -> dict[str, np.ndarray]:
    if ids is None:
        return {}
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    if ids.size != 68 or ids.min() < 0 or ids.max() >= n_vertices:
        raise FileFormatError(source, f"expected 68 landmark vertex ids in 0..{n_vertices - 1}, "
                                      f"found {ids.size} ids")
    return {"ibug68": ids}


def load_ict(folder: str | PathLike, *,
             expression_names: Sequence[str] | None = None) -> LinearFaceModel:
    """Load an ICT-FaceKit ``FaceXModel`` folder as a linear model in millimetres.

    Reads ``generic_neutral_mesh.obj``, ``identity000.obj``, ``identity001.obj``, … up to
    the first missing one, and the expressions named in ``vertex_indices.json``.

    Parameters
    ----------
    folder
        The folder holding the OBJs and ``vertex_indices.json``.
    expression_names : sequence of str, optional
        Read only these expressions (each OBJ must exist). By default every name in
        ``vertex_indices.json["expressions"]`` is read and missing files are skipped with
        one logged warning listing them.

    Returns
    -------
    LinearFaceModel
        Identity coefficients N(0, 1), expression weights bounded to ``[0, 1]``; landmarks
        ``ibug68`` from ``idx_to_landmark_verts``; regions from :data:`STANDARD_REGIONS`
        plus ``lips``.

    Raises
    ------
    FileFormatError
        Missing neutral/config, unreadable OBJ, or an OBJ whose vertex count differs.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileFormatError(folder, "expected an ICT-FaceKit folder, found no such folder")
    config = _read_config(folder)
    neutral_path = folder / "generic_neutral_mesh.obj"
    if not neutral_path.is_file():
        raise FileFormatError(neutral_path, "no such file (an ICT-FaceKit folder needs the "
                                            "generic neutral mesh)")
    neutral = read_obj(neutral_path)
    n = len(neutral.vertices)

    def mode(path: Path) -> np.ndarray:
        vertices = parse_obj_vertices(path)
        if vertices.shape != neutral.vertices.shape:
            raise FileFormatError(path, f"expected {n} vertices like the neutral mesh, "
                                        f"found {len(vertices)}")
        return (vertices - neutral.vertices) * CM_TO_MM

    identity_modes = []
    while (path := folder / f"identity{len(identity_modes):03d}.obj").is_file():
        identity_modes.append(mode(path))

    if expression_names is None:
        names = [str(name) for name in config["expressions"]]
        missing = [name for name in names if not (folder / f"{name}.obj").is_file()]
        if missing:
            log.warning("%s: %d of %d expression OBJs named in vertex_indices.json are missing "
                        "and skipped: %s", folder, len(missing), len(names), ", ".join(missing))
        names = [name for name in names if name not in missing]
    else:
        if isinstance(expression_names, str):
            raise InvalidInputError(f"expression_names must be a list of names, got the string "
                                    f"{expression_names!r}")
        names = [str(name) for name in expression_names]
        missing = [name for name in names if not (folder / f"{name}.obj").is_file()]
        if missing:
            raise InvalidInputError(f"expression OBJs not found in {folder}: {missing}")
    expression_modes = [mode(folder / f"{name}.obj") for name in names]

    def stack(modes: list[np.ndarray]) -> np.ndarray:
        return np.stack(modes, axis=2) if modes else np.zeros((n, 3, 0))

    metadata = dict(METADATA, source_path=str(folder))
    landmarks = _landmarks(folder / "vertex_indices.json", config.get("idx_to_landmark_verts"), n)
    return LinearFaceModel(
        neutral.vertices * CM_TO_MM, neutral.faces, stack(identity_modes),
        stack(expression_modes),
        identity_names=[f"identity{i:03d}" for i in range(len(identity_modes))],
        expression_names=names,
        identity_prior=CoefficientPrior.gaussian(np.ones(len(identity_modes))),
        expression_prior=CoefficientPrior.bounded(len(names)),
        landmarks=landmarks,
        regions=ict_regions(neutral.vertices, landmarks.get("ibug68")),
        metadata=metadata,
    )


ICT_NPZ_KEYS = ("vertices", "faces", "identity_basis", "identity_names", "expression_basis",
                "expression_names")


def is_ict_npz(keys: Sequence[str]) -> bool:
    """True when an ``.npz``'s entry names are those of the repacked ``ict_light.npz``."""
    return all(k in keys for k in ICT_NPZ_KEYS)


def load_ict_npz(path: str | PathLike) -> LinearFaceModel:
    """Load the repacked ICT light model (``ict_light.npz``: float32 cm arrays, see its README).

    Uses ``vertices`` ``(N, 3)``, ``faces`` ``(T, 3)``, ``identity_basis`` ``(100, N, 3)``
    (σ-scaled modes), ``expression_basis`` ``(53, N, 3)``, their names, and
    ``landmarks_multipie68``; the PupilDilate extras are ignored, as the kit does.

    Raises
    ------
    FileFormatError
        When the file is not such an archive or its arrays disagree in shape.
    """
    path = Path(path)
    arrays = read_npz(path)
    missing = [k for k in ICT_NPZ_KEYS if k not in arrays]
    if missing:
        raise FileFormatError(path, f"expected the ict_light.npz arrays {missing}, found only "
                                    f"{sorted(arrays)[:8]}")
    vertices = arrays["vertices"]
    n = len(vertices)
    for key in ("identity_basis", "expression_basis"):
        basis = arrays[key]
        if basis.ndim != 3 or basis.shape[1:] != (n, 3):
            raise FileFormatError(path, f"expected {key} of shape (k, {n}, 3), found "
                                        f"{basis.shape}")
    landmarks = _landmarks(path, arrays.get("landmarks_multipie68"), n)
    with blamed_on(path):
        return LinearFaceModel(
            vertices.astype(np.float64) * CM_TO_MM, arrays["faces"],
            np.moveaxis(arrays["identity_basis"].astype(np.float64) * CM_TO_MM, 0, 2),
            np.moveaxis(arrays["expression_basis"].astype(np.float64) * CM_TO_MM, 0, 2),
            identity_names=[str(s) for s in arrays["identity_names"]],
            expression_names=[str(s) for s in arrays["expression_names"]],
            identity_prior=CoefficientPrior.gaussian(np.ones(len(arrays["identity_names"]))),
            expression_prior=CoefficientPrior.bounded(len(arrays["expression_names"])),
            landmarks=landmarks,
            regions=ict_regions(vertices, landmarks.get("ibug68")),
            metadata=dict(METADATA, source_path=str(path)),
        )
