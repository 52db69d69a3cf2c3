"""Closest-point throughput: facefit's ClosestPoints vs trimesh vs a KD-tree lower bound.

Run: ``python benchmarks/bench_closest.py [scan.ply]`` (default: a bench scan from
``../shared/data``). Prints index build times and queries/s for 5k and 50k queries near the
surface, all measured in the same run, with ratios against ClosestPoints.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from facefit.geometry.closest import ClosestPoints
from facefit.geometry.scan import load_scan

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEFIT_SHARED", REPO.parent / "shared")).resolve()
DEFAULT = SHARED / "data" / "bench"


def timed(fn, repeat: int = 3) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main() -> None:
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT / "person011_1" / "neutral.ply"
    scan = load_scan(path)
    v, f = scan.vertices, scan.faces
    print(f"scan {path.name}: {len(v)} vertices, {len(f)} triangles")
    t_build, index = timed(lambda: ClosestPoints.from_scan(scan), repeat=1)
    t_kd, tree = timed(lambda: cKDTree(v), repeat=1)
    mesh = trimesh.Trimesh(v, f, process=False)
    try:
        import rtree  # noqa: F401 - trimesh.proximity needs it (pip install facefit[bench])
    except ImportError:
        sys.exit("trimesh.proximity needs rtree: pip install 'rtree==1.4.1' (extra 'bench')")
    t_tm = time.perf_counter()
    _ = mesh.triangles_tree  # trimesh's r-tree, built lazily on first query
    t_tm = time.perf_counter() - t_tm
    print(f"build: ClosestPoints {t_build:.3f} s (AABB + KD-tree + borders), "
          f"cKDTree {t_kd:.3f} s, trimesh r-tree {t_tm:.3f} s")
    rng = np.random.default_rng(0)
    print(f"{'queries':>8} {'ClosestPoints q/s':>18} {'trimesh q/s':>12} {'KD vertex q/s':>14} "
          f"{'trimesh/CP':>10} {'KD/CP':>7} {'max |d_CP - d_tm|':>18}")
    for n in (5_000, 50_000):
        q = v[rng.integers(0, len(v), n)] + rng.normal(0, 2.0, (n, 3))
        t_cp, res = timed(lambda q=q: index.query(q))
        t_tmq, (_, d_tm, _) = timed(lambda q=q: trimesh.proximity.closest_point(mesh, q), repeat=1)
        t_kdq, _ = timed(lambda q=q: tree.query(q, workers=-1))
        diff = float(np.max(np.abs(res.distance - d_tm)))
        print(f"{n:>8} {n / t_cp:>18,.0f} {n / t_tmq:>12,.0f} {n / t_kdq:>14,.0f} "
              f"{t_tmq / t_cp:>9.1f}x {t_cp / t_kdq:>6.1f}x {diff:>18.2e}")
    print("(KD/CP = how much slower the full query is than nearest-vertex only)")


if __name__ == "__main__":
    main()
