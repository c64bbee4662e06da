#!/usr/bin/env python3
# Run with the venv's python: .venv/bin/python tools/tracker_errors.py real4 --frames 30-112
"""How far the tracker's own trackers are from the tissue they should follow, on a real-texture
scene (softtrack.sim.realwarp), whose forward map gives every tissue point's true place.

    .venv/bin/softtrack simulate real4 --out /tmp/real4 --quiet
    .venv/bin/python tools/tracker_errors.py real4 --scene-dir /tmp/real4 [--frames 30-112]
                                            [--seed 0] [--param KEY=VALUE] [--every 1]

The realtime tracker runs on the scene's frames (read from ``--scene-dir``, as `softtrack simulate`
wrote them with the same ``--seed``), fed at 25 fps like `softtrack track`. A tracker's true place
in frame i is the forward map of its reference position (the track's reference frame is frame 0
for the surgeon's own track, so the tool follows that track only and stops at its first loss).
Per frame (every N-th with ``--every``): the Jaccard of the claimed AC, the instrument's true
share of the AC, live trackers, their error (px at the processing scale: median, 90th percentile,
max), how many are more than 2 px off, and of those how many voted on the frame's motion (the
motion model's inliers). Then, for the trackers that went more than 2 px off within
``--frames``: how (in one frame by more than 1.5 px, slowly, or already so when started) and
whether the composited instrument was within an LK window of them then. A diagnostic: it asserts
nothing.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

import softtrack.track as track_module
from softtrack.config import TrackerConfig
from softtrack.frames import wait_until_due
from softtrack.geometry import polygon_jaccard
from softtrack.instruments import on_mask
from softtrack.sim import realwarp
from softtrack.track_cli import UserError, parse_params, read_polygon_file
from softtrack.tracker import Tracker

BAD_PX = 2.0  #: a tracker this far from its tissue (processing px) is off
JUMP_PX = 1.5  #: an error growing by this much in one frame is a jump, not drift


def frame_range(text: str):
    """(first, last) of "A-B"."""
    try:
        a, b = (int(v) for v in text.split("-"))
    except ValueError:
        raise UserError(f"--frames takes FIRST-LAST, not {text!r}") from None
    if a < 0 or b < a:
        raise UserError(f"--frames takes FIRST-LAST with 0 <= FIRST <= LAST, not {text!r}")
    return a, b


class FitTap:
    """Remembers the trackers of the last motion fit and which of them voted (its inliers):
    the step appends trackers after fitting (replenished, uncovered), so the track's own motion
    no longer lines up with its points."""

    def __init__(self):
        self.points = self.ref_points = self.voted = None
        self._fit = track_module.fit_and_move

    def __enter__(self):
        def fit_and_move(tr, config, anchors=None):
            motion, polygon = self._fit(tr, config, anchors)
            self.points, self.ref_points = tr.points.copy(), tr.ref_points.copy()
            self.voted = None if motion is None else np.asarray(motion.inliers[:len(tr.points)], bool)
            return motion, polygon

        track_module.fit_and_move = fit_and_move
        return self

    def __exit__(self, *exc):
        track_module.fit_and_move = self._fit


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene", help="a real-texture scene's name (real1, real2, ...)")
    p.add_argument("--scene-dir", required=True, help="the folder softtrack simulate wrote it to")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frames", default="0-299", help="FIRST-LAST: the frames to report on")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--every", type=int, default=1, help="print every N-th frame (default 1)")
    args = p.parse_args(argv)
    folder = Path(args.scene_dir)
    try:
        first, last = frame_range(args.frames)
        if args.scene not in realwarp.REAL_SCENES:
            raise UserError(f"{args.scene!r} is not a real-texture scene ({', '.join(realwarp.REAL_SCENES)})")
        frames = sorted((folder / "left").glob("*.png"))
        meta_file = folder / "scene.json"
        if not frames or not meta_file.is_file():
            raise UserError(f"{folder} is not a scene folder (left/*.png and scene.json, as softtrack simulate writes)")
        meta = json.loads(meta_file.read_text())
        if meta.get("scenario") != args.scene or meta.get("seed") != args.seed:
            raise UserError(f"{folder} holds {meta.get('scenario')} seed {meta.get('seed')}, not {args.scene} "
                            f"seed {args.seed}")
        truth = [json.loads(line) for line in (folder / "gt.jsonl").read_text().splitlines() if line]
        polygon = np.array(read_polygon_file(str(folder / "polygon.json")), float)
        config = TrackerConfig.from_mapping({"mode": "realtime", **parse_params(args.param)})
        scene = realwarp.make_scene(args.scene, seed=args.seed)
    except (UserError, ValueError, realwarp.RealWarpError) as exc:
        print(f"tracker_errors: {exc}", file=sys.stderr)
        return 2
    s = config.scale
    tracker = Tracker(config)
    started, last_err, went_bad = {}, {}, {}
    lineage = None
    start = time.perf_counter()
    try:
        with FitTap() as tap:
            for i, (path, gt) in enumerate(zip(frames, truth)):
                if i > last:
                    break
                wait_until_due(start, i, 25.0)
                image = cv2.imread(str(path))
                result = tracker.init(image, polygon) if i == 0 else tracker.update(image)
                tr = tracker._track
                if result.polygon is None or tr is None or (lineage is not None and tr.lineage != lineage):
                    if i:
                        print(f"{i}: the surgeon's track ended (the AC was lost); stopped")
                        break
                    continue
                lineage = tr.lineage
                err = np.linalg.norm(tr.points - scene.forward(tr.ref_points / s, i) * s, axis=1)
                layer = scene.tool_layer(scene.tau(i), alpha_only=True)
                near_tool = np.zeros(tracker._prev.gray.shape, np.uint8)
                if layer is not None:
                    alpha = cv2.resize(layer[1].astype(np.float32), tracker._prev.size, interpolation=cv2.INTER_AREA)
                    near_tool = cv2.dilate((alpha > 0.3).astype(np.uint8) * 255,
                                           np.ones((config.lk_window, config.lk_window), np.uint8))
                keys = [tuple(np.round(q, 2)) for q in tr.ref_points]
                for key, e, point in zip(keys, err, tr.points):
                    new = key not in started
                    started.setdefault(key, i)
                    if e > BAD_PX and key not in went_bad and i >= first:
                        grew = e - last_err.get(key, e)
                        how = "off when started" if new else "in one frame" if grew > JUMP_PX else "slowly"
                        went_bad[key] = (how, bool(on_mask(near_tool, point[None])[0]))
                    last_err[key] = e
                if i < first or (i - first) % args.every:
                    continue
                voted_bad = "-"
                if tap.voted is not None and len(tap.voted) == len(tap.points):
                    fit_err = np.linalg.norm(tap.points - scene.forward(tap.ref_points / s, i) * s, axis=1)
                    voted_bad = f"{int((tap.voted & (fit_err > BAD_PX)).sum())}/{int((fit_err > BAD_PX).sum())}"
                jac = polygon_jaccard(np.asarray(result.polygon), np.asarray(gt["polygon"])) if gt["polygon"] else None
                print(f"{i} J {'-' if jac is None else f'{jac:.3f}'} instrument {gt.get('instrument_fraction', 0):.2f}"
                      f" live {len(err)} error median {np.median(err):.2f} p90 {np.percentile(err, 90):.2f}"
                      f" max {err.max():.1f} off {int((err > BAD_PX).sum())} off-voted {voted_bad}")
    finally:
        tracker.close()
    counts = collections.Counter(went_bad.values())
    print(f"trackers more than {BAD_PX:g} px off, first within frames {first}-{last}: {len(went_bad)}")
    for (how, near), n in sorted(counts.items(), key=lambda kv: -kv[1]):
        print(f"  {n} {how}, {'within an LK window of the instrument' if near else 'away from the instrument'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
