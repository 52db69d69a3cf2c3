"""Personalisation on the bench people: accuracy at the ground truth, wall time, nricp baseline.

Run: ``python benchmarks/bench_personalize.py [--persons person011_0 ...] [--quick]
[--no-nricp] [--model default|PATH] [--jobs N]``.

For every person in ``<shared>/data/bench`` (``FACEFIT_SHARED`` or ``../shared``), with and
without landmarks, the four training scans listed in ``person.json`` are personalised together.
Per scan the distance from each ``<scan>.gt_narrow.npy`` point to the fitted surface (scan
frame, mm) is summarised for the generic (pass-1) and the personalised (pass-2) fit; the
target (semantics issue; the earlier generic/personalised ratio is retired) is personalised
RMS ≤ 0.5 mm with landmarks and ≤ 0.6 mm without. Vertex correspondence, rest pose and
weights against exact truth: ``bench_semantics.py``.

Per run it also prints where the time went (``result.timings``: loading, alignment, pass 1,
pass 2, metrics; plus writing the output folder, timed here), the time of the kinds of work
across those stages (closest points: queries and index builds of
:class:`facefit.geometry.closest.ClosestPoints`; factorisations: the sparse Cholesky of ``U*``
and its solves; dense products: the joint step's Hessian and gradient, the bounded solves and
the model instances; each timed exclusively, so nested work counts once) and the peak memory
of the process during the run (``VmHWM`` from ``/proc/self/status``, reset before each run
through ``/proc/self/clear_refs``; ``ru_maxrss``, the peak since start, where that is
unavailable), and that of the largest worker process. ``personalize`` spreads per-scan work
over worker processes (``--jobs``, default one per core); the split counts only the work
done in this process, so it is complete with ``--jobs 1``.

Baseline, same run: ``trimesh.registration.nricp_amberg`` with its default step schedule fits
the model's mean mesh (started at facefit's landmark alignment, with the 68 landmarks as its
landmark term, and a 10 mm match threshold since its default of 0.1 is in scan units) to ONE
scan; the ratio printed is facefit's time on all four scans over nricp's time on one.
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from facefit.fitting.metrics import distance_summary, points_to_surface
from facefit.fitting.personalize import personalize
from facefit.geometry.alignment import align_from_landmarks
from facefit.geometry.landmarks import read_landmarks
from facefit.geometry.scan import load_scan
from facefit.models import load_model
from facefit.output.personalization import write_personalization

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEFIT_SHARED", REPO.parent / "shared")).resolve()
BENCH = SHARED / "data" / "bench"
MAX_RMS_MM = {True: 0.5, False: 0.6}   # with / without landmarks
QUICK = {"pass1_iterations": 6, "unanchored_iterations": 6, "pass2_iterations": 4}
NRICP_THRESHOLD_MM = 10.0


class WorkTimer:
    """Exclusive wall time per kind of work, by wrapping the functions that do it.

    A wrapped call pauses the clock of the wrapped call it runs inside, so each second
    counts for exactly one kind (the innermost).
    """

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self._stack: list[list] = []   # [kind, start]

    def wrap(self, owner, name: str, kind: str) -> None:
        """Replace ``owner.name`` by a timed version of it."""
        setattr(owner, name, self.timed(getattr(owner, name), kind))

    def timed(self, inner, kind: str):
        """``inner`` with its calls timed as ``kind`` (and, for a factorisation, the
        solve function it returns)."""
        timer = self

        @functools.wraps(inner)
        def timed(*args, **kwargs):
            now = time.perf_counter()
            if timer._stack:
                top = timer._stack[-1]
                timer.seconds[top[0]] = timer.seconds.get(top[0], 0.0) + now - top[1]
            timer._stack.append([kind, now])
            timer.calls[kind] = timer.calls.get(kind, 0) + 1
            try:
                result = inner(*args, **kwargs)
            finally:
                now = time.perf_counter()
                done = timer._stack.pop()
                timer.seconds[kind] = timer.seconds.get(kind, 0.0) + now - done[1]
                if timer._stack:
                    timer._stack[-1][1] = now
            if kind == "factorisations" and callable(result):
                return timer.timed(result, kind)
            return result

        return timed

    def reset(self) -> None:
        self.seconds.clear()
        self.calls.clear()

    def summary(self) -> str:
        return ", ".join(f"{k} {self.seconds.get(k, 0.0):.1f}" for k in WORK_KINDS)


#: The kinds of work the split reports, besides the stages.
WORK_KINDS = ("closest points", "factorisations", "dense products")


def instrument() -> WorkTimer:
    """Wrap the functions of each kind of work (see the module docstring)."""
    import facefit.fitting.joint as joint
    from facefit.fitting import frame_fit
    from facefit.geometry.closest import ClosestPoints
    from facefit.models.linear import LinearFaceModel

    timer = WorkTimer()
    for name in ("__init__", "moved", "locate", "query", "surface_query", "nearest_vertex"):
        timer.wrap(ClosestPoints, name, "closest points")
    timer.wrap(joint, "factor_spd", "factorisations")
    for name in ("joint_hessian", "joint_gradient"):
        timer.wrap(joint, name, "dense products")
    for module in (joint, frame_fit):   # each imported the bounded solve by name
        timer.wrap(module, "solve_bounded_quadratic", "dense products")
    timer.wrap(LinearFaceModel, "instance", "dense products")
    return timer


def gt_errors(fit, vertices, faces, pose, gt_path: Path) -> np.ndarray:
    """Distances (mm) from the scan's gt_narrow points to a fit given in the model frame."""
    gt = np.load(gt_path) * fit.scan.to_mm
    return points_to_surface(gt, pose.apply(vertices), faces)


