"""Automatic landmarks on a 3D scan: MediaPipe's face mesh on a grey rendering of it.

A scan without a landmark file is rendered, once it is aligned, from the front of the
model's face (orthographic, grey, lit like the reports' pictures); MediaPipe's face
landmarker finds its 468 mesh points in that picture, and each point is lifted back onto the
scan through the rendering's depth buffer. Through the shipped mapping of MediaPipe's mesh
onto the model (:mod:`facefit.video.correspondence`) every lifted point then pairs a scan
point with a point on a model triangle.

These are not precise landmarks (against the exact truth of the 18 bench_default scans:
2.8 mm median, 6.0 mm p90; ``benchmarks/bench_scan_landmarks.py``), but they are never
20 mm wrong the way a surface fit that has closed an open mouth is, so personalisation uses
them to check pass 1 and to guide a second try (:mod:`facefit.fitting.guidance`).

Four checks turn away a false detection: the face MediaPipe finds must be upright (the scan
is rendered with the model's up as the picture's up), its predicted depth must correlate
with the rendered depth (positive for a true view, about -0.9 for the inside of a shell),
its points must lie near the same points of the aligned model (a face read into a head
turned upside down lies 16 mm and more away), and each point must land on the scan away
from its holes and borders, no farther behind than MediaPipe's depth allows (not seen
through a hole).

A point cloud is rendered through the triangles of its points the camera sees
(:func:`front_surface`). Needs the ``[video]`` extra (MediaPipe); :func:`mediapipe_available`
says whether it is installed.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import logging
import os

import numpy as np

from facefit.errors import FacefitError
from facefit.geometry.scan import Scan
from facefit.geometry.transforms import Similarity
from facefit.models.base import FaceModel
from facefit.render import Camera, camera_for, render
from facefit.video.correspondence import (
    N_MESH_POINTS,
    LandmarkCorrespondence,
    landmark_correspondence,
)
from facefit.video.detector import native_stderr_silenced

log = logging.getLogger(__name__)

#: The shipped mapping of MediaPipe's points on renderings of the default model's people
#: (made by ``tools/build_scan_landmark_mapping.py``).
MAPPING_FILE = "mediapipe_default_scans.csv"

#: Side (pixels) of the square rendering MediaPipe looks at: 0.45 mm per pixel over the
#: default model's face; MediaPipe crops and resizes the face to 192 × 192 anyway.
VIEW_PIXELS = 512
#: Free border around the model's face region in the rendering (fraction of the side).
VIEW_MARGIN = 0.12
#: Least rank correlation between MediaPipe's predicted and the rendered depth of the points:
#: measured 0.17-0.93 for true views of the example and bench scans (meshes and clouds),
#: -0.83 to -0.96 for the inside of the same shells.
MIN_DEPTH_CORRELATION = 0.0
#: MediaPipe points that say which way up the face is: forehead top, chin, the outer
#: corners of the subject's right and left eye.
FOREHEAD, CHIN, RIGHT_EYE, LEFT_EYE = 10, 152, 33, 263
#: Largest tilt (degrees) of the detected face in the picture: the scan is rendered upright
#: (model up is picture up), so a face found tilted further is another reading of it (upside
#: down, whose depth correlates as well as the true view's: 0.5-0.7 measured).
MAX_TILT_DEG = 45.0
#: Largest median distance (mm) between the detected points and the same points of the
#: aligned model: measured 3.4-5.2 mm for the example and bench scans, 16-54 mm for faces
#: MediaPipe reads into the same scans turned upside down (upright in the picture).
MAX_MEDIAN_OFFSET_MM = 10.0
#: A lifted point needs its pixel neighbourhood (this many pixels each side) on the scan,
#: within this depth range (mm): points on a hole's rim or a silhouette are dropped.
NEIGHBOURHOOD_PIXELS = 2
MAX_DEPTH_STEP_MM = 4.0
#: Largest gap (mm) between a point's rendered depth and MediaPipe's predicted depth (mapped
#: to the rendering's by a least-squares line): a point seen through a hole lands far behind.
MAX_DEPTH_RESIDUAL_MM = 10.0
#: A cloud's point is on the surface the camera sees when it lies within this depth (mm) of
#: the nearest point in its part of the picture.
FRONT_DEPTH_MM = 5.0
#: Triangles over a cloud with an edge longer than this many median edges span a gap.
MAX_EDGE_FACTOR = 3.0


@dataclasses.dataclass(frozen=True)
class ScanLandmarks:
    """Detected points of one scan and the model points they stand for.

    Attributes
    ----------
    points : (L, 3) float64
        The points on the scan, scan frame (mm).
    triangles : (L, 3) int64
        Model vertices of the triangle holding each point's model counterpart.
    barycentric : (L, 3) float64
        Its weights on those vertices (rows sum to 1).
    weights : (L,) float64
        Relative confidence: lower for points whose place scattered more over the
        calibration's people (the mapping's ``residual_mm``).
    """

    points: np.ndarray
    triangles: np.ndarray
    barycentric: np.ndarray
    weights: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def mediapipe_available() -> bool:
    """Whether MediaPipe (the ``[video]`` extra) is installed."""
    return importlib.util.find_spec("mediapipe") is not None


@functools.cache
def _landmarker(pid: int):
    """One MediaPipe landmarker per process. Keyed by the process id, but a process forked
    from one that has run MediaPipe cannot run it again (it crashes in glibc's allocator):
    call this in the process that owns the work, never in a forked worker."""
    from facefit.video.detector import FaceLandmarker

    return FaceLandmarker(min_detection_confidence=0.3)


def load_landmarker() -> None:
    """Load this process's MediaPipe landmarker now instead of at the first detection
    (about 1.5 s: MediaPipe's import and its models)."""
    _landmarker(os.getpid())


def lift_pixels(rendering, xy: np.ndarray) -> np.ndarray:
    """Scene points ``(P, 3)`` under pixel positions ``xy (P, 2)`` of a rendering; NaN rows
    where the neighbourhood is not all on the surface or spans a depth step."""
    h, w = rendering.depth.shape
    col = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, h - 1)
    r = NEIGHBOURHOOD_PIXELS
    offsets = np.arange(-r, r + 1)
    rows = np.clip(row[:, None, None] + offsets[None, :, None], 0, h - 1)
    cols = np.clip(col[:, None, None] + offsets[None, None, :], 0, w - 1)
    around = rendering.depth[rows, cols].reshape(len(xy), -1)       # (P, (2r+1)²)
    depth = rendering.depth[row, col]
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(around), axis=1) & (
            np.ptp(around, axis=1) <= MAX_DEPTH_STEP_MM)
    camera = rendering.camera
    local = np.stack([(col + 0.5 - 0.5 * w) / camera.pixels_per_unit,
                      (0.5 * h - (row + 0.5)) / camera.pixels_per_unit,
                      -np.where(ok, depth, 0.0)], axis=1)
    points = camera.center + local @ camera.rotation
    points[~ok] = np.nan
    return points


