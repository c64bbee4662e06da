"""Benchmark of the simulator: ``python -m softtrack.sim.bench [--scenario exp5] [--frames 100]``.

Prints the median and p99 time per frame and frames/s of (1) rendering a stereo frame with all its
ground truth (both views, depth, AC points, visibility) and (2) the whole ``softtrack simulate``
pipeline, PNG encoding of left, right and depth included (written to a temporary folder).
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

import numpy as np


def _report(label, times_s, cpu_s):
    t = np.asarray(times_s) * 1000.0
    med, p99 = float(np.median(t)), float(np.percentile(t, 99))
    print(f"{label}: median {med:.1f} ms/frame ({1000.0 / med:.1f} frames/s), p99 {p99:.1f} ms, "
          f"over {len(t)} frames; CPU {1000.0 * cpu_s / len(t):.0f} ms/frame (all threads)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m softtrack.sim.bench", description=__doc__.split("\n")[0])
    parser.add_argument("--scenario", default="exp5")
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--size", default="1280x720")
    parser.add_argument("--no-write", action="store_true", help="skip the end-to-end (writing) run")
    args = parser.parse_args(argv)
    width, height = (int(v) for v in args.size.split("x"))
    from .output import SceneWriter
    from .scene import Scene

    print(f"softtrack simulator benchmark: {args.scenario}, {width}x{height}, {args.frames} frames, "
          f"{os.cpu_count()} CPUs, {platform.platform()}")
    t0 = time.perf_counter()
    scene = Scene(args.scenario, seed=0, frames=args.frames, width=width, height=height)
    print(f"scene set-up (texture, surface, AC): {time.perf_counter() - t0:.2f} s")
    try:
        load = os.getloadavg()[0]
        print(f"load average (1 min) before: {load:.2f}  (other processes slow the figures down)")
    except OSError:
        pass
    times = []
    cpu = time.process_time()
    for i in range(args.frames):
        t = time.perf_counter()
        scene.render(i)
        times.append(time.perf_counter() - t)
    _report("render (stereo + ground truth)", times, time.process_time() - cpu)
    if not args.no_write:
        with tempfile.TemporaryDirectory() as out:
            writer = SceneWriter(scene, out)
            times = []
            cpu = time.process_time()
            start = time.perf_counter()
            for i in range(args.frames):
                t = time.perf_counter()
                writer.write(scene.render(i))
                times.append(time.perf_counter() - t)
            writer.close()
            total = time.perf_counter() - start
        _report("render + write PNGs (left, right, depth)", times, time.process_time() - cpu)
        print(f"end to end: {args.frames / total:.1f} frames/s")
    scene.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
