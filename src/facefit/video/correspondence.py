"""Where MediaPipe's face-mesh landmarks lie on a face model.

MediaPipe's face landmarker returns 478 points per face: the 468 vertices of its canonical
face mesh and 10 iris points. Two correspondences are known:

- **the default model** (and any model derived from it: personalised, identity fits,
  subdivided): every one of the 468 mesh points as a barycentric point on a model triangle,
  shipped in ``models/data/mediapipe_default.csv`` and made once by
  ``tools/build_mediapipe_mapping.py`` from MediaPipe's canonical face mesh (Apache-2.0;
  see the file's header for the attribution). On a subdivided model the point is carried
  to the fine triangle that holds it, so the personalised offsets ``U*`` count.
- **any other model** with ``ibug68`` landmarks: the 68 iBUG points through the usual
  MediaPipe → iBUG-68 index table (:data:`MEDIAPIPE_TO_IBUG68`).

Points on the face's outline (MediaPipe's face oval, iBUG's jaw line) are silhouette points
that slide over the surface as the head turns; they get a low weight
(:data:`CONTOUR_WEIGHT`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from importlib.resources import files

import numpy as np

from facefit.errors import FacefitError, FileFormatError
from facefit.models.base import FaceModel

log = logging.getLogger(__name__)

#: The shipped mapping of the 468 MediaPipe mesh points onto the default model.
MAPPING_FILE = "mediapipe_default.csv"

#: MediaPipe face-mesh index of each of the 68 iBUG (Multi-PIE) points, in iBUG order: jaw
#: line 0–16 (from the subject's right), brows 17–26, nose 27–35, eyes 36–47, outer lips
#: 48–59, inner lips 60–67. The widely used table (e.g. in many MediaPipe → dlib converters).
MEDIAPIPE_TO_IBUG68 = np.array([
    127, 234, 93, 132, 58, 136, 150, 176, 152, 400, 379, 365, 288, 361, 323, 454, 356,
    70, 63, 105, 66, 107, 336, 296, 334, 293, 300,
    168, 197, 5, 4, 75, 97, 2, 326, 305,
    33, 160, 158, 133, 153, 144, 362, 385, 387, 263, 373, 380,
    61, 39, 37, 0, 267, 269, 291, 405, 314, 17, 84, 181,
    78, 82, 13, 312, 308, 317, 14, 87,
], dtype=np.int64)

#: MediaPipe's face oval (``FACEMESH_FACE_OVAL``): the outline of the face mesh.
FACE_OVAL = np.array([
    10, 21, 54, 58, 67, 93, 103, 109, 127, 132, 136, 148, 149, 150, 152, 162, 172, 176,
    234, 251, 284, 288, 297, 323, 332, 338, 356, 361, 365, 377, 378, 379, 389, 397, 400, 454,
], dtype=np.int64)

#: Weight of a silhouette point relative to an interior one.
CONTOUR_WEIGHT = 0.25
#: Mapped points whose registration residual (mm) exceeds this get a proportionally lower
#: weight (the canonical mesh and the model disagree there).
RESIDUAL_SCALE_MM = 2.0

N_MESH_POINTS = 468


@dataclasses.dataclass(frozen=True)
class LandmarkCorrespondence:
    """Detector points and the model points they correspond to.

    Attributes
    ----------
    detector_ids : (L,) int64
        Indices into the detector's 478 points.
    vertex_ids : (L, 3) int64
        Model vertices of the triangle (or three times one vertex) holding each point.
    barycentric : (L, 3) float64
        Weights of those vertices (rows sum to 1).
    weights : (L,) float64
        Relative confidence of each correspondence (silhouette points low).
    contour : (L,) bool
        Silhouette points.
    source : str
        ``"mediapipe-468"`` or ``"ibug68"``.
    """

    detector_ids: np.ndarray
    vertex_ids: np.ndarray
    barycentric: np.ndarray
    weights: np.ndarray
    contour: np.ndarray
    source: str

    def __len__(self) -> int:
        return len(self.detector_ids)

    def points(self, vertices: np.ndarray) -> np.ndarray:
        """``(L, 3)`` model points for ``vertices (N, 3)`` (or ``(N, 3, K)`` bases)."""
        corners = vertices[self.vertex_ids]  # (L, 3, 3[, K])
        return np.einsum("lc,lc...->l...", self.barycentric, corners)


def _faces_sha256(faces: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(faces, dtype="<i8").tobytes()).hexdigest()


def coarse_faces(faces: np.ndarray) -> np.ndarray:
    """The triangles one midpoint subdivision came from (see
    :func:`facefit.geometry.subdivision.midpoint_subdivision`: fine triangle ``k`` starts at
    coarse corner ``a``, ``F + k`` has ``b`` second, ``2F + k`` has ``c`` third)."""
    n = len(faces) // 4
    return np.stack([faces[:n, 0], faces[n:2 * n, 1], faces[2 * n:3 * n, 2]], axis=1)


def refine_barycentric(face_ids: np.ndarray, bary: np.ndarray, n_coarse_faces: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Carry points ``(face, barycentric)`` on a mesh to its midpoint subdivision.

    A point ``(α, β, γ)`` of coarse triangle ``k = (a, b, c)`` lies in the corner triangle
    ``(a, m_ab, m_ca)`` when ``α ≥ ½`` (coordinates ``(2α−1, 2β, 2γ)``), likewise for ``b``
    and ``c``, else in the middle one ``(m_bc, m_ca, m_ab)`` at ``(1−2α, 1−2β, 1−2γ)``.

    Returns
    -------
    face_ids : (L,) int64
        Fine triangles.
    barycentric : (L, 3) float64
    """
    a, b, c = bary.T
    sub = np.where(a >= 0.5, 0, np.where(b >= 0.5, 1, np.where(c >= 0.5, 2, 3)))
    fine = np.stack([
        np.where(sub == 0, 2 * a - 1, np.where(sub == 3, 1 - 2 * a, 2 * a)),
        np.where(sub == 1, 2 * b - 1, np.where(sub == 3, 1 - 2 * b, 2 * b)),
        np.where(sub == 2, 2 * c - 1, np.where(sub == 3, 1 - 2 * c, 2 * c)),
    ], axis=1)
    fine = np.clip(fine, 0.0, None)
    fine /= fine.sum(axis=1, keepdims=True)
    return sub * n_coarse_faces + np.asarray(face_ids, np.int64), fine


