"""glTF 2.0 export: the model's neutral with one morph target per expression, animated.

The file holds one mesh (one triangle primitive) whose base shape is
``model.instance(identity)`` — for a personalised model the personalised mean at the fitted
identity — and whose morph target ``j`` is expression ``j``'s per-vertex offset. One
animation drives the node's morph ``weights`` with a LINEAR sampler.

Conventions, chosen so that Blender's importer and three.js's ``GLTFLoader`` read it as
intended:

- **Units: metres** (the glTF convention). facefit works in millimetres, so every position
  and offset is divided by 1000. Axes need no change: facefit's +Y up, face looking +Z,
  +X the subject's left is glTF's +Y up, front facing +Z.
- Target names are in ``mesh.extras.targetNames`` and ``primitive.extras.targetNames``
  (both loaders look there); no target is called ``Basis`` (Blender's name for the base
  shape key), an expression of that name is renamed ``Basis_expression``.
- Per-vertex normals on the base mesh; each morph target carries its ``POSITION`` offsets
  and, by default, its ``NORMAL`` offsets (the change of the unit vertex normals, so
  three.js shades an open mouth or a raised brow correctly; ``target_normals=False`` leaves
  them out: 12 bytes per vertex and target less, see the README for the measured sizes). Plain
  (non-sparse) accessors, with the ``min``/``max`` the spec requires for positions.
- With a head pose (facefit's ``coefficients.csv`` pose columns, see
  :func:`head_pose`), the animation also drives the node's
  ``rotation`` and ``translation`` (metres, in the frames' camera coordinates).
- ``mesh.weights`` (the rest pose) are all zero.

Morph targets are linear. For a model whose expression part is linear at a fixed identity
(linear and multilinear models) they reproduce ``model.instance(identity, ψ)`` exactly; for
any other model they are its expression Jacobian at the neutral expression. The animated
weight of target ``j`` is ``ψ_j − ψ₀_j`` where ``ψ₀ = model.expression_vector(None)`` is the
neutral expression (zero for blendshape models such as ICT or ARKit rigs, so there the glTF
weights are exactly the curves' weights).
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import json
import logging
import urllib.parse
from os import PathLike
from pathlib import Path

import numpy as np
import pygltflib as gl

from facefit._atomic import atomic_path, check_output_file
from facefit.animation.curves import (
    FACEFIT_POSE_NAMES,
    ExpressionCurves,
    check_times,
    check_weights,
)
from facefit.errors import InvalidInputError
from facefit.geometry.mesh import face_cross_products
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

MM_TO_M = 1e-3
_RESERVED_NAMES = {"basis"}


@dataclasses.dataclass(frozen=True)
class GltfResult:
    """What :func:`write_gltf` wrote.

    Attributes
    ----------
    path : Path
        The ``.glb`` or ``.gltf`` file.
    files : list of Path
        Every file written (the ``.gltf`` and its ``.bin`` for a separate buffer).
    n_vertices, n_faces : int
    target_names : list of str
        Morph target names, in target order.
    dropped_targets : list of str
        Expressions left out because their offsets are all zero (``drop_zero_targets``).
    renamed_targets : dict of str to str
        Expressions whose name could not be used as is (``Basis``).
    n_frames : int
    duration : float
        Seconds from the first to the last keyframe.
    size_bytes : int
        Total size of the written files.
    head_pose : bool
        The animation drives the node's rotation and translation.
    target_normals : bool
        The morph targets carry ``NORMAL`` offsets.
    """

    path: Path
    files: list[Path]
    n_vertices: int
    n_faces: int
    target_names: list[str]
    dropped_targets: list[str]
    renamed_targets: dict[str, str]
    n_frames: int
    duration: float
    size_bytes: int
    head_pose: bool = False
    target_normals: bool = True


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(N, 3)``; ``+Z`` where a vertex has no area."""
    v = np.asarray(vertices, dtype=np.float64)
    face_normals = face_cross_products(v, faces)
    normals = np.zeros_like(v)
    for corner in range(3):
        np.add.at(normals, faces[:, corner], face_normals)
    length = np.linalg.norm(normals, axis=1)
    ok = length > 1e-12 * max(1.0, float(np.abs(v).max()) ** 2)
    normals[ok] /= length[ok, None]
    normals[~ok] = (0.0, 0.0, 1.0)
    return normals


