"""Render speed of facefit.render against matplotlib's plot_trisurf, same meshes, same run.

Usage::

    python benchmarks/bench_render.py [--size 480] [--repeats 5]

Meshes are synthetic face-sized relief grids (mm) of ~20k and ~200k triangles. facefit's time
is the median of ``--repeats`` renders (shaded, per-vertex scalars); matplotlib's is one
``plot_trisurf`` figure of the same size drawn to a pixel buffer (Agg), the usual way to get
a picture of a mesh without an OpenGL context. Also timed: a 3-view error heat map with its
colour bar, as written into personalisation reports.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from facefit.output.html import error_heatmap
from facefit.render import render_mesh


def relief_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(n x n) grid over a 160 x 200 mm face-sized area with a smooth bump field."""
    u = np.linspace(-80.0, 80.0, n)
    w = np.linspace(-100.0, 100.0, n)
    x, y = np.meshgrid(u, w)
    z = 60.0 * np.exp(-(x**2 + y**2) / 5000.0) + 4.0 * np.sin(x / 9.0) * np.cos(y / 13.0)
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, 1:].ravel(), i[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return vertices, faces


def time_facefit(vertices, faces, size: int, repeats: int) -> float:
    scalars = vertices[:, 2]
    render_mesh(vertices, faces, scalars=scalars, width=size, height=size)  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        render_mesh(vertices, faces, scalars=scalars, width=size, height=size)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def time_matplotlib(vertices, faces, size: int) -> float:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    start = time.perf_counter()
    fig = Figure(figsize=(size / 100, size / 100), dpi=100)
    FigureCanvasAgg(fig)
    # Full-figure axes with the data's aspect, zoomed so the mesh fills about the same
    # share of the picture as facefit's fitted camera does.
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0), projection="3d")
    ax.plot_trisurf(vertices[:, 0], vertices[:, 1], vertices[:, 2], triangles=faces,
                    cmap="magma", linewidth=0, antialiased=False, shade=True)
    ax.set_box_aspect(np.ptp(vertices, axis=0), zoom=1.45)
    ax.view_init(elev=90, azim=-90)
    ax.set_axis_off()
    fig.canvas.draw()
    np.asarray(fig.canvas.buffer_rgba())
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=480)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    print(f"image {args.size}x{args.size}; facefit median of {args.repeats}, matplotlib once")
    print(f"{'triangles':>10} {'facefit (s)':>12} {'plot_trisurf (s)':>17} {'ratio':>8}")
    for n in (101, 317):  # 20,000 and 199,712 triangles
        vertices, faces = relief_grid(n)
        ours = time_facefit(vertices, faces, args.size, args.repeats)
        theirs = time_matplotlib(vertices, faces, args.size)
        print(f"{len(faces):>10} {ours:>12.3f} {theirs:>17.3f} {theirs / ours:>7.1f}x")

    vertices, faces = relief_grid(101)
    errors = np.abs(vertices[:, 2] - 30.0) / 20.0
    error_heatmap(vertices, faces, errors, vmax_mm=2.0, title="warm-up")
    start = time.perf_counter()
    error_heatmap(vertices, faces, errors, vmax_mm=2.0, title="bench")
    print(f"error_heatmap, 3 views of 360 px + colour bar, {len(faces)} triangles: "
          f"{time.perf_counter() - start:.3f} s")


if __name__ == "__main__":
    main()
