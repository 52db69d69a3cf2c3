"""Fits that are right, not just close: vertex correspondence, rest pose and weights.

Run: ``python benchmarks/bench_semantics.py [--persons dperson021_0 ...] [--no-landmarks-only |
--landmarks-only]``.

For every person of ``<shared>/data/bench_default`` (people made from the default model, with
the exact truth of every vertex, the rest pose and the expression weights; see its README),
with and without landmarks: the four training scans are personalised together and the two
held-out scans tracked with the personalised model, and printed are

- the **vertex error** of every training fit and tracked scan: distance (mm) of each fitted
  coarse vertex to its true position over the ``face`` region, median and p95; it sees the
  sliding along the surface that surface distances hide;
- the **rest pose**: the personalised model at ψ = 0 against the person's true neutral after a
  best similarity, median and p95 (mm);
- the **expression weights** against the truth: mean absolute error over all units and the
  false activations (> 0.2 where the truth is 0), training and held-out scans.

The issue's targets (semantics issue): vertex median ≤ 0.5 and p95 ≤ 1.5 mm, rest median
≤ 0.3 mm, weights MAE ≤ 0.05 with at most 2 false activations per scan. The independent
evaluation (``../shared/eval/evaluate.py exact``) measures the same through the CLI.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path

import numpy as np

from facefit.fitting.personalize import personalize
from facefit.fitting.tracking import track
from facefit.geometry.transforms import umeyama
from facefit.models import load_model

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEFIT_SHARED", REPO.parent / "shared")).resolve()
BENCH = SHARED / "data" / "bench_default"
FALSE_ON = 0.2


def vertex_error(vertices_mm: np.ndarray, truth_file: Path, to_mm: float) -> np.ndarray:
    """Distances (mm) of fitted coarse vertices (scan frame, mm) to the truth, face region."""
    truth = np.load(truth_file)
    true = truth["vertices"] * to_mm
    return np.linalg.norm(vertices_mm[: len(true)] - true, axis=1)[truth["face"]]


def weight_errors(names, weights, truth_json: Path) -> tuple[float, int]:
    truth = json.loads(truth_json.read_text())["expression"]
    true = np.array([truth.get(n, 0.0) for n in names])
    return float(np.abs(weights - true).mean()), int(((true == 0) & (weights > FALSE_ON)).sum())


def stats(e: np.ndarray) -> str:
    return f"{np.median(e):5.2f} {np.percentile(e, 95):5.2f}"


def run(model, person: Path, use_landmarks: bool) -> None:
    info = json.loads((person / "person.json").read_text())
    train, tests = info["train"], info["test"]
    t0 = time.perf_counter()
    result = personalize(model, [person / f"{n}.ply" for n in train],
                         [person / f"{n}.lmk68.txt" for n in train] if use_landmarks else None)
    seconds = time.perf_counter() - t0
    names = list(model.expression_names)
    tag = f"{person.name:13s} {'yes' if use_landmarks else 'no':3s}"
    for name, fit in zip(train, result.fits, strict=True):
        e = vertex_error(fit.pose.apply(fit.personalized_vertices), person / f"{name}.truth.npz",
                         fit.scan.to_mm)
        mae, false = weight_errors(names, fit.expression, person / f"{name}.json")
        print(f"{tag} {name:8s} | {stats(e)} | {mae:5.3f} {false:3d} | train")
    truth = np.load(person / "neutral.truth.npz")
    to_mm = result.fits[train.index("neutral")].scan.to_mm
    rest, true_rest = result.model.instance()[: len(truth["rest"])], truth["rest"] * to_mm
    face = truth["face"]
    aligned = umeyama(rest[face], true_rest[face]).apply(rest[face])
    print(f"{tag} {'rest':8s} | {stats(np.linalg.norm(aligned - true_rest[face], axis=1))} |"
          f" {'':9s} | rest pose ({seconds:.1f} s personalising)")
    tracked = track(result.model, [person / f"{n}.ply" for n in tests])
    for name, frame in zip(tests, tracked.frames, strict=True):
        e = vertex_error(frame.pose.apply(frame.vertices), person / f"{name}.truth.npz",
                         frame.scan.to_mm)
        mae, false = weight_errors(names, frame.expression, person / f"{name}.json")
        print(f"{tag} {name:8s} | {stats(e)} | {mae:5.3f} {false:3d} | held out")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--persons", nargs="*", default=None)
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--landmarks-only", action="store_true")
    group.add_argument("--no-landmarks-only", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    persons = ([BENCH / p for p in args.persons] if args.persons
               else sorted(p for p in BENCH.iterdir() if (p / "person.json").is_file()))
    modes = [True] if args.landmarks_only else [False] if args.no_landmarks_only else [True,
                                                                                      False]
    model = load_model("default")
    print("vertex error / rest pose: median p95 (mm); weights: MAE, false activations")
    print(f"{'person':13s} {'lmk':3s} {'scan':8s} | {'med':>5} {'p95':>5} | {'mae':>5} "
          f"{'fa':>3} |")
    for person in persons:
        for use_landmarks in modes:
            run(model, person, use_landmarks)


if __name__ == "__main__":
    main()