def target_normal_deltas(base: np.ndarray, deltas: np.ndarray, faces: np.ndarray,
                         base_normals: np.ndarray | None = None) -> np.ndarray:
    """``NORMAL`` offsets ``(n_targets, N, 3)`` float32 of morph targets.

    For target ``j``: the unit vertex normals of ``base + deltas[j]`` minus those of
    ``base`` (``(N, 3)``), so a loader that adds ``w · offset`` (and renormalises) gets the
    shaded normal of the full target at ``w = 1``.
    """
    if base_normals is None:
        base_normals = vertex_normals(base, faces)
    base_normals = np.asarray(base_normals, dtype=np.float64)
    out = np.empty(deltas.shape, dtype=np.float32)
    for j, delta in enumerate(deltas):  # one vectorised normal computation per target
        if not delta.any():
            out[j] = 0.0
            continue
        out[j] = vertex_normals(base.astype(np.float64) + delta, faces) - base_normals
    return out


def _pose_keys(head_pose, n_frames: int) -> tuple[np.ndarray, np.ndarray] | None:
    """glTF rotation (``(T, 4)`` x, y, z, w, sign-continuous) and translation keys."""
    if head_pose is None:
        return None
    from scipy.spatial.transform import Rotation

    rotvec, translation = (np.asarray(a, dtype=np.float64) for a in head_pose)
    if rotvec.shape != (n_frames, 3) or translation.shape != (n_frames, 3):
        raise InvalidInputError(f"head_pose must be (T, 3) rotation vectors and (T, 3) "
                                f"translations for T = {n_frames} frames, got {rotvec.shape} "
                                f"and {translation.shape}")
    if not (np.isfinite(rotvec).all() and np.isfinite(translation).all()):
        raise InvalidInputError("head pose contains NaN or inf")
    quats = Rotation.from_rotvec(rotvec).as_quat()  # scalar last, as glTF
    # q and -q are the same rotation; flip so neighbours interpolate the short way
    flips = np.r_[1.0, np.sign(np.einsum("ij,ij->i", quats[1:], quats[:-1]) + 1e-300)]
    quats *= np.cumprod(flips)[:, None]
    return quats.astype(np.float32), translation.astype(np.float32)


def target_deltas(model: FaceModel, identity=None) -> np.ndarray:
    """Per-expression vertex offsets ``(n_ex, N, 3)`` in mm at ``identity``."""
    jac = np.asarray(model.expression_jacobian(model.identity_vector(identity), None))
    return np.ascontiguousarray(np.moveaxis(jac, 2, 0))


def _target_names(names: list[str]) -> tuple[list[str], dict[str, str]]:
    renamed = {}
    out = []
    taken = set(names)
    for name in names:
        new = name
        if name.strip().lower() in _RESERVED_NAMES or not name.strip():
            new = f"{name.strip() or 'target'}_expression"
            while new in taken:
                new += "_"
            taken.add(new)
            renamed[name] = new
        out.append(new)
    if len(set(out)) != len(out):
        dupes = sorted({n for n in out if out.count(n) > 1})
        raise InvalidInputError(f"expression names must be unique for glTF targets: {dupes}")
    return out, renamed


class _Packer:
    """Collects arrays into one binary buffer, one 4-byte aligned buffer view each."""

    def __init__(self, gltf: gl.GLTF2):
        self.gltf = gltf
        self.chunks: list[bytes] = []
        self.offset = 0

    def add(self, array: np.ndarray, *, kind: str, component: int, target: int | None = None,
            min_max: bool = False) -> int:
        data = np.ascontiguousarray(array).tobytes()
        view = gl.BufferView(buffer=0, byteOffset=self.offset, byteLength=len(data),
                             target=target)
        self.gltf.bufferViews.append(view)
        pad = -len(data) % 4
        self.chunks.append(data + b"\0" * pad)
        self.offset += len(data) + pad
        count = array.shape[0]
        accessor = gl.Accessor(bufferView=len(self.gltf.bufferViews) - 1, byteOffset=0,
                               componentType=component, count=int(count), type=kind)
        if min_max:
            flat = array.reshape(count, -1)
            accessor.min = flat.min(axis=0).astype(np.float64).tolist()
            accessor.max = flat.max(axis=0).astype(np.float64).tolist()
        self.gltf.accessors.append(accessor)
        return len(self.gltf.accessors) - 1

    def blob(self) -> bytes:
        return b"".join(self.chunks)


