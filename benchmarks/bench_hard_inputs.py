"""Harder inputs than the bench: large rotations, junk beside the face, point clouds, outliers.

Run: ``python benchmarks/bench_hard_inputs.py [--person dperson021_0] [--cases pose junk ...]
[--seed 0]``.

Each case transforms the four training scans of a ``<shared>/data/bench_default`` person
(``FACEFIT_SHARED`` or ``../shared``) and its exact truth alike, personalises them without
landmarks with the default model and prints, per scan, the vertex error (distance of each
fitted coarse vertex to its true position over the ``face`` region, median and p95, mm) and
any warnings; a case that facefit refuses prints the error.

Cases (combine them by name, e.g. ``posejunk``):

- ``pose``: an extra rotation about the scan's centre, up to 80° yaw, 50° pitch, 40° roll;
- ``flip``: the scan upside down (180° about the view axis);
- ``junk``: a 250 × 250 mm floor plane 40 mm below the chin and a 60 × 120 × 60 mm box
  beside the head, as separate pieces of the mesh;
- ``cloud``: the scan's bare vertices as an ``.xyz`` point cloud;
- ``outliers``: 5 % more points drawn uniformly in the scan's box grown by 30 % (clouds);
- ``front``, ``side``, ``sideright``: only the triangles facing one camera (ahead, or 50°
  to the subject's left or right; a one-view scan);
- ``noise``: 0.4 mm of Gaussian noise along the normals (the bench has 0.12).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

import facefit
from facefit.errors import FacefitError

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEFIT_SHARED", REPO.parent / "shared")).resolve()


def junk_pieces(centre: np.ndarray, low: float, scale: float):
    """A floor plane under the face and a box beside it: ``[(vertices, faces), ...]``."""
    n = 40
    g = np.linspace(-125, 125, n) * scale
    x, z = np.meshgrid(g, g)
    plane = np.c_[x.ravel() + centre[0], np.full(x.size, low), z.ravel() + centre[2]]
    idx = np.arange(n * n).reshape(n, n)
    quads = np.c_[idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(),
                  idx[1:, 1:].ravel()]
    plane_faces = np.r_[quads[:, [0, 1, 2]], quads[:, [1, 3, 2]]]
    box = trimesh.creation.box(extents=np.array([60, 120, 60]) * scale)
    box.apply_translation(centre + np.array([150, 0, -30]) * scale)
    return [(plane, plane_faces), (np.asarray(box.vertices), np.asarray(box.faces))]


def make_case(case: str, person: Path, names: list[str], folder: Path, rng):
    """The transformed scans (paths) and their truths ``(vertices (N, 3), face ids)``."""
    paths, truths = [], []
    for name in names:
        mesh = trimesh.load(person / f"{name}.ply", process=False)
        v, f = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
        truth = np.load(person / f"{name}.truth.npz")
        tv = truth["vertices"].astype(float)
        scale = 1.0 if np.ptp(v, axis=0).max() > 10 else 1e-3   # file units: mm or m
        if "side" in case or "front" in case:   # what one camera sees (ahead, 50° left/right)
            angle = np.radians(0.0 if "side" not in case else -50.0 if "right" in case
                               else 50.0)
            look = np.array(json.loads((person / f"{name}.json").read_text())["rotation"]) \
                @ [np.sin(angle), 0.0, np.cos(angle)]
            f = f[trimesh.Trimesh(v, f, process=False).face_normals @ look > 0.3]
            used = np.unique(f)
            remap = np.full(len(v), -1)
            remap[used] = np.arange(len(used))
            v, f = v[used], remap[f]
        if "noise" in case:  # 0.4 mm along the normals, 3x the bench's
            normals = trimesh.Trimesh(v, f, process=False).vertex_normals
            v = v + normals * rng.normal(0.0, 0.4 * scale, (len(v), 1))
        c = v.mean(axis=0)
        rotation = np.eye(3)
        if "pose" in case:
            rotation = Rotation.from_euler("yxz", rng.uniform([-80, -50, -40], [80, 50, 40]),
                                           degrees=True).as_matrix()
        if "flip" in case:
            rotation = Rotation.from_euler("z", 180, degrees=True).as_matrix() @ rotation
        v, tv = (v - c) @ rotation.T + c, (tv - c) @ rotation.T + c
        if "junk" in case:
            for pv, pf in junk_pieces(c, v[:, 1].min() - 40 * scale, scale):
                f, v = np.r_[f, pf + len(v)], np.r_[v, pv]
        if "outliers" in case:
            lo, hi = v.min(axis=0), v.max(axis=0)
            v = np.r_[v, rng.uniform(lo - 0.3 * (hi - lo), hi + 0.3 * (hi - lo),
                                     size=(len(v) // 20, 3))]
        if "cloud" in case:
            path = folder / f"{case}_{name}.xyz"
            np.savetxt(path, v, fmt="%.6g")
        else:
            path = folder / f"{case}_{name}.ply"
            trimesh.Trimesh(v, f, process=False).export(path)
        paths.append(path)
        truths.append((tv, truth["face"]))
    return paths, truths


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--person", default="dperson021_0")
    parser.add_argument("--cases", nargs="+",
                        default=["pose", "junk", "posejunk", "cloud", "cloudoutliers"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    person = SHARED / "data" / "bench_default" / args.person
    if not person.is_dir():
        raise SystemExit(f"bench person not found at {person} (set FACEFIT_SHARED)")
    names = json.loads((person / "person.json").read_text())["train"]
    model = facefit.load_model("default")
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases:
            paths, truths = make_case(case, person, names, Path(tmp),
                                      np.random.default_rng(args.seed))
            t0 = time.perf_counter()
            try:
                result = facefit.personalize(model, paths)
            except FacefitError as error:
                print(f"{case}: refused: {error}")
                continue
            print(f"{case}: {time.perf_counter() - t0:.1f} s, warnings: {result.warnings}")
            for fit, name, (tv, face) in zip(result.fits, names, truths, strict=True):
                k = fit.scan.to_mm
                v = fit.pose.apply(fit.personalized_vertices[: len(tv)]) / k
                e = np.linalg.norm(v - tv, axis=1)[face] * k
                print(f"  {name:8s} vertex median {np.median(e):.2f}  p95 "
                      f"{np.percentile(e, 95):.2f} mm")


if __name__ == "__main__":
    main()
