"""How far the automatic scan landmarks are from the truth, and what they cost.

Run: ``python benchmarks/bench_scan_landmarks.py [--persons dperson021_0 dperson021_1 ...]``
(needs the ``[video]`` extra and ``<shared>/data/bench_default``: ``FACEFIT_SHARED`` or
``../shared``).

For every scan of the exact-truth people (made from the default model, so the true position
of every model point is known), the scan is aligned automatically as personalisation does,
MediaPipe's points are detected on its rendering
(:func:`facefit.video.scan_landmarks.detect_scan_landmarks`) and each detected scan point is
compared with the true position of the model point it is mapped to. Printed per scan: the
points kept, their distance to the truth (median, p90; mm) and the detection time; then the
same over all scans, and the time of the alignment the detection follows for comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

import facefit
from facefit.fitting.initialization import judged_automatic_pose
from facefit.fitting.inputs import read_scan_input
from facefit.fitting.personalize import _frame_settings
from facefit.fitting.personalize_options import PersonalizeOptions
from facefit.video.scan_landmarks import detect_scan_landmarks

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEFIT_SHARED", REPO.parent / "shared")).resolve()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--persons", nargs="+",
                        default=["dperson021_0", "dperson021_1", "dperson021_2"])
    args = parser.parse_args()
    model = facefit.load_model("default")
    settings = _frame_settings(PersonalizeOptions())
    errors, detect_s, align_s = [], [], []
    for person in args.persons:
        folder = SHARED / "data" / "bench_default" / person
        info = json.loads((folder / "person.json").read_text())
        for name in info["train"] + info["test"]:
            item = read_scan_input(folder / f"{name}.ply", None, model, units="auto",
                                   position=0)
            t0 = time.perf_counter()
            pose = judged_automatic_pose(model, item, settings)
            t1 = time.perf_counter()
            marks = detect_scan_landmarks(model, item.scan, pose)
            t2 = time.perf_counter()
            align_s.append(t1 - t0)
            detect_s.append(t2 - t1)
            if marks is None:
                print(f"{person}/{name}: no landmarks ({t2 - t1:.2f} s)")
                continue
            truth = np.load(folder / f"{name}.truth.npz")["vertices"] * item.scan.to_mm
            expected = np.einsum("lc,lcd->ld", marks.barycentric, truth[marks.triangles])
            e = np.linalg.norm(marks.points - expected, axis=1)
            errors.append(e)
            print(f"{person}/{name}: {len(marks)} points, median {np.median(e):.2f} mm, "
                  f"p90 {np.percentile(e, 90):.2f} mm ({t2 - t1:.2f} s)")
    every = np.concatenate(errors)
    print(f"all {len(errors)} of {len(detect_s)} scans detected: median {np.median(every):.2f} mm, "
          f"p90 {np.percentile(every, 90):.2f} mm")
    # the first detection starts MediaPipe (about 0.8 s)
    print(f"detection {np.median(detect_s):.2f} s per scan (median; first "
          f"{detect_s[0]:.2f} s), the automatic alignment before it "
          f"{np.median(align_s):.2f} s: ratio {np.median(detect_s) / np.median(align_s):.2f}")


if __name__ == "__main__":
    main()
