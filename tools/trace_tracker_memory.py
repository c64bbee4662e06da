"""Memory of the tracker core alone over a long run (a leak check without ROS).

    .venv/bin/python tools/trace_tracker_memory.py [SCENE] [--passes 12]

SCENE is a simulator scene folder (default build/soak/exp5_250, which `make soak` makes); its left
frames are fed at 640x360 (the tracker node's input in dvrk.launch), forward then backward, pass
after pass. Prints RSS, the memory tracemalloc sees and the re-initializations so far after each
pass, then the five biggest growths since the third pass. A benchmark: it asserts nothing.
"""

import argparse
import glob
import json
import os
import time
import tracemalloc
from pathlib import Path

import cv2
import numpy as np

from softtrack.config import TrackerConfig
from softtrack.ros.graph import proc_rss_mb
from softtrack.tracker import Tracker

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene", nargs="?", default=str(REPO / "build" / "soak" / "exp5_250"))
    ap.add_argument("--passes", type=int, default=12)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    files = sorted(glob.glob(str(Path(args.scene) / "left" / "*.png")))
    if not files:
        raise SystemExit(f"trace_tracker_memory: no left/*.png in {args.scene}")
    frames = [cv2.resize(cv2.imread(f), (640, 360), interpolation=cv2.INTER_AREA) for f in files]
    order = list(range(len(frames))) + list(range(len(frames) - 2, 0, -1))
    polygon = np.array(json.loads((Path(args.scene) / "polygon.json").read_text())["polygon"], float) * 0.5
    tracker = Tracker(TrackerConfig.preset("realtime", scale=1.0))
    tracker.init(frames[0], polygon)
    tracemalloc.start(10)
    baseline, n = None, 0
    for k in range(args.passes):
        for i in order:
            tracker.update(frames[i])
            n += 1
            time.sleep(0.01)  # let the background worker run, as between camera frames
        if k == 2:
            baseline = tracemalloc.take_snapshot()
        print(f"pass {k}: {n} frames, RSS {proc_rss_mb(os.getpid()):.1f} MB, traced "
              f"{tracemalloc.get_traced_memory()[0] / 1e6:.1f} MB, re-initializations "
              f"{len(tracker.reinit_history)}", flush=True)
    if baseline is not None:
        for stat in tracemalloc.take_snapshot().compare_to(baseline, "traceback")[:5]:
            print(stat)
    tracker.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
