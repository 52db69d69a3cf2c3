"""Tracking on the bench people: acceptance (personalised vs identity-only model) and speed.

Run: ``python benchmarks/bench_track.py [--persons person011_0 ...] [--no-landmarks]
[--quick] [--skip-acceptance] [--skip-speed] [--frames 30]``.

(a) ACCEPTANCE (issue 6). For every person in ``<shared>/data/bench`` (``FACEFIT_SHARED``
or ``../shared``) the four training scans of ``person.json`` are personalised with the
default model (with their landmarks unless ``--no-landmarks``), then each held-out scan
(``test0``, ``test1``) is tracked as a one-frame sequence with ``result.model``
(personalised) and ``result.identity_model`` (pass-1 identity, no ``U*``), with and without
the test scan's landmarks. Error: distance from each ``<scan>.gt_narrow.npy`` point to the
tracked surface (scan frame, mm), the mesh as ``track`` writes it by default (with the
frame's detail, :mod:`facefit.fitting.frame_detail`). Acceptance: the personalised RMS is at
least 30% lower than the identity RMS on every test scan.

(b) SPEED, with the first person's personalised model, on this machine:

- bench meshes: the six scans of the person as files (load + ``ClosestPoints`` + fit per
  frame; every scan has its own random pose, so most frames re-initialise), and the same
  six meshes moved into one common head pose with the truth poses (a real expression
  sequence where warm starts apply);
- 20k-point clouds: a random 20k subset of each scan's vertices, (i) one cloud under small
  incremental rigid motions (0.4° and 0.5 mm per frame), (ii) the six scans' clouds in the
  common pose. Each with normals estimated by ``Scan.from_arrays`` (PCA) and with the
  mesh's vertex normals passed along (a ``Scan`` built directly: ``from_arrays`` takes no
  normals). Frames are tracked as one sequence (warm starts).

- 20k-point clouds as PLY files, the way ``facefit track`` and the shared evaluator's
  ``trackfps`` get them: the first test scan's surface sampled afresh per frame (a still
  sequence), with and without the triangles' normals in the file, tracked from the files
  (reading counted). Baselines, same run: every warm frame taking all its iterations
  (``settle_mm=0``: before a settled warm fit stopped early), and the same frames with
  every point's normal and rim computed when the file is read (what loading a cloud did
  before normals and rims were computed per point where the face lands, and before the
  next frame was prepared in a second thread).

Targets (issue 15): 30 frames/s warm on 20k-point clouds with normals, 20 without. Clouds
are tracked without per-frame detail, as ``track`` does by default (with ``detail=True``
they run at about half the rate: 14 frames/s against 29 on the PLY files, 2026-12-23).

Baseline, same run: the same cloud frames each tracked on their own (a fresh automatic
alignment per frame, i.e. re-initialising every frame); the ratio is warm fps / baseline fps.
Where the time goes is printed from perf_counter sections and a cProfile of one sequence.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import logging
import os
import pstats
import time
from pathlib import Path

import numpy as np

from facefit.fitting.metrics import distance_summary, points_to_surface
from facefit.fitting.personalize import personalize
from facefit.fitting.tracking import TrackOptions, track
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.pointcloud import cloud_boundary_mask, estimate_point_normals
from facefit.geometry.scan import Scan, load_scan
from facefit.geometry.transforms import Similarity
from facefit.models import load_model

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEFIT_SHARED", REPO.parent / "shared")).resolve()
BENCH = SHARED / "data" / "bench"
MIN_REDUCTION = 0.30
CLOUD_POINTS = 20_000
TARGET_FPS = {True: 30.0, False: 20.0}  # clouds with / without normals
QUICK = {"pass1_iterations": 6, "unanchored_iterations": 6, "pass2_iterations": 4}


def gt_rms(fit, faces: np.ndarray, gt_path: Path) -> dict:
    """Distance summary (mm) from the gt_narrow points to the tracked surface."""
    gt = np.load(gt_path) * fit.scan.to_mm
    return distance_summary(points_to_surface(gt, fit.pose.apply(fit.vertices), faces))


def acceptance(person: Path, model, use_landmarks: bool, options: dict):
    info = json.loads((person / "person.json").read_text())
    train, tests = info["train"], info["test"]
    t = time.perf_counter()
    result = personalize(model, [person / f"{n}.ply" for n in train],
                         [person / f"{n}.lmk68.txt" for n in train] if use_landmarks else None,
                         **options)
    seconds = time.perf_counter() - t
    rows = []
    for name in tests:
        for with_lmk in (True, False):
            lmk = [person / f"{name}.lmk68.txt"] if with_lmk else None
            stats = {}
            for label, fitted in (("pers", result.model), ("id", result.identity_model)):
                tracked = track(fitted, [person / f"{name}.ply"], landmarks=lmk)
                stats[label] = gt_rms(tracked.frames[0], fitted.faces,
                                      person / f"{name}.gt_narrow.npy")
                stats[label + "_s"] = tracked.seconds
            rows.append((name, with_lmk, stats))
    return result, seconds, rows


def truth_pose(person: Path, name: str) -> Similarity:
    """ICT mm → scan mm of one bench scan (``p_scan = scale (R p + t)``, t in mm)."""
    truth = json.loads((person / f"{name}.json").read_text())
    # loaded scans are in mm whatever the file unit, so only R and t matter here
    return Similarity(1.0, np.array(truth["rotation"]), np.array(truth["translation_mm"]))


def to_common_pose(person: Path, name: str, reference: str, scan: Scan) -> Scan:
    """The scan moved rigidly from its own truth pose into ``reference``'s pose."""
    motion = truth_pose(person, reference).compose(truth_pose(person, name).inverse())
    return Scan(vertices=motion.apply(scan.vertices), faces=scan.faces,
                normals=motion.apply_vectors(scan.normals), path=scan.path,
                boundary_vertices=scan.boundary_vertices, source_indices=scan.source_indices)