def _reset_peak_memory() -> bool:
    """Reset the kernel's peak-RSS counter of this process (Linux); False where it cannot."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def peak_memory_mib(reset: bool) -> float:
    """Peak resident memory (MiB): since the last reset, else since the process started."""
    if reset:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def worker_peak_mib() -> float:
    """Largest peak resident memory (MiB) of a finished worker process since the start
    (pages shared with this process count in both)."""
    import resource

    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024


def run_person(model, person: Path, use_landmarks: bool, options: dict, timer: WorkTimer):
    names = json.loads((person / "person.json").read_text())["train"]
    scans = [person / f"{n}.ply" for n in names]
    landmarks = [person / f"{n}.lmk68.txt" for n in names] if use_landmarks else None
    reset = _reset_peak_memory()
    timer.reset()
    t = time.perf_counter()
    result = personalize(model, scans, landmarks, **options)
    seconds = time.perf_counter() - t
    peak = peak_memory_mib(reset)
    workers = worker_peak_mib()
    work = timer.summary()
    with tempfile.TemporaryDirectory() as folder:
        t = time.perf_counter()
        write_personalization(result, Path(folder) / "out")
        write_s = time.perf_counter() - t
        size = (Path(folder) / "out" / "personalized.npz").stat().st_size / 2**20
    split = ", ".join(f"{k} {v:.1f}" for k, v in result.timings.items())
    print(f"{person.name} ({'with' if use_landmarks else 'without'} landmarks): {seconds:.1f} s "
          f"[{split}; then writing {write_s:.1f} s, personalized.npz {size:.1f} MB]; peak "
          f"memory {peak:.0f} MiB{'' if reset else ' (since start)'}"
          f"{f' (a worker process: {workers:.0f} MiB)' if workers else ''}; of the "
          f"{seconds:.1f} s: "
          f"{work}", flush=True)
    rows = []
    for name, fit in zip(names, result.fits, strict=True):
        gt = person / f"{name}.gt_narrow.npy"
        generic = distance_summary(gt_errors(fit, fit.generic_vertices, model.faces,
                                             fit.generic_pose, gt))
        personal = distance_summary(gt_errors(fit, fit.personalized_vertices,
                                              result.model.faces, fit.pose, gt))
        ok = personal["rms"] <= MAX_RMS_MM[use_landmarks]
        rows.append((name, generic, personal, ok))
    return rows, seconds


def run_nricp(model, person: Path, name: str):
    import trimesh
    from trimesh.registration import nricp_amberg

    scan = load_scan(person / f"{name}.ply")
    lm = read_landmarks(person / f"{name}.lmk68.txt") * scan.to_mm
    ids = model.landmarks["ibug68"]
    pose = align_from_landmarks(lm, model.mean, ids).inverse()
    source = trimesh.Trimesh(pose.apply(model.mean), model.faces, process=False)
    target = trimesh.Trimesh(scan.vertices, scan.faces, process=False)
    defined = ids >= 0
    t = time.perf_counter()
    out = nricp_amberg(source, target, source_landmarks=ids[defined],
                       target_positions=lm[defined], distance_threshold=NRICP_THRESHOLD_MM)
    seconds = time.perf_counter() - t
    gt = np.load(person / f"{name}.gt_narrow.npy") * scan.to_mm
    return distance_summary(points_to_surface(gt, out, model.faces)), seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--persons", nargs="*", default=None,
                        help="bench people (default: all)")
    parser.add_argument("--model", default="default",
                        help="'default' or a model file load_model accepts")
    parser.add_argument("--quick", action="store_true", help="fewer outer iterations")
    parser.add_argument("--no-nricp", action="store_true", help="skip the nricp baseline")
    parser.add_argument("--jobs", type=int, default=None,
                        help="personalize's worker processes (default one per core; the "
                             "split counts only this process's work unless 1)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    persons = ([BENCH / p for p in args.persons] if args.persons
               else sorted(p for p in BENCH.iterdir() if (p / "person.json").is_file()))
    model = load_model(args.model)
    timer = instrument()
    options = dict(QUICK if args.quick else {}, jobs=args.jobs)
    print(f"model {model.name}: {model.n_vertices} vertices, {model.n_identity} identity, "
          f"{model.n_expression} expression; options {options or 'defaults'}")
    header = (f"{'person':13s} {'lmk':3s} {'scan':8s} | {'generic':>7} {'personal':>8} "
              f"{'median':>6} {'p95':>6} | {'result':6s}")
    print("RMS / median / p95 in mm at gt_narrow points (scan frame); PASS = personalised "
          f"RMS <= {MAX_RMS_MM[True]} with landmarks, <= {MAX_RMS_MM[False]} without")
    print(header)
    print("-" * len(header))
    times = {}
    passed = total = 0
    for person in persons:
        for use_landmarks in (True, False):
            rows, seconds = run_person(model, person, use_landmarks, options, timer)
            times[person.name, use_landmarks] = seconds
            for name, generic, personal, ok in rows:
                passed += ok
                total += 1
                print(f"{person.name:13s} {'yes' if use_landmarks else 'no':3s} {name:8s} | "
                      f"{generic['rms']:7.3f} {personal['rms']:8.3f} "
                      f"{personal['median']:6.3f} {personal['p95']:6.3f} | "
                      f"{'PASS' if ok else 'FAIL':6s}")
            print(f"{'':13s} {'':3s} {'time':8s} | {seconds:6.1f} s for {len(rows)} scans")
    print(f"acceptance: {passed}/{total} scans pass -> {'PASS' if passed == total else 'FAIL'}")

    if not args.no_nricp:
        person, name = persons[0], "neutral"
        summary, seconds = run_nricp(model, person, name)
        ours = times[person.name, True]
        print(f"\nnricp_amberg on {person.name}/{name} ({model.n_vertices}-vertex mean, "
              f"landmark start): {seconds:.1f} s, RMS {summary['rms']:.3f} mm, median "
              f"{summary['median']:.3f}, p95 {summary['p95']:.3f}")
        print(f"facefit, 4 scans of {person.name} with landmarks: {ours:.1f} s; "
              f"time ratio facefit(4 scans) / nricp(1 scan) = {ours / seconds:.2f}")


if __name__ == "__main__":
    main()