def read_default_mapping(name: str = MAPPING_FILE
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """A shipped mapping (``name`` in ``facefit/models/data``): ``face_ids (468,)``,
    ``barycentric (468, 3)``, ``residual_mm (468,)`` on the default model, and the SHA-256
    of its triangles."""
    path = files("facefit.models") / "data" / name
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise FacefitError(f"{path}: the MediaPipe mapping is missing from this install "
                           f"({exc.strerror or exc})") from None
    sha = next((line.split("=", 1)[1].strip() for line in text.splitlines()
                if line.startswith("# default_faces_sha256=")), None)
    rows = [line for line in text.splitlines() if line and not line.startswith("#")]
    try:
        table = np.array([[float(x) for x in row.split(",")] for row in rows[1:]])
    except ValueError as exc:
        raise FileFormatError(str(path), f"not a mapping table: {exc}") from None
    if sha is None or table.shape != (N_MESH_POINTS, 9) or not np.array_equal(
            table[:, 0], np.arange(N_MESH_POINTS)):
        raise FileFormatError(str(path), "expected a default_faces_sha256 header and 468 rows "
                                         "landmark,face,v0,v1,v2,b0,b1,b2,residual_mm")
    return table[:, 1].astype(np.int64), table[:, 5:8], table[:, 8], sha


def mapping_text(model_faces: np.ndarray, face_ids: np.ndarray, barycentric: np.ndarray,
                 residual_mm: np.ndarray, comments: list[str]) -> str:
    """A mapping file as :func:`read_default_mapping` reads it.

    Parameters
    ----------
    model_faces : (F, 3) int
        The default model's triangles (their SHA-256 goes in the header).
    face_ids : (468,) int
        The triangle holding each MediaPipe mesh point.
    barycentric : (468, 3)
        The point's weights on that triangle's corners.
    residual_mm : (468,)
        Per point, how well the mapping holds (mm); what it means is the caller's to say.
    comments : list of str
        The header's description (without ``#``).
    """
    faces = np.ascontiguousarray(model_faces, dtype="<i8")
    lines = [f"# {line}" for line in comments]
    lines += [f"# default_faces_sha256={_faces_sha256(faces)}",
              "landmark,face,v0,v1,v2,b0,b1,b2,residual_mm"]
    for i in range(N_MESH_POINTS):
        v, b = faces[face_ids[i]], barycentric[i]
        lines.append(f"{i},{face_ids[i]},{v[0]},{v[1]},{v[2]},{b[0]:.7f},{b[1]:.7f},"
                     f"{b[2]:.7f},{residual_mm[i]:.3f}")
    return "\n".join(lines) + "\n"


def default_subdivision_level(model: FaceModel, default_sha: str, max_levels: int = 3
                              ) -> int | None:
    """How many midpoint subdivisions separate ``model``'s mesh from the default model's
    (0 for the same mesh), or ``None`` when it is another mesh."""
    faces = np.asarray(model.faces)
    for level in range(max_levels + 1):
        if _faces_sha256(faces) == default_sha:
            return level
        if len(faces) % 4:
            return None
        faces = coarse_faces(faces)
    return None


def _oval_mask(ids: np.ndarray) -> np.ndarray:
    return np.isin(ids, FACE_OVAL)


def landmark_correspondence(model: FaceModel, *, mapping: str = MAPPING_FILE
                            ) -> LandmarkCorrespondence:
    """The correspondence to use for ``model``.

    ``mapping`` names the shipped mapping of the 468 points onto the default model:
    :data:`MAPPING_FILE` for photographs (video), or
    :data:`facefit.video.scan_landmarks.MAPPING_FILE` for renderings of scans.

    Raises
    ------
    FacefitError
        When the model is neither derived from the default model nor has ``ibug68``
        landmarks.
    """
    face_ids, bary, residual, sha = read_default_mapping(mapping)
    level = default_subdivision_level(model, sha)
    if level is not None:
        n_faces = len(model.faces) // 4 ** level
        for _ in range(level):
            face_ids, bary = refine_barycentric(face_ids, bary, n_faces)
            n_faces *= 4
        ids = np.arange(N_MESH_POINTS)
        contour = _oval_mask(ids)
        weights = np.where(contour, CONTOUR_WEIGHT, 1.0) / (
            1.0 + (residual / RESIDUAL_SCALE_MM) ** 2)
        return LandmarkCorrespondence(ids, np.asarray(model.faces)[face_ids], bary, weights,
                                      contour, "mediapipe-468")
    marks = model.landmarks.get("ibug68")
    if marks is None or len(marks) != 68 or np.count_nonzero(marks >= 0) < 6:
        raise FacefitError(
            f"model {model.name!r} has no landmarks facefit can match to MediaPipe's points: "
            "track-video needs the default model (or one personalised from it) or a model "
            "with 68 'ibug68' landmarks")
    defined = np.flatnonzero(marks >= 0)
    ids = MEDIAPIPE_TO_IBUG68[defined]
    contour = defined <= 16
    vertex_ids = np.repeat(marks[defined, None], 3, axis=1)
    bary = np.tile([1.0, 0.0, 0.0], (len(defined), 1))
    return LandmarkCorrespondence(ids, vertex_ids, bary,
                                  np.where(contour, CONTOUR_WEIGHT, 1.0), contour, "ibug68")
