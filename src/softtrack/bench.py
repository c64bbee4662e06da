"""`softtrack bench`: per-frame processing time of the tracker, in both modes.

The input is a 1280x720 sequence made from a real in-vivo frame under a known smooth motion, with a
short black-out every ``--every`` frames and a jump of the view after it, so each black-out forces a
re-initialization.  Frames are fed at ``--fps`` like a camera would (the realtime mode's worker
runs while frames keep arriving).  Printed: per-frame time (median, p99, max) for tracking frames,
for frames during re-initialization and for all frames; the duration of re-initializations; the
machine, and how fast its host is right now (``host_reference_ms``).  ``--param KEY=VALUE`` sets
a tracker parameter in every mode, as `softtrack track --param` does: one build timed with and
without a part (``--param surround_width=0``), back to back on the same host.  A benchmark, not a
test: it asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from typing import Optional

import numpy as np


def register(sub) -> None:
    p = sub.add_parser("bench", help="benchmark per-frame time in realtime and thesis modes",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--every", type=int, default=60, help="a black-out every this many frames")
    p.add_argument("--size", default="1280x720", help="WIDTHxHEIGHT of the input frames")
    p.add_argument("--fps", type=float, default=25.0, help="input rate; 0 = as fast as possible")
    p.add_argument("--modes", default="realtime,templates,thesis",
                   help="realtime, templates (realtime with scene recovery off: every recovery is a "
                        "template re-initialization in the worker), thesis")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="override a tracker parameter of softtrack.config.TrackerConfig in every mode, "
                        "as `softtrack track --param` does (repeatable)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.set_defaults(func=run)


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import cv2
    return (f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}, OpenCV {cv2.__version__}")


def host_reference_ms(repeats: int = 200) -> float:
    """Median time (ms) of a fixed OpenCV workload on one thread: a Lab round trip and a 5x5 blur of
    one seeded 640x360 colour image, what the tracker's pre-processing spends most of its time on.

    A virtual machine's host may be busier at one time than another: the same code then runs
    slower, and a latency figure means little without this one beside it (on the project's 2-core
    VM this workload took 2.8-5.5 ms at different times of one night, 14 Dec 2026). Independent of
    softtrack's code, so that it stays comparable across versions."""
    import cv2
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, not {repeats}")
    image = cv2.GaussianBlur(np.random.default_rng(0).integers(0, 256, (360, 640, 3), dtype=np.uint8),
                             (0, 0), 3.0)
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        times = []
        for _ in range(repeats + 5):  # 5 first calls (allocation, caches) not counted
            t0 = time.perf_counter()
            lab = cv2.cvtColor(image, cv2.COLOR_BGR2LAB)
            cv2.GaussianBlur(cv2.cvtColor(lab, cv2.COLOR_LAB2BGR), (5, 5), 0)
            times.append((time.perf_counter() - t0) * 1000.0)
    finally:
        cv2.setNumThreads(threads)
    return float(np.median(times[5:]))


def host_line(reference_ms: Optional[float] = None) -> str:
    """The machine and the host reference (measured now unless given), as the benchmarks print them."""
    ref = host_reference_ms() if reference_ms is None else reference_ms
    return (f"machine: {machine()}; host reference {ref:.2f} ms "
            f"(softtrack.bench.host_reference_ms: higher = a slower or busier host)")


def stats(values) -> dict:
    v = np.asarray(values, float)
    if len(v) == 0:
        return {"n": 0, "median": None, "p99": None, "max": None}
    return {"n": int(len(v)), "median": round(float(np.median(v)), 2),
            "p99": round(float(np.percentile(v, 99)), 2), "max": round(float(v.max()), 2)}


MODES = {"realtime": ("realtime", {}), "templates": ("realtime", {"scene_recovery": False}),
         "thesis": ("thesis", {})}


def mode_config(mode: str, params: Optional[dict] = None):
    """The TrackerConfig ``bench`` runs ``mode`` with: its preset and MODES' overrides, then
    ``params`` (``--param``, typed and checked as `softtrack track` takes them; ValueError)."""
    from softtrack.config import TrackerConfig

    preset, overrides = MODES[mode]
    return TrackerConfig.from_mapping({"mode": preset, **overrides, **(params or {})})


