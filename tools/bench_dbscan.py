#!/usr/bin/env python3
# Run with the venv's python: .venv/bin/python tools/bench_dbscan.py
"""Benchmark: softtrack.reinit.dbscan (numpy) against scikit-learn's DBSCAN, the one it replaced.

Two seeded point sets like a re-initialization's matches: 938 points, 800 of them around the AC
(normal, 40 px) and the rest anywhere in 640x640 px, at eps 30; and 2000 spread over 640x640 px at
eps 25; min_samples 35 for both. Printed: median and p99 ms of each over 20 calls, the host's
speed (softtrack.bench.host_reference_ms), and whether the labels agree. A benchmark: it asserts
nothing. scikit-learn is imported here only, never by softtrack.
"""

from __future__ import annotations

import time

import numpy as np


def timed(fn, repeats: int = 20):
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ms.append((time.perf_counter() - t0) * 1000.0)
    return out, float(np.median(ms)), float(np.percentile(ms, 99))


def main() -> int:
    from sklearn.cluster import DBSCAN

    from softtrack.bench import host_line, host_reference_ms
    from softtrack.reinit import dbscan

    rng = np.random.default_rng(0)
    cases = [("938 matches, 800 around the AC, eps 30",
              np.vstack([rng.normal([320, 180], 40, (800, 2)), rng.uniform(0, 640, (138, 2))]), 30.0),
             ("2000 points spread over the frame, eps 25", rng.uniform(0, 640, (2000, 2)), 25.0)]
    print(host_line(host_reference_ms()))
    for name, points, eps in cases:
        ours, med, p99 = timed(lambda: dbscan(points, eps, 35))
        theirs, smed, sp99 = timed(lambda: DBSCAN(eps=eps, min_samples=35).fit_predict(points))
        print(f"{name}: softtrack {med:.1f} / {p99:.1f} ms, scikit-learn {smed:.1f} / {sp99:.1f} ms "
              f"(median / p99); labels {'equal' if np.array_equal(ours, theirs) else 'DIFFER'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
