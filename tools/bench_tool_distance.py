"""Benchmark of the tool distance (softtrack.tool_distance) with 50 000 constraint points.

Prints the k-d tree build (once per constraint cloud) and the per-tip update (query with the
instrument's own points left out), median and p99. Run: .venv/bin/python tools/bench_tool_distance.py
"""
import time

import numpy as np

from softtrack.bench import machine
from softtrack.tool_distance import ConstraintIndex, assess


def main(n_points=50000, runs=200):
    rng = np.random.default_rng(0)
    # a curved tissue patch 30 mm across at 80 mm, as the constraint cloud of a large AC
    xy = rng.uniform(-0.015, 0.015, (n_points, 2))
    z = 0.08 + 0.004 * np.sin(xy[:, 0] * 300) * np.cos(xy[:, 1] * 200)
    pts = np.column_stack([xy, z])
    build, query = [], []
    for _ in range(runs // 10):
        t = time.perf_counter()
        idx = ConstraintIndex(pts)
        build.append((time.perf_counter() - t) * 1e3)
    shaft = np.array([0.0, 0.3, -1.0]) / np.linalg.norm([0.0, 0.3, -1.0])
    for i in range(runs):
        tip = np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), rng.uniform(0.06, 0.079)])
        t = time.perf_counter()
        a = assess(idx, tip, True, 0.0, 0.5, 0.015, 0.006, shaft, 0.0045, 0.2)
        query.append((time.perf_counter() - t) * 1e3)
    f = lambda v: f"median {np.median(v):.3f} ms, p99 {np.percentile(v, 99):.3f} ms"
    print(f"machine: {machine()}")
    print(f"k-d tree build, {n_points} points (once per cloud): {f(build)}")
    print(f"per-tip update (query, instrument excluded), {runs} tips: {f(query)}")
    thin = []
    for _ in range(runs // 10):
        t = time.perf_counter()
        ConstraintIndex(pts, 8000)
        thin.append((time.perf_counter() - t) * 1e3)
    print(f"k-d tree build, {n_points} points thinned to 8000 (the node's default ~max_points): {f(thin)}")


if __name__ == "__main__":
    main()
