#!/usr/bin/env python3
# Run with the venv's python: .venv/bin/python tools/visibility_thresholds.py [--sim] [--repeat N]
"""Where softtrack.visibility's thresholds come from, and what the check costs.

Real frames of ``../shared/data`` (SOFTTRACK_DATA), degraded as recorded and judged at 640 px wide,
the tracker's processing scale of a 1280-wide camera: surgt_stereo (10), every 8th of davinci_stereo/clip (21), all 32 of
davinci_stereo/tools (the white irrigator over part of the AC there: 38-53 % by the drawn masks)
and every 8th of cholec_clip (11). Each is judged as it is and degraded: darkened to 5-30 %,
blown out (x3, x6, x10 and +40), and behind a grey-white haze of 50-95 % opacity; each with sensor
noise. Printed per set and condition: the smallest (real, light degradations) or largest (what
must fire) share of usable blocks of the frame and of the AC, and how many frames fire. With
``--sim``, simulator frames of exp3 and exp5 at 640x360 through their smoke (rendered here): the
frames that fire and the truth's visibility of the AC in them. Then the time judge_visibility
takes at 640x360 (median, p99). A benchmark: it asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from softtrack.config import TrackerConfig  # noqa: E402
from softtrack.synthetic import blow_out, darken, haze  # noqa: E402
from softtrack.visibility import judge_visibility  # noqa: E402

DATA = Path(os.environ.get("SOFTTRACK_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
#: the AC of the tools frames, in their 740x540 pixels: tissue the irrigator crosses
TOOLS_AC = np.array([[380, 250], [600, 250], [600, 450], [380, 450]], float)


def central_ac(w: int, h: int) -> np.ndarray:
    return np.array([[0.35 * w, 0.35 * h], [0.65 * w, 0.35 * h], [0.65 * w, 0.65 * h], [0.35 * w, 0.65 * h]])


#: the width frames are judged at (--width): 640, the tracker's processing scale of a 1280-wide
#: camera through the CLI; 320 in the ROS pipeline (the rectified image is downsampled by 2 first)
WIDTH = [640]


def at_640(img):
    """``img`` at WIDTH px wide, and the scale."""
    s = float(WIDTH[0]) / img.shape[1]
    return cv2.resize(img, (WIDTH[0], int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA), s


def real_frames():
    """(set, BGR frame as recorded, AC in its pixels)."""
    def at_640(img, ac):
        return img, (central_ac(img.shape[1], img.shape[0]) if ac is None else ac)
    for f in sorted((DATA / "surgt_stereo" / "left").glob("*.png")):
        yield ("surgt", *at_640(cv2.imread(str(f)), None))
    for f in sorted((DATA / "davinci_stereo" / "clip" / "left").glob("*.jpg"))[::8]:
        yield ("clip", *at_640(cv2.imread(str(f)), None))
    for f in sorted((DATA / "davinci_stereo" / "tools" / "left").glob("*.jpg")):
        yield ("tools", *at_640(cv2.imread(str(f)), TOOLS_AC))
    cap = cv2.VideoCapture(str(DATA / "cholec_clip" / "video3.mp4"))
    i = 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        if i % 8 == 0:
            yield ("cholec", *at_640(img, None))
        i += 1


#: (name, degradation, whether it must fire: True, must not: False, either: None)
CONDITIONS = [
    ("real", lambda im, rng: im, False),
    ("dark 5%", lambda im, rng: darken(im, 0.05, rng), True),
    ("dark 10%", lambda im, rng: darken(im, 0.10, rng), True),
    ("dark 20%", lambda im, rng: darken(im, 0.20, rng), None),
    ("dark 30%", lambda im, rng: darken(im, 0.30, rng), None),
    ("white x3+40", lambda im, rng: blow_out(im, 3.0, rng), None),
    ("white x6+40", lambda im, rng: blow_out(im, 6.0, rng), True),
    ("white x10+40", lambda im, rng: blow_out(im, 10.0, rng), True),
    ("haze 95%", lambda im, rng: haze(im, 0.95, rng), True),
    ("haze 85%", lambda im, rng: haze(im, 0.85, rng), None),
    ("haze 70%", lambda im, rng: haze(im, 0.70, rng), False),
    ("haze 50%", lambda im, rng: haze(im, 0.50, rng), False),
]


def real_table(config: TrackerConfig) -> None:
    frames = list(real_frames())
    print(f"real frames: {len(frames)} ({DATA}), judged at {WIDTH[0]} px wide")
    print(f"{'condition':12} {'set':7} {'frames':>6} {'fired':>5}  {'frame share':>11} {'AC share':>8}")
    rng = np.random.default_rng(0)
    for name, degrade, must_fire in CONDITIONS:
        for set_name in ("surgt", "clip", "tools", "cholec"):
            shares, fired = [], 0
            for s, img, ac in frames:
                if s != set_name:
                    continue
                # degraded as the camera records it, judged as the tracker sees it
                small, scale = at_640(degrade(img, rng))
                v = judge_visibility(small, ac * scale, config)
                shares.append((v.frame_fraction, v.ac_fraction if v.ac_fraction is not None else np.nan))
                fired += not v.usable
            a = np.array(shares)
            pick, label = (np.nanmax, "max") if must_fire else (np.nanmin, "min")
            flag = {True: "must fire", False: "must not", None: ""}[must_fire]
            print(f"{name:12} {set_name:7} {len(a):6d} {fired:5d}  {label} {pick(a[:, 0]):7.2f} {pick(a[:, 1]):8.2f}"
                  f"  {flag}")


def sim_table(config: TrackerConfig) -> None:
    from softtrack.sim.scene import Scene
    print("simulator at 640x360 (every 2nd frame through the smoke):")
    for name, frames in (("exp3", range(196, 270, 2)), ("exp5", range(250, 336, 2))):
        scene = Scene(name, seed=0, width=640, height=360)
        fired = []
        for i in frames:
            r = scene.render(i, want_depth=False)
            v = judge_visibility(r.left, r.polygon, config)
            if not v.usable:
                fired.append(f"{i} ({r.visibility}, AC visible {r.visible_fraction:.2f}, "
                             f"smoke {r.state.effects.smoke_density:.2f})")
        scene.close()
        print(f"  {name}: {len(frames)} frames, fired on {len(fired)}: {', '.join(fired) or '-'}")


def timing(config: TrackerConfig, repeat: int) -> None:
    frames = [(at_640(img)[0], ac * at_640(img)[1]) for s, img, ac in real_frames() if s == "cholec"]  # 640x360
    rng = np.random.default_rng(1)
    frames += [(darken(img, 0.05, rng), ac) for img, ac in frames]
    for img, ac in frames[:3]:  # first calls
        judge_visibility(img, ac, config)
    ms = []
    for k in range(repeat):
        img, ac = frames[k % len(frames)]
        t0 = time.perf_counter()
        judge_visibility(img, ac, config)
        ms.append((time.perf_counter() - t0) * 1000.0)
    print(f"judge_visibility at {frames[0][0].shape[1]}x{frames[0][0].shape[0]}, {repeat} calls: "
          f"median {np.median(ms):.3f} ms, p99 {np.percentile(ms, 99):.3f} ms, max {max(ms):.3f} ms")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sim", action="store_true", help="also simulator exp3/exp5 through their smoke")
    ap.add_argument("--repeat", type=int, default=2000, help="calls timed")
    ap.add_argument("--width", type=int, default=640, help="width the frames are judged at (default 640)")
    args = ap.parse_args()
    WIDTH[0] = args.width
    config = TrackerConfig()
    print(f"thresholds: {config.visibility_blocks_across} blocks across, dark < {config.visibility_dark}, white >= "
          f"{config.visibility_saturated}, saturation >= {config.visibility_min_saturation}, detail >= "
          f"{config.visibility_min_contrast}, usable share >= {config.visibility_min_fraction}")
    real_table(config)
    if args.sim:
        sim_table(config)
    timing(config, args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