def run_mode(frames, polygon, mode: str, fps: float, dark=None, params: Optional[dict] = None) -> dict:
    from softtrack.frames import wait_until_due
    from softtrack.tracker import Tracker

    tracker = Tracker(mode_config(mode, params))
    tracking, reinit, all_ms, claimed = [], [], [], [True]
    tracker.init(frames[0], polygon)
    start = time.perf_counter()
    n_reinit_start = 0
    for i, frame in enumerate(frames[1:], 1):
        wait_until_due(start, i, fps)
        before = len(tracker.reinit_history)
        r = tracker.update(frame)
        ran_reinit = mode == "thesis" and len(tracker.reinit_history) > before
        all_ms.append(r.ms)
        claimed.append(r.polygon is not None)
        (reinit if r.phase == "reinit" or ran_reinit else tracking).append(r.ms)
    tracker.close()
    # frames from the first frame after a black-out to the AC claimed again
    lags = []
    if dark is not None:
        for i in range(1, len(frames)):
            if dark[i - 1] and not dark[i]:
                j = i
                while j < len(frames) and not claimed[j] and not dark[j]:
                    j += 1
                if j < len(frames) and claimed[j]:
                    lags.append(j - i)
    history = tracker.reinit_history
    accepted = [o.ms for o in history if o.accepted]
    return {
        "mode": mode,
        "tracking_ms": stats(tracking),
        "reinit_frame_ms": stats(reinit),
        "all_frames_ms": stats(all_ms),
        "reinit_attempts": len(history),
        "reinit_accepted": len(accepted),
        "accepted_reinit_duration_ms": stats(accepted),
        "all_reinit_duration_ms": stats([o.ms for o in history]),
        "scene_recoveries": tracker.scene_recoveries,
        "frames_to_reclaim_after_blackout": stats(lags),
    }


def run(args) -> int:
    from softtrack.cli import UserError
    from softtrack.synthetic import iter_blackout_sequence
    from softtrack.track_cli import parse_params

    try:
        w, h = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        raise UserError(f"--size must be WIDTHxHEIGHT, not {args.size!r}") from None
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad or args.frames < 10 or args.every < 5:
        raise UserError(f"--modes takes {','.join(MODES)}; --frames >= 10; --every >= 5")
    params = parse_params(args.param)
    try:  # checked before the sequence is made: a typo is one line at once, not after a minute
        for mode in modes:
            mode_config(mode, params)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    seq = iter_blackout_sequence(args.frames, (w, h), every=args.every)
    out = {"machine": machine(), "host_reference_ms": host_reference_ms(),
           "input": f"{args.frames} frames {w}x{h} at {args.fps:g} fps, black-out every {args.every}",
           "params": params, "modes": []}
    for mode in modes:
        out["modes"].append(run_mode(seq.frames, seq.polygon, mode, args.fps, seq.blackout, params))
    if args.json:
        print(json.dumps(out))
        return 0
    print(host_line(out["host_reference_ms"]))
    print(f"input:   {out['input']}")
    if params:
        print("params:  " + " ".join(f"{k}={json.dumps(v)}" for k, v in params.items()))
    print(f"{'mode':9} {'frames':22} {'n':>5} {'median ms':>10} {'p99 ms':>9} {'max ms':>9}")
    for m in out["modes"]:
        for key, label in (("tracking_ms", "tracking"), ("reinit_frame_ms", "during re-init"),
                           ("all_frames_ms", "all"), ("accepted_reinit_duration_ms", "re-init (accepted)"),
                           ("all_reinit_duration_ms", "re-init (all tries)")):
            s = m[key]
            fmt = lambda v: "-" if v is None else f"{v:.1f}"
            print(f"{m['mode']:9} {label:22} {s['n']:>5} {fmt(s['median']):>10} {fmt(s['p99']):>9} "
                  f"{fmt(s['max']):>9}")
        lag = m["frames_to_reclaim_after_blackout"]
        print(f"{m['mode']:9} re-initializations: {m['reinit_accepted']} accepted of "
              f"{m['reinit_attempts']} attempts; scene recoveries: {m['scene_recoveries']}; frames to "
              f"re-claim after a black-out: median {lag['median']}, max {lag['max']} ({lag['n']} black-outs)")
    return 0
