"""Speed and accuracy of ``facefit track-video`` on the shared 512×512 clips.

    python benchmarks/bench_video.py [VIDEO ...] [--model default]

Per video: end-to-end frames/s of the command as a user runs it (a fresh process:
start-up, model loading, decoding, MediaPipe, identity estimation, fitting, writing), the
same inside Python (:func:`facefit.track_video`), and beside it the landmark detector's own
time and frames/s (MediaPipe alone, measured within the same run), the decoding time, and
the median per-frame reprojection error. Needs ``pip install "facefit[video]"``.
"""

from __future__ import annotations

import argparse
import glob
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("videos", nargs="*")
    ap.add_argument("--model", default="default")
    args = ap.parse_args()
    import facefit

    videos = args.videos or sorted(glob.glob(str(ROOT.parent / "shared" / "data" / "video"
                                                  / "*.mp4")))
    if not videos:
        sys.exit("no videos given and none under ../shared/data/video")
    exe = shutil.which("facefit") or sys.exit("the facefit command is not on PATH")
    print(f"{'video':10s} {'frames':>6s} {'CLI fps':>8s} {'API fps':>8s} {'detector':>14s} "
          f"{'decode s':>8s} {'fit s':>6s} {'reproj px':>9s}")
    for video in videos:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            subprocess.run([exe, "track-video", video, "--model", args.model, "-o",
                            str(Path(tmp) / "out")], check=True, capture_output=True)
            cli = time.perf_counter() - t0
        t0 = time.perf_counter()
        result = facefit.track_video(args.model, video)
        api = time.perf_counter() - t0
        n = len(result.frames)
        t = result.timings
        errors = [f["reprojection_px"] for f in result.frames if f["status"] == "fitted"]
        print(f"{Path(video).name:10s} {n:6d} {n / cli:8.1f} {n / api:8.1f} "
              f"{t['detector']:5.2f} s {n / t['detector']:5.0f}/s {t['decode']:8.2f} "
              f"{t['fit'] + t['identity']:6.2f} {np.median(errors):9.2f}")


if __name__ == "__main__":
    main()