def cloud_scan(points: np.ndarray, normals: np.ndarray | None, boundary: np.ndarray | None
               ) -> Scan:
    """A point-cloud Scan in mm; estimated normals when ``normals`` is None."""
    if normals is None:
        return Scan.from_arrays(points)
    return Scan(vertices=points, faces=np.zeros((0, 3), np.int64), normals=normals,
                boundary_vertices=boundary, source_indices=np.arange(len(points)))


def sequence_summary(result, build_s: float, total_s: float, normals: bool = True) -> str:
    """fps of the warm-started frames (scan build + index + fit), first frame, overall."""
    seconds = np.array([f.metrics["seconds"] for f in result.frames])
    warm = ~np.array([f.metrics["reinitialised"] for f in result.frames])
    median = np.median([f.metrics["fit_to_scan"]["median"] for f in result.frames])
    if warm.any():
        per = build_s + float(seconds[warm].mean())
        target = TARGET_FPS[normals]
        verdict = "OK" if 1.0 / per >= target else "BELOW"
        warm_text = (f"{1.0 / per:.2f} frames/s warm [{verdict} target {target:.0f}] "
                     f"({1e3 * build_s:.0f} ms scan build + "
                     f"{1e3 * float(seconds[warm].mean()):.0f} ms index+fit per frame)")
    else:
        warm_text = "no warm-started frame"
    return (f"{warm_text}; {int((~warm).sum())} re-initialised, first frame "
            f"{seconds[0]:.2f} s; overall {len(seconds) / total_s:.2f} frames/s; median "
            f"fit→scan {median:.3f} mm")


