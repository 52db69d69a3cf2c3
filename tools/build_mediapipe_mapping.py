"""Build ``src/facefit/models/data/mediapipe_default.csv``: MediaPipe's 468 face-mesh points
as barycentric points on the default model.

    python tools/build_mediapipe_mapping.py
        [--mesh ../shared/data/mediapipe/canonical_face_model.obj]
        [--video ../shared/data/video/d3.mp4 --video ...]
        [-o src/facefit/models/data/mediapipe_default.csv]

Needs the ``[video]`` extra (MediaPipe, PyAV). Steps:

1. MediaPipe's canonical face mesh (``canonical_face_model.obj``, Apache-2.0, centimetres):
   the shape of the points. Its vertex order is *not* the landmark order (the file was
   re-indexed by Apple ModelIO in order of first use; its triangulation also differs from
   ``FACEMESH_TESSELATION``), so each landmark is located on it by geometry:
2. MediaPipe's own points, averaged over the frames of real videos after removing each
   frame's similarity pose, give every landmark index a position; aligned to the canonical
   mesh (similarity ICP) and projected onto its surface, they place landmark ``i`` on the
   canonical face.
3. The default model's identity and a rigid pose (expression neutral, like the canonical
   face) are fitted to the canonical mesh: closest points from the canonical vertices to
   the model's face plus the 51 inner iBUG points (through the MediaPipe → iBUG-68 table)
   against the model's ``ibug68`` landmarks, with the identity's N(0, 1) prior.
4. Each landmark's canonical point is projected onto the fitted model's face: its triangle
   and barycentric coordinates (valid for every identity, since they share the mesh) and
   the distance (``residual_mm``) are written.

Same input, same output (no randomness; rounding to 7 digits).
"""

from __future__ import annotations

import argparse
import glob
from pathlib import Path

import igl
import numpy as np

import facefit
from facefit.geometry.transforms import Similarity, umeyama
from facefit.video.correspondence import MEDIAPIPE_TO_IBUG68, N_MESH_POINTS, mapping_text
from facefit.video.detector import FaceLandmarker
from facefit.video.source import open_video

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


def read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (mm) and triangles of the canonical mesh, in file order."""
    vertices, faces = [], []
    for line in path.read_text().splitlines():
        parts = line.split()
        if parts and parts[0] == "v":
            vertices.append([float(x) for x in parts[1:4]])
        elif parts and parts[0] == "f":
            faces.append([int(x.split("/")[0]) - 1 for x in parts[1:4]])
    return np.array(vertices) * 10.0, np.array(faces, dtype=np.int64)


def mean_detected_shape(videos: list[Path]) -> tuple[np.ndarray, int]:
    """``(468, 3)`` MediaPipe's points averaged over every frame of ``videos`` (pixels, +Y up,
    +Z towards the camera), each frame's similarity pose removed (Procrustes)."""
    shapes = []
    for video in videos:
        with FaceLandmarker() as landmarker:
            for _, _, rgb in open_video(video).frames():
                d = landmarker(rgb)
                if d is not None:
                    shapes.append(d.points[:N_MESH_POINTS] * [1.0, -1.0, -1.0])
    ref = shapes[0]
    for _ in range(3):
        ref = np.mean([umeyama(s, ref).apply(s) for s in shapes], axis=0)
    return ref, len(shapes)


def surface_points(points, vertices, faces):
    d2, fid, closest = igl.point_mesh_squared_distance(points, vertices, faces)
    return np.sqrt(d2), fid.astype(np.int64), closest


def barycentric(points, vertices, faces, fid):
    a, b, c = (vertices[faces[fid, k]] for k in range(3))
    return igl.barycentric_coordinates(points, a, b, c)


def icp_similarity(points, vertices, faces, iterations=60) -> Similarity:
    """Similarity moving ``points`` onto the surface ``(vertices, faces)``."""
    shift = vertices.mean(0) - points.mean(0)
    scale = np.sqrt(((vertices - vertices.mean(0)) ** 2).sum(1).mean()
                    / ((points - points.mean(0)) ** 2).sum(1).mean())
    pose = Similarity(scale, np.eye(3), vertices.mean(0) - scale * points.mean(0))
    del shift
    for _ in range(iterations):
        _, _, closest = surface_points(pose.apply(points), vertices, faces)
        pose = umeyama(points, closest)
    return pose


