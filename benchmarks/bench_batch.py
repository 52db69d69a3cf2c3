"""Batch personalisation throughput: Dask workers against a sequential loop, same run.

Run: ``python benchmarks/bench_batch.py [--repeat 2] [--quick] [--subdivide 1]``.

The six bench people (``<shared>/data/bench/person011_*`` and
``<shared>/data/bench_default/dperson021_*``; ``FACEFIT_SHARED`` or ``../shared``), each
with its four training scans and their landmarks, default options (``--quick``: 6 and 4
iterations), listed ``--repeat`` times (``person011_0``, ``person011_0-r2``, ...), are
personalised three ways, each into its own fresh folder:

1. a sequential loop in this process, as a user would write it:
   ``facefit.personalize`` then ``write_personalization`` per person, in one process
   (``jobs=1``, as a batch worker runs a person; by default ``personalize`` would also
   spread a person's per-scan work over the cores);
2. ``facefit.personalize_many`` on a 1-worker ``LocalCluster``;
3. ``facefit.personalize_many`` on a 2-worker ``LocalCluster``.

Throughput is people per hour of wall time, cluster start included. Peak memory per
worker is the largest ``VmHWM`` a worker process reported after a person (its whole
life: Python, facefit, Dask and the fits). The machine's load average is printed before
and after every phase, and the CPU time each phase got, as cores busy (CPU seconds over
wall seconds): other jobs on the machine skew the ratios, and a phase that got less than
its cores was measured under contention. Acceptance (issue 16):
2 workers reach at least 1.7x the sequential throughput on a 2-core machine.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path

from facefit.batch import Person, peak_rss_mb, personalize_many
from facefit.fitting.personalize import personalize
from facefit.models import load_model
from facefit.output.personalization import write_personalization
from facefit.output.personalization_report import attach_landmarks

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEFIT_SHARED", REPO.parent / "shared")).resolve()
FOLDERS = [SHARED / "data" / "bench" / f"person011_{i}" for i in range(3)] + [
    SHARED / "data" / "bench_default" / f"dperson021_{i}" for i in range(3)]
QUICK = {"pass1_iterations": 6, "pass2_iterations": 4}
TARGET_RATIO = 1.7


def bench_people(repeat: int) -> list[Person]:
    people = []
    for r in range(repeat):
        for folder in FOLDERS:
            train = json.loads((folder / "person.json").read_text())["train"]
            scans = tuple(str(folder / f"{s}.ply") for s in train)
            marks = tuple(str(folder / f"{s}.lmk68.txt") for s in train)
            name = folder.name if r == 0 else f"{folder.name}-r{r + 1}"
            people.append(Person(name, scans=scans, landmarks=marks))
    return people


def load() -> str:
    return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def sequential(people: list[Person], out: Path, options: dict):
    started, cpu = time.perf_counter(), time.process_time()
    model = load_model("default")
    times = []
    for person in people:
        t0 = time.perf_counter()
        # one process (jobs=1), as each batch worker runs: the ratio is the batch's scaling
        result = personalize(model, list(person.scans), list(person.landmarks), jobs=1,
                             **options)
        attach_landmarks(result, list(person.landmarks))
        write_personalization(result, out / person.name)
        times.append(time.perf_counter() - t0)
    return time.perf_counter() - started, times, time.process_time() - cpu


def batch(people: list[Person], out: Path, workers: int, options: dict):
    started, cpu = time.perf_counter(), time.process_time()
    rows = personalize_many(people, out, workers=workers, **options)
    wall = time.perf_counter() - started
    client_cpu = time.process_time() - cpu
    failed = [r for r in rows if r["status"] != "done"]
    if failed:
        raise SystemExit(f"batch failed: {failed}")
    peaks: dict[str, float] = {}
    for row in rows:
        peaks[row["worker"]] = max(peaks.get(row["worker"], 0.0), row["peak_rss_mb"])
    return wall, rows, peaks, client_cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=1, help="list the six people N times")
    parser.add_argument("--quick", action="store_true", help="6 and 4 iterations")
    parser.add_argument("--subdivide", type=int, default=1)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    import distributed  # noqa: F401  (importing it sets its loggers to INFO)

    logging.getLogger("distributed").setLevel(logging.WARNING)
    options = dict(QUICK if args.quick else {}, subdivide=args.subdivide)
    people = bench_people(args.repeat)
    scan_mb = sum(Path(s).stat().st_size for p in people for s in p.scans) / 1e6 / len(people)
    print(f"{len(people)} people, 4 scans each ({scan_mb:.1f} MB of scans per person), "
          f"options {options or 'default'}; {os.cpu_count()} CPUs")
    work = Path(tempfile.mkdtemp(prefix="facefit-bench-batch-"))
    try:
        print(f"sequential loop: {load()}")
        seq_wall, seq_times, seq_cpu = sequential(people, work / "sequential", options)
        seq_rss = peak_rss_mb()
        print(f"  {seq_wall:.1f} s, {3600 * len(people) / seq_wall:.1f} people/h; per person "
              f"{min(seq_times):.1f}-{max(seq_times):.1f} s (mean "
              f"{sum(seq_times) / len(seq_times):.1f}); peak RSS of this process "
              f"{seq_rss:.0f} MB; CPU {seq_cpu / len(people):.1f} s per person, "
              f"{seq_cpu / seq_wall:.2f} cores busy; {load()}")
        results = {}
        for workers in (1, 2):
            print(f"personalize_many, {workers} worker(s): {load()}")
            wall, rows, peaks, client_cpu = batch(people, work / f"dask{workers}", workers,
                                                  options)
            times = [r["seconds"] for r in rows]
            cpu = sum(r["cpu_seconds"] for r in rows)
            results[workers] = wall
            print(f"  {wall:.1f} s, {3600 * len(people) / wall:.1f} people/h; per person "
                  f"{min(times):.1f}-{max(times):.1f} s (mean {sum(times) / len(times):.1f}); "
                  f"peak RSS per worker {', '.join(f'{v:.0f}' for v in peaks.values())} MB; "
                  f"CPU {cpu / len(people):.1f} s per person, {cpu / wall:.2f} of {workers} "
                  f"cores busy; this process (client, scheduler, nannies, index) "
                  f"{client_cpu:.1f} s CPU; {load()}")
        files = [f.stat() for f in (work / "dask2").rglob("*") if f.is_file()]
        size = sum(f.st_size for f in files)
        disk = sum({(f.st_dev, f.st_ino): f.st_size for f in files}.values())
        print(f"output: {size / 1e6 / len(people):.1f} MB per person folder, "
              f"{disk / 1e6 / len(people):.1f} MB per person on disk (hard links counted "
              "once: one plotly.min.js for the batch)")
        for workers, wall in results.items():
            print(f"{workers} worker(s) / sequential throughput: {seq_wall / wall:.2f}x")
        ratio = seq_wall / results[2]
        verdict = "PASS" if ratio >= TARGET_RATIO else "FAIL"
        print(f"{verdict}: 2 workers reach {ratio:.2f}x the sequential throughput "
              f"(target {TARGET_RATIO}x)")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