def speed(person: Path, model, n_frames: int) -> None:
    names = json.loads((person / "person.json").read_text())
    names = names["train"] + names["test"]
    paths = [person / f"{n}.ply" for n in names]
    print(f"\n=== SPEED on {person.name}: personalised model {model.n_vertices} vertices, "
          f"{model.n_expression} expressions ===")

    # --- bench meshes as files: load + index + fit inside track()
    t = time.perf_counter()
    # each scan has its own random pose: start every frame from its landmarks
    result = track(model, paths, landmarks=[p.with_suffix(".lmk68.txt") for p in paths])
    total = time.perf_counter() - t
    t = time.perf_counter()
    loaded = [load_scan(p) for p in paths]
    t_load = time.perf_counter() - t
    t = time.perf_counter()
    for s in loaded:
        ClosestPoints.from_scan(s)
    t_index = time.perf_counter() - t
    reinit = sum(f.metrics["reinitialised"] for f in result.frames)
    size = np.mean([s.n_vertices for s in loaded])
    print(f"bench meshes as files ({len(paths)} frames, {size:.0f} vertices avg, own random "
          f"poses, landmarks): {len(paths) / total:.2f} frames/s "
          f"[{total:.2f} s: load {t_load:.2f}, index {t_index:.2f}, "
          f"fit {total - t_load - t_index:.2f}; {reinit} re-initialised]")

    # --- the same meshes in one common head pose (warm starts apply)
    common = [to_common_pose(person, n, names[0], s) for n, s in zip(names, loaded, strict=True)]
    t = time.perf_counter()
    result = track(model, common)
    total = time.perf_counter() - t + t_load
    print(f"bench meshes in one common pose (warm starts; load {t_load / len(paths):.2f} s/frame"
          f" counted as scan build): " + sequence_summary(result, t_load / len(paths), total))

    # --- 20k clouds
    rng = np.random.default_rng(0)
    picks = [rng.choice(s.n_vertices, size=min(CLOUD_POINTS, s.n_vertices), replace=False)
             for s in loaded]
    base_pts = common[0].vertices[picks[0]]
    base_nrm = common[0].normals[picks[0]]
    base_bnd = common[0].boundary_vertices[picks[0]]
    centre = base_pts.mean(0)
    motions = [Similarity.from_rotvec(1.0, np.radians(0.4) * k * np.array([0.3, 1.0, 0.2]),
                                      np.zeros(3)) for k in range(n_frames)]
    moved = []
    for k, m in enumerate(motions):
        # small rotation about the head centre plus a 0.5 mm/frame drift
        pts = m.apply(base_pts - centre) + centre + 0.5 * k * np.array([1.0, 0.3, 0.0])
        moved.append((pts, base_nrm @ m.rotation.T, base_bnd))
    real = [(c.vertices[p], c.normals[p], c.boundary_vertices[p])
            for c, p in zip(common, picks, strict=True)]

    for label, frames in (("one cloud, incremental motions", moved),
                          ("six scans' clouds, common pose", real)):
        for normals_label in ("estimated normals", "mesh normals passed"):
            t = time.perf_counter()
            scans = [cloud_scan(p, None if normals_label.startswith("est") else n, b)
                     for p, n, b in frames]
            build = (time.perf_counter() - t) / len(scans)
            t = time.perf_counter()
            result = track(model, scans)
            total = time.perf_counter() - t + build * len(scans)
            print(f"20k clouds, {label}, {normals_label} ({len(scans)} frames): "
                  + sequence_summary(result, build, total, normals_label.startswith("mesh")))
    cloud_files(person, model, n_frames)

    # where the build time goes for a 20k cloud
    pts = moved[0][0]
    t = time.perf_counter()
    normals = estimate_point_normals(pts)
    t_normals = time.perf_counter() - t
    t = time.perf_counter()
    cloud_boundary_mask(pts, normals)
    t_boundary = time.perf_counter() - t
    print(f"20k-cloud scan build: estimate_point_normals {1e3 * t_normals:.0f} ms, "
          f"cloud_boundary_mask {1e3 * t_boundary:.0f} ms")

    # baseline: re-initialise every frame (each frame tracked on its own)
    n_base = min(5, len(moved))
    scans = [cloud_scan(p, n, b) for p, n, b in moved]
    t = time.perf_counter()
    for s in scans[:n_base]:
        track(model, [s])
    base_fps = n_base / (time.perf_counter() - t)
    t = time.perf_counter()
    result = track(model, scans)
    warm = [f.metrics["seconds"] for f in result.frames if not f.metrics["reinitialised"]]
    warm_fps = 1.0 / float(np.mean(warm)) if warm else float("nan")
    print(f"baseline, fresh alignment every frame (mesh normals, {n_base} frames): "
          f"{base_fps:.2f} frames/s; warm-started frames of the same clouds: {warm_fps:.2f} "
          f"frames/s: ratio {warm_fps / base_fps:.1f}x")

    profile = cProfile.Profile()
    profile.enable()
    track(model, [cloud_scan(p, None, None) for p, _, _ in moved])  # build + track
    profile.disable()
    stream = io.StringIO()
    pstats.Stats(profile, stream=stream).sort_stats("tottime").print_stats(12)
    print("cProfile, incremental-motion clouds with estimated normals (scan build + "
          "tracking), top 12 by own time:")
    print("\n".join(line for line in stream.getvalue().splitlines()[6:] if line.strip()))


def _eager(scan: Scan) -> Scan:
    """``scan`` with every point's normal and rim computed now (loading before issue 15)."""
    return Scan(vertices=scan.vertices, faces=scan.faces, normals=scan.normals,
                path=scan.path, units=scan.units, to_mm=scan.to_mm,
                boundary_vertices=scan.boundary_vertices, source_indices=scan.source_indices)


