#!/usr/bin/env python3
"""Why and where a scene's AC is lost or claimed wrongly: the tracker on a scene folder written by
``softtrack simulate`` (left/, gt.jsonl, polygon.json), frame by frame.

    .venv/bin/softtrack simulate real2 --out /tmp/real2 --quiet
    .venv/bin/python tools/loss_reasons.py /tmp/real2 [--mode thesis] [--param KEY=VALUE] [--every 4]
                                           [--fps 25]

Prints one line per frame (every N-th with ``--every``): frame, visibility, the instrument's share
of the AC, phase, Jaccard against the truth ("-" when nothing is claimed or there is no truth) and,
on the frame a tracking step failed, its reason (``Tracker.last_failure``); on the frame the AC is
claimed again after a loss, how ("by the scene": the scene's motion, ``Tracker.scene_recoveries``;
"by templates": a re-initialization; "once checked": a re-found AC held while instruments
covered it, ``refind_hold_covered``, claimed once its re-anchoring came back), the reliability
index it was claimed with and its re-finds from the drawing (``refind_hops``). Then the mean Jaccard while visible (unclaimed frames 0); the
share of the frames with an instrument over less than half of the AC in which it is claimed (as
``softtrack suite`` counts it); the count of each reason; the count of re-claims by how and
whether they were right (a re-claim below ``--bad`` is wrong); the spans of frames claimed below
``--bad`` Jaccard (wrong ACs marked valid) and their count; and each re-initialization's frame,
time, outcome, reliability and placement. Frames are fed as fast as they are tracked unless
``--fps`` paces them as ``softtrack track`` does (25 for the scenes): the realtime mode's
background worker races unpaced frames differently, so only paced figures are the CLI's.
A diagnostic: it asserts nothing.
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

from softtrack.config import TrackerConfig
from softtrack.evaluation.realwarp_suite import low_cover_claimed_pct
from softtrack.frames import wait_until_due
from softtrack.geometry import polygon_jaccard
from softtrack.track_cli import UserError, parse_params, read_polygon_file
from softtrack.tracker import Tracker


def spans(frames):
    """[(first, last)] of runs of consecutive frame numbers."""
    out = []
    for f in frames:
        if out and f == out[-1][1] + 1:
            out[-1][1] = f
        else:
            out.append([f, f])
    return [tuple(s) for s in out]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scene", help="a folder written by softtrack simulate")
    p.add_argument("--mode", choices=("realtime", "thesis"), default="realtime")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--every", type=int, default=1, help="print every N-th frame (default 1)")
    p.add_argument("--bad", type=float, default=0.7, help="a claimed AC below this Jaccard is wrong")
    p.add_argument("--fps", type=float, default=0.0,
                   help="feed the frames at this rate, as softtrack track does (default 0: unpaced)")
    args = p.parse_args(argv)
    scene = Path(args.scene)
    try:
        frames = sorted((scene / "left").glob("*.png"))
        if not frames or not (scene / "gt.jsonl").is_file():
            raise UserError(f"{scene} is not a scene folder (left/*.png and gt.jsonl, as softtrack "
                            "simulate writes)")
        truth = [json.loads(line) for line in (scene / "gt.jsonl").read_text().splitlines() if line]
        if len(truth) != len(frames):
            raise UserError(f"{scene}: {len(frames)} frames but {len(truth)} lines in gt.jsonl")
        polygon = np.array(read_polygon_file(str(scene / "polygon.json")), float)
        config = TrackerConfig.from_mapping({"mode": args.mode, **parse_params(args.param)})
    except (UserError, ValueError) as exc:
        print(f"loss_reasons: {exc}", file=sys.stderr)
        return 2
    tracker = Tracker(config)
    scores, reasons, bad = [], collections.Counter(), []
    claims = {}  # frame -> {"polygon": the claimed AC or None}, as softtrack track's JSONL
    reclaims = collections.Counter()  # (how, "right"/"wrong") of each frame the AC was claimed again
    claimed_before = True
    start = time.perf_counter()
    try:
        for i, (path, gt) in enumerate(zip(frames, truth)):
            frame = cv2.imread(str(path))  # read as each comes, as softtrack track reads its folder
            wait_until_due(start, i, args.fps)
            scene_before, held_before = tracker.scene_recoveries, tracker.held
            refinds_before = sum(o.accepted for o in tracker.reinit_history)
            result = tracker.init(frame, polygon) if i == 0 else tracker.update(frame)
            claims[gt.get("frame", i)] = {"polygon": result.polygon}
            jac = None
            if gt["polygon"] and result.polygon is not None:
                jac = polygon_jaccard(np.asarray(result.polygon), np.array(gt["polygon"]))
                if jac < args.bad:
                    bad.append(i)
            if gt["polygon"]:
                scores.append(jac or 0.0)
            why = tracker.last_failure
            tracker.last_failure = ""  # so that each reason is printed on the frame it failed
            if why:
                reasons[why] += 1
            if i and result.polygon is not None and not claimed_before:
                how = ("by the scene" if tracker.scene_recoveries > scene_before else
                       "by templates" if sum(o.accepted for o in tracker.reinit_history) > refinds_before
                       else "once checked" if held_before else "by ?")
                reclaims[how, "wrong" if jac is not None and jac < args.bad else "right"] += 1
                # never on a frame that failed: nothing is claimed there
                reliability = "-" if result.reliability is None else f"{result.reliability:.2f}"
                why = f"claimed again {how}, reliability {reliability}, hops {result.refind_hops}"
            if tracker.held and not held_before:
                why = (f"{why + '; ' if why else ''}re-found, held: instruments cover "
                       f"{tracker.held_covered:.2f} of it")
            claimed_before = result.polygon is not None
            if i % args.every == 0 or why:
                print(i, gt["visibility"], f"{gt.get('instrument_fraction', 0.0):.2f}", result.phase,
                      "-" if jac is None else f"{jac:.3f}", why)
    finally:
        tracker.close()
    print(f"mean Jaccard while visible {np.mean(scores):.3f} over {len(scores)} frames")
    print("losses:", dict(reasons) or "none")
    low_cover = low_cover_claimed_pct(truth, claims)
    print("AC claimed where an instrument covers under half of it:",
          "-" if low_cover is None else f"{low_cover:.1f} %")
    print(f"outlines redrawn by re-anchoring: {tracker.reanchors}")
    print("claimed again (how, right or below --bad):",
          ", ".join(f"{h} {r} {n}" for (h, r), n in sorted(reclaims.items())) or "never")
    print(f"claimed below J {args.bad} ({len(bad)} frames):",
          ", ".join(f"{a}-{b}" for a, b in spans(bad)) or "none")
    print(f"re-initializations ({len(tracker.reinit_history)}; frame computed on, ms, outcome, "
          "reliability, how placed):")
    for o in tracker.reinit_history:
        print(f"  {o.frame} {o.ms:.0f} {o.reason} {o.reliability:.2f} {o.method or '-'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
