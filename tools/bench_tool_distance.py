"""Benchmark of the tool distance (softtrack.tool_distance) with 50 000 constraint points.

Prints the k-d tree build (once per constraint cloud) and the per-tip update (query with the
instrument's own points left out), median and p99. Run: .venv/bin/python tools/bench_tool_distance.py

With ``--judge DUMP...`` it instead judges replays against the simulator's truth: the JSON lines
test/rostest/tool_distance_replay.test writes with ``dump:=FILE`` (one per tip message: true and
measured distance), and prints measured - true and, for each candidate ~distance_error, the
false-safe levels (less severe than the truth's, frames within 1 mm of a threshold left out) and
the levels more severe than the truth's: the figures softtrack.tool_distance.DISTANCE_ERROR is
chosen from. E.g. (a 400-frame scene, as the issue judged it)::

    .venv/bin/python -m softtrack simulate exp2 --seed 3 --bag --out /tmp/exp2_400
    rostest softtrack tool_distance_replay.test scene:=/tmp/exp2_400 dump:=/tmp/run1.jsonl
    .venv/bin/python tools/bench_tool_distance.py --judge /tmp/run1.jsonl
"""
import argparse
import json
import time

import numpy as np

from softtrack.bench import machine
from softtrack.tool_distance import DISTANCE_ERROR, ConstraintIndex, assess, level_for

JUDGE_MARGIN = 0.001  # m: frames this close to a threshold are not judged (as the replay test)
AGREE_MARGIN = 0.004  # m: nor counted as needlessly severe this close


def judge(paths, warn=0.015, stop=0.006, errors=(0.0, 0.001, 0.002, 0.003, DISTANCE_ERROR, 0.005)):
    """Prints, per replay dump, measured - true and the levels each candidate error would give."""
    for path in paths:
        rows = [json.loads(l) for l in open(path) if l.strip()]
        if not rows:
            print(f"{path}: no judged message")
            continue
        e = np.array([r["measured"] - r["true"] for r in rows]) * 1e3
        true = np.array([r["true"] for r in rows])
        under_stop = [r["measured"] for r in rows if r["true"] <= stop - JUDGE_MARGIN]
        print(f"{path}: {len(rows)} tip messages; measured - true: median {np.median(e):.2f} mm, "
              f"p99 {np.percentile(e, 99):.2f} mm, max {e.max():.2f} mm; "
              f"where true >= 10 mm max {e[true >= 0.010].max() if (true >= 0.010).any() else float('nan'):.2f} mm; "
              f"largest measured with true <= {(stop - JUDGE_MARGIN) * 1e3:.0f} mm: "
              f"{max(under_stop) * 1e3 if under_stop else float('nan'):.2f} mm")
        for err in errors:
            unsafe = severe = compared = 0
            for r in rows:
                near = min(abs(r["true"] - warn), abs(r["true"] - stop))
                said, truth = level_for(r["measured"], warn, stop, err), level_for(r["true"], warn, stop)
                unsafe += near >= JUDGE_MARGIN and said < truth
                if near >= AGREE_MARGIN:
                    compared += 1
                    severe += said > truth
            print(f"  error {err * 1e3:.1f} mm: {unsafe} false-safe, {severe} of {compared} more severe than the truth")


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
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--judge", nargs="+", metavar="DUMP", help="judge replay dumps instead of timing")
    args = ap.parse_args()
    judge(args.judge) if args.judge else main()
