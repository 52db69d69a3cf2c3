"""Automatic (no landmarks) and landmark alignment on every bench scan: accuracy and time.

Run: ``python benchmarks/bench_align.py``. The model frame is the ICT-FaceKit light mean
(``ict_light.npz``, cm → mm); the face region selects the model points used. For each scan
the estimated scan → model similarity and the inverse truth pose (``<scan>.json``) are
applied to the scan's 68 landmarks; the median distance between the two (mm) is the error
and ≤ 3 mm counts as a success. Three variants, same run: automatic with the mean shape only,
automatic with 20 identity modes refined jointly with the pose, Umeyama on landmarks (mean
shape), and landmarks as the initial pose followed by the same ICP with modes.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from facefit.geometry.alignment import align_automatically, align_from_landmarks
from facefit.geometry.closest import ClosestPoints
from facefit.geometry.landmarks import read_landmarks
from facefit.geometry.scan import load_scan
from facefit.geometry.transforms import Similarity

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FACEFIT_SHARED", REPO.parent / "shared")).resolve() / "data"
THRESHOLD_MM = 3.0


def main() -> None:
    z = np.load(DATA / "ict_facekit" / "ict_light.npz")
    mean = z["vertices"].astype(np.float64) * 10.0
    faces = z["faces"].astype(np.int64)
    weights = np.zeros(len(mean))
    weights[z["region_face_vertices"]] = 1.0
    basis = np.ascontiguousarray(
        np.transpose(z["identity_basis"][:20], (1, 2, 0)).astype(np.float64) * 10.0)
    lm_ids = z["landmarks_multipie68"].astype(np.int64)
    scans = sorted(p for p in (DATA / "bench").glob("*/*.ply") if ".gt" not in p.name)
    rows = []
    print(f"{'scan':22s} {'load s':>6} {'index s':>7} | {'mean: err mm':>12} {'s':>5} | "
          f"{'+modes: err mm':>14} {'s':>5} | {'landmarks: err mm':>17} | "
          f"{'lmk+ICP+modes: err mm':>21} {'s':>5}")
    for path in scans:
        meta = json.loads(path.with_suffix(".json").read_text())
        t = time.perf_counter()
        scan = load_scan(path)
        t_load = time.perf_counter() - t
        to_file = Similarity(meta["scale"], np.array(meta["rotation"]),
                             meta["scale"] * np.array(meta["translation_mm"]))
        truth = Similarity(scan.to_mm, np.eye(3), np.zeros(3)).compose(to_file).inverse()
        lm = read_landmarks(path.with_name(path.stem + ".lmk68.txt")) * scan.to_mm
        ref = truth.apply(lm)
        t = time.perf_counter()
        index = ClosestPoints.from_scan(scan)
        t_index = time.perf_counter() - t
        out = [path.parent.name + "/" + path.stem, t_load, t_index]
        for basis_k in (None, basis):
            t = time.perf_counter()
            res = align_automatically(scan, mean, faces, model_weights=weights, index=index,
                                      model_basis=basis_k)
            dt = time.perf_counter() - t
            out += [float(np.median(np.linalg.norm(res.transform.apply(lm) - ref, axis=1))), dt]
        est = align_from_landmarks(lm, mean, lm_ids)
        out.append(float(np.median(np.linalg.norm(est.apply(lm) - ref, axis=1))))
        t = time.perf_counter()
        res = align_automatically(scan, mean, faces, model_weights=weights, index=index,
                                  model_basis=basis, model_landmark_ids=lm_ids, scan_landmarks=lm)
        dt = time.perf_counter() - t
        out += [float(np.median(np.linalg.norm(res.transform.apply(lm) - ref, axis=1))), dt]
        rows.append(out)
        print(f"{out[0]:22s} {out[1]:6.2f} {out[2]:7.2f} | {out[3]:12.2f} {out[4]:5.2f} | "
              f"{out[5]:14.2f} {out[6]:5.2f} | {out[7]:17.2f} | {out[8]:21.2f} {out[9]:5.2f}",
              flush=True)
    arr = np.array([r[1:] for r in rows])
    for name, col, tcol in (("mean shape", 2, 3), ("+20 modes", 4, 5), ("landmarks", 6, None),
                            ("lmk+ICP", 7, 8)):
        ok = arr[:, col] <= THRESHOLD_MM
        timing = ""
        if tcol is not None:
            times = arr[:, tcol]
            timing = f", time/scan median {np.median(times):.2f} s max {times.max():.2f} s"
        print(f"{name:10s}: success (≤ {THRESHOLD_MM} mm) {ok.sum()}/{len(ok)}, "
              f"median err {np.median(arr[:, col]):.2f} mm, max {arr[:, col].max():.2f} mm{timing}")
    print(f"load median {np.median(arr[:, 0]):.2f} s, "
          f"index build median {np.median(arr[:, 1]):.2f} s")


if __name__ == "__main__":
    main()