def build_gltf(model: FaceModel, weights: np.ndarray, times: np.ndarray, *, identity=None,
               drop_zero_targets: bool = False, name: str | None = None,
               head_pose: tuple[np.ndarray, np.ndarray] | None = None,
               target_normals: bool = True) -> tuple[gl.GLTF2, bytes, dict]:
    """The glTF document and its binary buffer (see :func:`write_gltf` for the arguments).

    Returns
    -------
    gltf : pygltflib.GLTF2
        With one buffer of ``len(blob)`` bytes and no ``uri`` yet.
    blob : bytes
    info : dict
        ``target_names``, ``dropped_targets``, ``renamed_targets``.
    """
    weights = np.asarray(weights, dtype=np.float64)
    pose_keys = _pose_keys(head_pose, len(np.asarray(times).reshape(-1)))
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if weights.ndim != 2 or weights.shape != (times.size, model.n_expression):
        raise InvalidInputError(f"weights must have shape (T, n_ex) = ({times.size}, "
                                f"{model.n_expression}), got {weights.shape}")
    if times.size == 0:
        raise InvalidInputError("an animation needs at least one frame")
    check_weights(weights)
    check_times(times)
    if times[0] < 0:
        raise InvalidInputError(f"animation times must be >= 0 s, the first is {times[0]:.6g}")
    times32 = times.astype(np.float32)
    if np.any(np.diff(times32) <= 0):
        raise InvalidInputError("times are too close together to stay increasing in float32")
    if model.n_expression == 0:
        raise InvalidInputError(f"model {model.name!r} has no expressions to animate")

    base = (model.instance(identity) * MM_TO_M).astype(np.float32)
    deltas = (target_deltas(model, identity) * MM_TO_M).astype(np.float32)
    names, renamed = _target_names(list(model.expression_names))
    for old, new in renamed.items():
        log.warning("expression %r is written as glTF target %r (reserved name)", old, new)
    keep = np.ones(len(names), dtype=bool)
    if drop_zero_targets:
        keep = deltas.reshape(len(names), -1).any(axis=1)
    dropped = [n for n, k in zip(model.expression_names, keep, strict=True) if not k]
    if dropped:
        log.warning("dropped %d morph target(s) whose offsets are all zero: %s",
                    len(dropped), ", ".join(dropped))
    if not keep.any():
        raise InvalidInputError("every morph target is zero; nothing to animate")
    names = [n for n, k in zip(names, keep, strict=True) if k]
    deltas = deltas[keep]
    # Targets are offsets from the neutral expression ψ₀ (zero for blendshape models), so
    # the glTF weight that reproduces instance(θ, ψ) is ψ − ψ₀.
    anim = (weights - model.expression_vector(None))[:, keep].astype(np.float32)

    gltf = gl.GLTF2()
    gltf.asset = gl.Asset(version="2.0", generator="facefit")
    packer = _Packer(gltf)
    index_type = np.uint16 if model.n_vertices < 65535 else np.uint32
    indices = model.faces.astype(index_type).reshape(-1)
    i_index = packer.add(indices, kind=gl.SCALAR,
                         component=gl.UNSIGNED_SHORT if index_type is np.uint16
                         else gl.UNSIGNED_INT, target=gl.ELEMENT_ARRAY_BUFFER)
    i_pos = packer.add(base, kind=gl.VEC3, component=gl.FLOAT, target=gl.ARRAY_BUFFER,
                       min_max=True)
    normals = vertex_normals(base, model.faces).astype(np.float32)
    i_normal = packer.add(normals, kind=gl.VEC3, component=gl.FLOAT, target=gl.ARRAY_BUFFER)
    targets = [{"POSITION": packer.add(d, kind=gl.VEC3, component=gl.FLOAT,
                                       target=gl.ARRAY_BUFFER, min_max=True)}
               for d in deltas]
    if target_normals:
        for target, n in zip(targets, target_normal_deltas(base, deltas, model.faces, normals),
                             strict=True):
            target["NORMAL"] = packer.add(n, kind=gl.VEC3, component=gl.FLOAT,
                                          target=gl.ARRAY_BUFFER)
    i_time = packer.add(times32, kind=gl.SCALAR, component=gl.FLOAT, min_max=True)
    i_weight = packer.add(anim.reshape(-1), kind=gl.SCALAR, component=gl.FLOAT)
    samplers = [gl.AnimationSampler(input=i_time, output=i_weight, interpolation="LINEAR")]
    channels = [gl.AnimationChannel(sampler=0, target=gl.AnimationChannelTarget(
        node=0, path="weights"))]
    if pose_keys is not None:
        for values, path in zip(pose_keys, ("rotation", "translation"), strict=True):
            kind = gl.VEC4 if path == "rotation" else gl.VEC3
            samplers.append(gl.AnimationSampler(
                input=i_time, output=packer.add(values, kind=kind, component=gl.FLOAT),
                interpolation="LINEAR"))
            channels.append(gl.AnimationChannel(
                sampler=len(samplers) - 1,
                target=gl.AnimationChannelTarget(node=0, path=path)))

    extras = {"targetNames": names}
    primitive = gl.Primitive(attributes=gl.Attributes(POSITION=i_pos, NORMAL=i_normal),
                             indices=i_index, mode=gl.TRIANGLES, targets=targets,
                             extras=dict(extras))
    label = name or model.name
    gltf.meshes.append(gl.Mesh(name=label, primitives=[primitive], weights=[0.0] * len(names),
                               extras=dict(extras)))
    gltf.nodes.append(gl.Node(name=label, mesh=0, extras={
        "units": "metres (facefit millimetres / 1000)",
        "expression_names": list(model.expression_names)}))
    gltf.scenes.append(gl.Scene(nodes=[0]))
    gltf.scene = 0
    if pose_keys is not None:  # the rest pose is the first frame's
        gltf.nodes[0].rotation = pose_keys[0][0].astype(np.float64).tolist()
        gltf.nodes[0].translation = pose_keys[1][0].astype(np.float64).tolist()
    gltf.animations.append(gl.Animation(name="expressions", samplers=samplers,
                                        channels=channels))
    blob = packer.blob()
    gltf.buffers.append(gl.Buffer(byteLength=len(blob)))
    return gltf, blob, {"target_names": names, "dropped_targets": dropped,
                        "renamed_targets": renamed}