def view_camera(model: FaceModel) -> Camera:
    """The camera MediaPipe's picture is taken with: the model's face from the front."""
    region = model.regions.get("face")
    framed = model.mean if region is None else model.mean[region]
    return camera_for(framed, view="front", width=VIEW_PIXELS, height=VIEW_PIXELS,
                      margin=VIEW_MARGIN)


def front_surface(points: np.ndarray, camera: Camera) -> np.ndarray:
    """Triangles ``(F, 3)`` over the points of a cloud ``(P, 3)`` that ``camera`` sees.

    A point is seen when it lies within :data:`FRONT_DEPTH_MM` of the nearest point in its
    cell of the picture (4 × 4 pixels), which drops the back of the head and what is behind
    the face; the seen points are triangulated in the picture's plane (Delaunay) and
    triangles with an edge longer than :data:`MAX_EDGE_FACTOR` times the median edge are
    dropped (they span a hole or the outline).
    """
    from scipy.spatial import Delaunay

    xy, depth = camera.project(points)
    inside = np.all((xy >= 0) & (xy < [camera.width, camera.height]), axis=1)
    ids = np.flatnonzero(inside)
    if len(ids) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    cell = (xy[ids] // 4).astype(np.int64)
    key = cell[:, 1] * (camera.width // 4 + 1) + cell[:, 0]
    nearest = np.full(key.max() + 1, np.inf)
    np.minimum.at(nearest, key, depth[ids])
    ids = ids[depth[ids] <= nearest[key] + FRONT_DEPTH_MM]
    if len(ids) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    triangles = ids[Delaunay(xy[ids]).simplices]
    edges = np.linalg.norm(points[triangles] - points[np.roll(triangles, 1, axis=1)], axis=2)
    longest = edges.max(axis=1)
    return triangles[longest <= MAX_EDGE_FACTOR * np.median(edges)].astype(np.int64)


def render_and_detect(model: FaceModel, vertices: np.ndarray, faces: np.ndarray,
                      name: str = "scan") -> tuple[np.ndarray, np.ndarray] | None:
    """MediaPipe's mesh points on a surface in the model frame, seen from the model's front.

    Parameters
    ----------
    model : FaceModel
        Frames the picture (its ``face`` region, or the whole mean).
    vertices : (V, 3), faces : (F, 3)
        The surface, model frame (mm).
    name : str
        For the log.

    Returns
    -------
    (ids (P,) int64, points (P, 3) float64) or None
        The mesh points (of the 468) that land on the surface away from its holes and
        borders, model frame (mm); ``None`` when MediaPipe finds no face, the face it finds
        is not upright or not the surface's (depth check), or fewer than 20 points land.
    """
    camera = view_camera(model)
    picture = render(vertices, faces, camera=camera, color=(0.75, 0.75, 0.75))
    landmarker = _landmarker(os.getpid())
    with native_stderr_silenced():
        landmarker.reset()   # a still picture: detect, do not track from the last one
        detection = landmarker(picture.image)
    if detection is None:
        log.info("%s: MediaPipe found no face in the scan's rendering", name)
        return None
    xy = detection.points[:, :2]
    up = xy[FOREHEAD] - xy[CHIN]                 # pixels, y down: upright is (0, -1)
    across = xy[LEFT_EYE] - xy[RIGHT_EYE]        # the subject's left is the picture's right
    tilt = np.degrees(np.arctan2(abs(up[0]), -up[1]))
    if not (tilt <= MAX_TILT_DEG and across[0] > 0):
        log.info("%s: MediaPipe's face is not upright in the scan's rendering (tilt %.0f°)",
                 name, tilt)
        return None
    ids = np.arange(N_MESH_POINTS)
    points = lift_pixels(picture, xy[ids])
    on_surface = np.all(np.isfinite(points), axis=1)
    if np.count_nonzero(on_surface) < 20:
        log.info("%s: only %d of MediaPipe's points land on the scan", name,
                 np.count_nonzero(on_surface))
        return None
    ids, points = ids[on_surface], points[on_surface]
    rendered_depth = camera.project(points)[1]
    predicted = detection.points[ids, 2]
    # ranks: the few points seen through an eye or the mouth land far behind the face
    correlation = float(np.corrcoef(np.argsort(np.argsort(predicted)),
                                    np.argsort(np.argsort(rendered_depth)))[0, 1])
    if not correlation >= MIN_DEPTH_CORRELATION:
        log.info("%s: MediaPipe's face is not the scan's (depth correlation %.2f)", name,
                 correlation)
        return None
    # a point seen through a hole lands on what lies behind it: far off MediaPipe's depth
    line = np.polyfit(predicted, rendered_depth, 1)
    near = np.abs(np.polyval(line, predicted) - rendered_depth) <= MAX_DEPTH_RESIDUAL_MM
    log.debug("%s: %d of MediaPipe's points on the scan (depth correlation %.2f)", name,
              np.count_nonzero(near), correlation)
    return ids[near], points[near]


def detect_scan_landmarks(model: FaceModel, scan: Scan, pose: Similarity
                          ) -> ScanLandmarks | None:
    """MediaPipe's face-mesh points on ``scan``, seen from the front of the posed model.

    Parameters
    ----------
    model : FaceModel
        The default model or one derived from it (for those the mapping of MediaPipe's mesh
        on renderings, :data:`MAPPING_FILE`, is known).
    scan : Scan
        A mesh or a point cloud (mm).
    pose : Similarity
        Model frame → scan frame, roughly right (the automatic alignment's).

    Returns
    -------
    ScanLandmarks or None
        ``None`` when :func:`render_and_detect` finds nothing, or when what it finds lies
        far from the posed model (:data:`MAX_MEDIAN_OFFSET_MM`).

    Raises
    ------
    FacefitError
        When MediaPipe is not installed or the model is not derived from the default model.
    """
    correspondence = scan_correspondence(model)
    vertices = pose.inverse().apply(scan.vertices)
    faces = front_surface(vertices, view_camera(model)) if scan.is_point_cloud else scan.faces
    if len(faces) == 0:
        return None
    found = render_and_detect(model, vertices, faces, str(scan.path or "scan"))
    if found is None:
        return None
    ids, points = found
    row = np.full(N_MESH_POINTS, -1)
    row[correspondence.detector_ids] = np.arange(len(correspondence))
    keep = row[ids] >= 0
    ids, points = ids[keep], points[keep]
    rows = row[ids]
    keep = ~correspondence.contour[rows]   # silhouette points slide over the surface
    rows, points = rows[keep], points[keep]
    expected = np.einsum("lc,lcd->ld", correspondence.barycentric[rows],
                         model.mean[correspondence.vertex_ids[rows]])
    offset = float(np.median(np.linalg.norm(points - expected, axis=1)))
    if not offset <= MAX_MEDIAN_OFFSET_MM:
        log.info("%s: MediaPipe's face is not where the aligned model's is (median %.1f mm "
                 "away)", scan.path or "scan", offset)
        return None
    return ScanLandmarks(pose.apply(points), correspondence.vertex_ids[rows],
                         correspondence.barycentric[rows], correspondence.weights[rows])


def scan_correspondence(model: FaceModel) -> LandmarkCorrespondence:
    """MediaPipe's points on renderings of ``model`` (:data:`MAPPING_FILE`).

    Raises
    ------
    FacefitError
        When ``model`` is not derived from the default model.
    """
    correspondence = landmark_correspondence(model, mapping=MAPPING_FILE)
    if correspondence.source != "mediapipe-468":
        raise FacefitError(f"model {model.name!r} is not derived from the default model: "
                           "automatic scan landmarks need the default model's mapping")
    return correspondence
