"""Build ``src/facefit/models/data/mediapipe_default_scans.csv``: where MediaPipe's 468
face-mesh points land on grey renderings of the default model's own people.

    python tools/build_scan_landmark_mapping.py [--people 80] [--seed 0]
        [-o src/facefit/models/data/mediapipe_default_scans.csv]

Needs the ``[video]`` extra (MediaPipe). :mod:`facefit.video.scan_landmarks` detects
landmarks on a scan by rendering it grey and running MediaPipe on the picture. Where
MediaPipe puts a point on such a picture is not quite where it puts it on a photograph, nor
where the video mapping (``tools/build_mediapipe_mapping.py``, fitted to MediaPipe's
canonical mesh through the iBUG-68 table) says: on renderings of people made from the model
that mapping is 2 mm off at the median, the same way for every person. This tool measures
the mapping instead:

1. ``--people`` people of the default model: identity ``θ ~ N(0, 0.8²)``, half of them
   neutral, the others with 2–4 random expression units at 0.2–0.7 (never gaze or the
   tongue), each seen with a random small turn of the head (up to 8°), as an automatic
   alignment leaves it; skin only (eye cavities and mouth interior are holes, as a scanner
   sees them).
2. Each is rendered and detected exactly as a scan is (same view, lighting, detector and
   lifting: :func:`facefit.video.scan_landmarks.render_and_detect`), and every detected
   point is projected onto that person's face: a triangle and barycentric weights, valid on
   the mean shape too.
3. Per point, the median of its positions carried to the mean face, projected onto the
   mean face's surface, is the mapping; ``residual_mm`` is the median distance of the
   people's positions from it (the point's own scatter, which weighs it at fitting time).

Same input, same output (seeded; rounding to 7 digits).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import igl
import numpy as np

import facefit
from facefit.geometry.transforms import Similarity
from facefit.video.correspondence import N_MESH_POINTS, mapping_text, read_default_mapping
from facefit.video.scan_landmarks import render_and_detect

ROOT = Path(__file__).resolve().parents[1]
OUTPUT = ROOT / "src" / "facefit" / "models" / "data" / "mediapipe_default_scans.csv"
#: Units left out of the random expressions: they move no skin a scan shows well.
SKIPPED_UNITS = ("eyeLook", "tongue")
#: Regions a scanner does not see.
HOLES = ("eye_cavities", "mouth_interior")


def random_person(model, rng) -> tuple[np.ndarray, np.ndarray]:
    theta = rng.normal(0.0, 0.8, model.n_identity)
    psi = model.expression_vector()
    if rng.random() < 0.5:
        usable = [k for k, n in enumerate(model.expression_names)
                  if not n.startswith(SKIPPED_UNITS)]
        for k in rng.choice(usable, size=rng.integers(2, 5), replace=False):
            psi[k] = rng.uniform(0.2, 0.7)
    return theta, psi


def random_turn(centre: np.ndarray, rng, degrees: float = 8.0) -> Similarity:
    """A rotation by up to ``degrees`` about a random axis through ``centre``."""
    axis = rng.normal(size=3)
    angle = np.radians(rng.uniform(0.0, degrees))
    rotation = Similarity.from_rotvec(1.0, angle * axis / np.linalg.norm(axis),
                                      np.zeros(3)).rotation
    return Similarity(1.0, rotation, centre - rotation @ centre)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--people", type=int, default=80)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("-o", "--output", type=Path, default=OUTPUT)
    args = ap.parse_args(argv)
    model = facefit.load_model("default")
    rng = np.random.default_rng(args.seed)
    hole = np.zeros(model.n_vertices, bool)
    for name in HOLES:
        hole[model.regions[name]] = True
    skin = model.faces[~hole[model.faces].any(axis=1)]
    face = np.zeros(model.n_vertices, bool)
    face[model.regions["face"]] = True
    face_faces = model.faces[face[model.faces].all(axis=1)]
    face_index = {tuple(f): k for k, f in enumerate(model.faces.tolist())}
    face_ids = np.array([face_index[tuple(f)] for f in face_faces.tolist()])
    centre = model.mean[model.regions["face"]].mean(axis=0)
    on_mean = [[] for _ in range(N_MESH_POINTS)]
    detected_people = 0
    for _ in range(args.people):
        theta, psi = random_person(model, rng)
        person = model.instance(theta, psi)
        turn = random_turn(centre, rng)
        # the person turned in front of the camera = the camera turned the other way
        found = render_and_detect(model, turn.apply(person), skin)
        if found is None:
            continue
        detected_people += 1
        ids, points = found
        points = turn.inverse().apply(points)
        _, fid, closest = igl.point_mesh_squared_distance(points, person, face_faces)
        a, b, c = (person[face_faces[fid, k]] for k in range(3))
        bary = igl.barycentric_coordinates(closest, a, b, c)
        mean_points = np.einsum("lc,lcd->ld", bary, model.mean[face_faces[fid]])
        for i, p in zip(ids, mean_points, strict=True):
            on_mean[i].append(p)
    print(f"{detected_people} of {args.people} people detected")
    consensus = np.array([np.median(p, axis=0) if p else np.full(3, np.nan)
                          for p in on_mean])
    # a point never seen (on the silhouette or an eye's rim, which the lifting drops) keeps
    # the video mapping's place, with a scatter that gives it no weight
    missing = np.isnan(consensus[:, 0])
    video_faces, video_bary, _, _ = read_default_mapping()
    consensus[missing] = np.einsum("lc,lcd->ld", video_bary[missing],
                                   model.mean[model.faces[video_faces[missing]]])
    _, fid, closest = igl.point_mesh_squared_distance(consensus, model.mean, face_faces)
    a, b, c = (model.mean[face_faces[fid, k]] for k in range(3))
    bary = np.clip(igl.barycentric_coordinates(closest, a, b, c), 0.0, None)
    bary /= bary.sum(axis=1, keepdims=True)
    scatter = np.array([np.median(np.linalg.norm(np.array(p) - q, axis=1)) if p else 99.0
                        for p, q in zip(on_mean, closest, strict=True)])
    print(f"points never seen: {np.flatnonzero(missing).tolist()}")
    print(f"scatter per point: median {np.median(scatter):.2f} mm, "
          f"p90 {np.percentile(scatter, 90):.2f} mm")
    args.output.write_text(mapping_text(model.faces, face_ids[fid], bary, scatter, [
        "MediaPipe face-mesh landmarks 0-467 on grey renderings of facefit's default model,",
        "as a triangle of the model (face; its vertices v0 v1 v2) and barycentric weights",
        "b0 b1 b2; residual_mm is the median distance of each person's point from it (99:",
        "a point never seen, on the silhouette or an eye's rim, left where the video mapping",
        f"puts it). Made by tools/build_scan_landmark_mapping.py from {detected_people} people",
        f"of the model (seed {args.seed}) and MediaPipe 0.10.14's landmarks on their",
        "renderings.",
    ]), encoding="utf-8")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