def write_gltf(model: FaceModel, weights: np.ndarray, times: np.ndarray,
               path: str | PathLike, *, identity=None, drop_zero_targets: bool = False,
               embed_buffer: bool = False, name: str | None = None,
               overwrite: bool = False,
               head_pose: tuple[np.ndarray, np.ndarray] | None = None,
               target_normals: bool = True) -> GltfResult:
    """Write an animated morph-target glTF 2.0 file of ``model``.

    Parameters
    ----------
    model : FaceModel
        Its neutral ``model.instance(identity)`` is the base mesh; each expression becomes a
        morph target.
    weights : (T, n_ex) array_like
        Morph weights per keyframe, in ``model.expression_names`` order (see
        :func:`facefit.animation.curves.map_curves_to_model` for CSV curves).
    times : (T,) array_like
        Keyframe times in seconds, ``>= 0`` and strictly increasing.
    path : str or PathLike
        ``.glb`` (one binary file) or ``.gltf`` (JSON with a ``<stem>.bin`` beside it, or
        the buffer embedded as a data URI with ``embed_buffer=True``).
    identity : (n_id,) array_like, optional, keyword-only
        Identity of the base mesh; defaults to the model's own (the fitted one of a
        personalised model).
    drop_zero_targets : bool, keyword-only
        Leave out expressions whose offsets are all zero (listed in the result and logged).
    embed_buffer : bool, keyword-only
        For ``.gltf``: embed the buffer instead of writing a ``.bin``.
    name : str, optional, keyword-only
        Mesh and node name; defaults to the model's name.
    overwrite : bool, keyword-only
        Replace an existing ``path`` (or ``<stem>.bin``) that facefit did not write; without
        it only an earlier facefit glTF (and the ``.bin`` its ``.gltf`` refers to) is
        replaced. A folder is never replaced.
    head_pose : ((T, 3), (T, 3)) array_like, optional, keyword-only
        Rotation vectors (radians) and translations (metres) of the head per keyframe
        (e.g. :func:`head_pose`): the animation then also drives
        the node's rotation and translation.
    target_normals : bool, keyword-only
        Write ``NORMAL`` offsets in every morph target (default); ``False`` leaves them out
        (smaller file; loaders then shade every expression with the neutral's normals).

    Returns
    -------
    GltfResult

    Notes
    -----
    Positions and offsets are in **metres** (mm / 1000). Files are written atomically: on
    any error nothing is left at ``path``.
    """
    path = Path(path)
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    suffix = path.suffix.lower()
    if suffix not in (".glb", ".gltf"):
        raise InvalidInputError(f"glTF output must end in .glb or .gltf, got {path.name!r}")
    check_gltf_output(path, embed_buffer=embed_buffer, overwrite=overwrite)
    gltf, blob, info = build_gltf(model, weights, times, identity=identity,
                                  drop_zero_targets=drop_zero_targets, name=name,
                                  head_pose=head_pose, target_normals=target_normals)
    files = [path]
    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(atomic_path(path))
        if suffix == ".glb":
            gltf.set_binary_blob(blob)
            tmp.write_bytes(b"".join(gltf.save_to_bytes()))
        else:
            if embed_buffer:
                gltf.buffers[0].uri = ("data:application/octet-stream;base64,"
                                       + base64.b64encode(blob).decode("ascii"))
            else:
                bin_path = path.with_suffix(".bin")
                files.append(bin_path)
                stack.enter_context(atomic_path(bin_path)).write_bytes(blob)
                gltf.buffers[0].uri = urllib.parse.quote(bin_path.name)
            tmp.write_text(gltf.gltf_to_json(), encoding="utf-8")
    size = sum(f.stat().st_size for f in files)
    result = GltfResult(path, files, model.n_vertices, len(model.faces), info["target_names"],
                        info["dropped_targets"], info["renamed_targets"], times.size,
                        float(times[-1] - times[0]), size, head_pose is not None,
                        bool(target_normals))
    log.debug("wrote %s: %d vertices, %d morph targets, %d keyframes (%.2f s), %.1f MB",
             path, result.n_vertices, len(result.target_names), result.n_frames,
             result.duration, size / 1e6)
    return result