def cloud_files(person: Path, model, n_frames: int) -> None:
    """Clouds from PLY files as the evaluator's ``trackfps`` makes them, against eager
    loading in the same run (warm frames; the first frame's alignment excluded)."""
    import tempfile

    import trimesh

    mesh = trimesh.load(person / "test0.ply", process=False)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as folder:
        for normals in (True, False):
            paths = []
            for k in range(n_frames):
                pts, fid = trimesh.sample.sample_surface(mesh, CLOUD_POINTS,
                                                         seed=int(rng.integers(1 << 30)))
                paths.append(Path(folder) / f"{'n' if normals else 'p'}{k:04d}.ply")
                cloud = (trimesh.Trimesh(pts, np.zeros((0, 3), int), process=False,
                                         vertex_normals=mesh.face_normals[fid])
                         if normals else trimesh.PointCloud(pts))
                cloud.export(paths[-1])
            # baseline: read, then every point's normal and rim, then track
            t = time.perf_counter()
            scans = [_eager(load_scan(p)) for p in paths]
            read = (time.perf_counter() - t) / len(paths)
            result = track(model, scans)
            warm = [f.metrics["seconds"] for f in result.frames
                    if not f.metrics["reinitialised"]]
            rates = {"eager": 1.0 / (read + float(np.mean(warm)))}
            # facefit now: track() reads the files (the next one in a second thread), and
            # a warm fit that has settled stops early; baseline: every warm frame takes
            # all its iterations (settle_mm=0, before the early stop)
            for label, extra in (("per point", {}), ("all iterations", {"settle_mm": 0.0})):
                t = time.perf_counter()
                result = track(model, paths, **extra)
                total = time.perf_counter() - t
                rates[label] = (len(paths) - 1) / (total - result.frames[0].metrics["seconds"])
            target = TARGET_FPS[normals]
            fps = rates["per point"]
            print(f"20k-cloud PLY files, {'with' if normals else 'without'} normals in the "
                  f"file ({n_frames} frames, still sequence): {fps:.1f} frames/s after the "
                  f"first [{'OK' if fps >= target else 'BELOW'} target {target:.0f}]; "
                  f"baselines: every warm frame all {TrackOptions().iterations} iterations "
                  f"{rates['all iterations']:.1f} frames/s (ratio "
                  f"{fps / rates['all iterations']:.2f}x), eager normals and rims "
                  f"{rates['eager']:.1f} frames/s (ratio {fps / rates['eager']:.2f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--persons", nargs="*", help="person folders (default: all)")
    parser.add_argument("--no-landmarks", action="store_true",
                        help="personalise without the training scans' landmarks")
    parser.add_argument("--quick", action="store_true", help=f"personalise with {QUICK}")
    parser.add_argument("--skip-acceptance", action="store_true")
    parser.add_argument("--skip-speed", action="store_true")
    parser.add_argument("--frames", type=int, default=30,
                        help="frames of the incremental-motion cloud sequence")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if not BENCH.is_dir():
        raise SystemExit(f"bench data not found at {BENCH} (set FACEFIT_SHARED)")
    persons = [BENCH / p for p in args.persons] if args.persons else sorted(
        p for p in BENCH.iterdir() if (p / "person.json").is_file())
    model = load_model("default")
    options = QUICK if args.quick else {}
    use_landmarks = not args.no_landmarks
    speed_model = None
    if not args.skip_acceptance:
        print(f"=== ACCEPTANCE: personalised vs identity tracking RMS at gt_narrow (mm); "
              f"personalisation {'with' if use_landmarks else 'without'} landmarks, "
              f"options {options or 'default'} ===")
        print(f"{'person':<13} {'scan':<6} {'track lmk':<9} {'RMS pers':>8} {'med':>6} "
              f"{'p95':>6} {'RMS id':>7} {'reduct.':>8}  verdict")
        all_pass = True
        for person in persons:
            result, seconds, rows = acceptance(person, model, use_landmarks, options)
            if speed_model is None:
                speed_model = result.model
            for name, with_lmk, s in rows:
                p, i = s["pers"], s["id"]
                reduction = 1.0 - p["rms"] / i["rms"]
                ok = reduction >= MIN_REDUCTION
                all_pass &= ok
                print(f"{person.name:<13} {name:<6} {'yes' if with_lmk else 'no':<9} "
                      f"{p['rms']:8.3f} {p['median']:6.3f} {p['p95']:6.3f} {i['rms']:7.3f} "
                      f"{100 * reduction:7.1f}%  {'PASS' if ok else 'FAIL'}")
            per_pers = np.mean([s["pers_s"] for *_, s in rows])
            per_id = np.mean([s["id_s"] for *_, s in rows])
            print(f"{'':13} (personalise {seconds:.1f} s; track {per_pers:.2f} s/frame "
                  f"personalised, {per_id:.2f} identity)")
        print(f"acceptance (≥ {100 * MIN_REDUCTION:.0f}% lower RMS on every test scan): "
              f"{'PASS' if all_pass else 'FAIL'}")
    if not args.skip_speed:
        if speed_model is None:
            person = persons[0]
            names = json.loads((person / "person.json").read_text())["train"]
            speed_model = personalize(
                model, [person / f"{n}.ply" for n in names],
                [person / f"{n}.lmk68.txt" for n in names] if use_landmarks else None,
                **options).model
        speed(persons[0], speed_model, args.frames)


if __name__ == "__main__":
    main()