def fit_model(model, canonical, landmark_points, iterations=40, landmark_weight=1.0):
    """Fit the identity and a rigid pose of ``model`` (expression neutral: the canonical face
    is neutral, and a free jaw or lips let the fit slide the mouth) to the canonical mesh.

    Returns the fitted vertices in the canonical frame and the face triangles used.
    """
    face_set = np.zeros(model.n_vertices, bool)
    face_set[model.regions["face"]] = True
    faces = model.faces[face_set[model.faces].all(axis=1)]
    inner = np.arange(17, 68)
    ids = model.landmarks["ibug68"][inner]
    keep = ids >= 0
    lm_model_ids, lm_target = ids[keep], landmark_points[MEDIAPIPE_TO_IBUG68[inner][keep]]
    theta = np.zeros(model.n_identity)
    # rigid: the identity carries the size (a free scale would trade against it)
    pose = umeyama(model.mean[lm_model_ids], lm_target, with_scale=False)
    basis = model.identity_jacobian()  # (N, 3, n_id)
    w = np.sqrt(landmark_weight)
    for _ in range(iterations):
        verts = model.instance(theta)
        dist, fid, closest = surface_points(canonical, pose.apply(verts), faces)
        bary = barycentric(closest, pose.apply(verts), faces, fid)
        corners = faces[fid][dist < 10.0]
        bary = bary[dist < 10.0]
        inverse = pose.inverse()
        a = np.concatenate([np.einsum("lc,lcdk->ldk", bary, basis[corners]).reshape(-1, len(theta)),
                            w * basis[lm_model_ids].reshape(-1, len(theta))])
        r = np.concatenate([
            (inverse.apply(canonical[dist < 10.0])
             - np.einsum("lc,lcd->ld", bary, verts[corners])).reshape(-1),
            w * (inverse.apply(lm_target) - verts[lm_model_ids]).reshape(-1)])
        theta = theta + np.linalg.solve(a.T @ a + np.eye(len(theta)), a.T @ r - theta)
        verts = model.instance(theta)
        pose = umeyama(np.concatenate([np.einsum("lc,lcd->ld", bary, verts[corners]),
                                       verts[lm_model_ids]]),
                       np.concatenate([canonical[dist < 10.0], lm_target]), with_scale=False)
    verts = pose.apply(model.instance(theta))
    dist, _, _ = surface_points(canonical, verts, faces)
    print(f"fit: canonical vertices to the model's face: median {np.median(dist):.2f} mm, "
          f"p95 {np.percentile(dist, 95):.2f} mm")
    return verts, faces


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mesh", type=Path,
                    default=SHARED / "mediapipe" / "canonical_face_model.obj")
    ap.add_argument("--video", type=Path, action="append")
    ap.add_argument("-o", "--output", type=Path,
                    default=ROOT / "src" / "facefit" / "models" / "data" / "mediapipe_default.csv")
    args = ap.parse_args(argv)
    videos = args.video or [Path(p) for p in sorted(glob.glob(str(SHARED / "video" / "*.mp4")))]
    canonical, canonical_faces = read_obj(args.mesh)
    detected, n_frames = mean_detected_shape(videos)
    print(f"mean MediaPipe shape over {n_frames} frames of {len(videos)} video(s)")
    to_canonical = icp_similarity(detected, canonical, canonical_faces)
    d, _, landmark_points = surface_points(to_canonical.apply(detected), canonical,
                                           canonical_faces)
    print(f"landmarks to the canonical surface: median {np.median(d):.2f} mm, "
          f"max {d.max():.2f} mm")
    model = facefit.load_model("default")
    fitted, faces = fit_model(model, canonical, landmark_points)
    dist, fid, closest = surface_points(landmark_points, fitted, faces)
    bary = barycentric(closest, fitted, faces, fid)
    bary = np.clip(bary, 0.0, None)
    bary /= bary.sum(1, keepdims=True)
    face_index = {tuple(f): k for k, f in enumerate(model.faces.tolist())}
    model_fid = np.array([face_index[tuple(f)] for f in faces[fid].tolist()])
    ibug = model.landmarks["ibug68"]
    mapped = np.einsum("lc,lcd->ld", bary, fitted[model.faces[model_fid]])
    check = np.linalg.norm(mapped[MEDIAPIPE_TO_IBUG68] - fitted[ibug], axis=1)
    print("MediaPipe->iBUG table vs the model's ibug68 on the fit: median "
          f"{np.median(check[17:]):.2f} mm (inner 51), jaw line median "
          f"{np.median(check[:17]):.2f} mm; worst inner: "
          + ", ".join(f"{k}:{check[k]:.1f}" for k in np.argsort(-check[17:])[:5] + 17))
    print(f"landmarks to the fitted model: median {np.median(dist):.2f} mm, "
          f"p95 {np.percentile(dist, 95):.2f} mm, max {dist.max():.2f} mm")
    args.output.write_text(mapping_text(model.faces, model_fid, bary, dist, [
        "MediaPipe face-mesh landmarks 0-467 on facefit's default model, as a triangle of the",
        "model (face; its vertices v0 v1 v2) and barycentric weights b0 b1 b2; residual_mm is",
        "the distance from the landmark's point on MediaPipe's canonical face to the fitted",
        "model. Made by tools/build_mediapipe_mapping.py from MediaPipe's canonical face mesh",
        "(mediapipe/modules/face_geometry/data/canonical_face_model.obj, Copyright Google",
        "LLC, Apache License 2.0, https://www.apache.org/licenses/LICENSE-2.0) and MediaPipe",
        f"0.10.14's own landmarks on {n_frames} video frames; a derived work of that mesh.",
    ]), encoding="utf-8")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