def check_gltf_output(path: str | PathLike, *, embed_buffer: bool = False,
                      overwrite: bool = False) -> None:
    """Refuse, before any work, glTF output that would replace a file facefit did not write.

    ``path`` may replace an earlier facefit glTF; a ``.gltf``'s ``<stem>.bin`` may replace
    the buffer file that an earlier facefit ``.gltf`` at ``path`` refers to. Anything else
    that exists needs ``overwrite``; a folder is never replaced.

    Raises
    ------
    facefit._atomic.OutputError
    """
    path = Path(path)
    if path.suffix.lower() not in (".glb", ".gltf"):
        raise InvalidInputError(f"glTF output must end in .glb or .gltf, got {path.name!r}")
    previous = _facefit_gltf_json(path)
    check_output_file(path, overwrite=overwrite, ours=lambda p: previous is not None)
    if path.suffix.lower() == ".gltf" and not embed_buffer:
        bin_path = path.with_suffix(".bin")
        uris = [b.get("uri") for b in (previous or {}).get("buffers", [])
                if isinstance(b, dict)]
        check_output_file(bin_path, overwrite=overwrite,
                          ours=lambda p: urllib.parse.quote(p.name) in uris)


def _facefit_gltf_json(path: Path) -> dict | None:
    """The JSON of ``path`` when it is a glTF written by facefit, else ``None``."""
    try:
        if not path.is_file() or path.stat().st_size > 2**30:
            return None
        data = read_gltf_json(path)
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if isinstance(data, dict) and isinstance(data.get("asset"), dict) \
            and data["asset"].get("generator") == "facefit":
        return data
    return None


def read_gltf_json(path: str | PathLike) -> dict:
    """The JSON part of a ``.gltf`` or ``.glb`` file (for inspection and tests)."""
    data = Path(path).read_bytes()
    if data[:4] == b"glTF":
        length = int.from_bytes(data[12:16], "little")
        return json.loads(data[20:20 + length])
    return json.loads(data)


#: Millimetres per unit of the frames a facefit pose may be in (mm, cm, m).
_MM_PER_UNIT = np.array([1.0, 10.0, 1000.0])


def head_pose(curves: ExpressionCurves) -> tuple[np.ndarray, np.ndarray] | None:
    """The head pose of facefit curves as glTF wants it, or ``None`` without pose columns.

    facefit's pose maps model millimetres into each frame's own units (``scale`` ≈ 1 for a
    frame in mm, 0.001 in metres). The unit of each row is the one that brings the scale
    nearest to 1; the scale itself (a few per cent of size correction) is left out, as the
    rig keeps the model's size.

    Returns
    -------
    rotvec : (T, 3) float64
        Rotation vectors (radians), model frame → frame.
    translation : (T, 3) float64
        Translations in metres.
    """
    if curves.fmt != "facefit" or list(curves.pose_names) != list(FACEFIT_POSE_NAMES):
        return None
    pose = curves.pose
    scale = pose[:, 0]
    if np.any(scale <= 0):
        k = int(np.flatnonzero(scale <= 0)[0])
        raise InvalidInputError(f"{curves.source or 'curves'}: frame {curves.frames[k]!r} has "
                                f"pose scale {scale[k]:g}; it must be positive")
    unit = _MM_PER_UNIT[np.argmin(np.abs(np.log(scale[:, None] * _MM_PER_UNIT[None])), axis=1)]
    return pose[:, 1:4].copy(), pose[:, 4:7] * (unit[:, None] * 1e-3)
