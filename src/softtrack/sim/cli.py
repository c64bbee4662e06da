"""``softtrack simulate SCENARIO --out DIR [--seed N] [--frames N] [--bag] [--size WxH]``."""

from __future__ import annotations

import glob
import os
import sys
import time

SCENARIO_NAMES = ("exp1", "exp2", "exp3", "exp4", "exp5")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="render a synthetic stereo endoscopy scene with ground truth",
        description="Render a synthetic stereo endoscopy scene (exp1..exp5) with its ground truth: "
                    "left/ and right/ PNG frames, depth/, calibration YAML, polygon.json, gt.jsonl, "
                    "ac_points.jsonl, frames.jsonl, scene.json and optionally a ROS 1 bag.")
    p.add_argument("scenario", metavar="SCENARIO", help="one of: " + ", ".join(SCENARIO_NAMES))
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--seed", default="0", metavar="N", help="random seed (default 0)")
    p.add_argument("--frames", default=None, metavar="N",
                   help="number of frames (default: the scenario's, >= 400)")
    p.add_argument("--size", default="1280x720", metavar="WxH",
                   help="image size, multiples of 4 (default 1280x720; dVRK also 1280x1024)")
    p.add_argument("--bag", action="store_true", help="also write DIR/scene.bag (ROS 1)")
    p.add_argument("--force", action="store_true", help="overwrite a scene already in DIR")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def _int(text, what, minimum):
    from softtrack.cli import UserError
    try:
        value = int(str(text), 10)
    except ValueError:
        raise UserError(f"{what} must be an integer, got {text!r}") from None
    if value < minimum:
        raise UserError(f"{what} must be >= {minimum}, got {value}")
    return value


def _size(text):
    from softtrack.cli import UserError
    try:
        w, h = (int(v) for v in str(text).lower().split("x"))
    except ValueError:
        raise UserError(f"--size must look like 1280x720, got {text!r}") from None
    if w < 64 or h < 64 or w % 4 or h % 4 or w > 4096 or h > 4096:
        raise UserError(f"--size must be between 64x64 and 4096x4096, in multiples of 4, got {text!r}")
    return w, h


def _prepare_out(out: str, force: bool) -> None:
    from softtrack.cli import UserError
    existing = glob.glob(os.path.join(out, "left", "*.png"))
    if existing and not force:
        raise UserError(f"{out} already holds a scene (left/*.png); use --force to overwrite it")
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, ".softtrack-write-test")
        with open(probe, "w"):
            pass
        os.remove(probe)
    except OSError as exc:
        raise UserError(f"cannot write to --out {out}: {exc.strerror or exc}") from None
    for sub in ("left", "right", "depth"):
        for f in glob.glob(os.path.join(out, sub, "*.png")):
            os.remove(f)
    stale = os.path.join(out, "scene.bag")
    if os.path.exists(stale):
        os.remove(stale)


def run(args) -> int:
    from softtrack.cli import UserError
    if args.scenario not in SCENARIO_NAMES:
        raise UserError(f"unknown scenario {args.scenario!r}; choose one of {', '.join(SCENARIO_NAMES)}")
    seed = _int(args.seed, "--seed", 0)
    frames = None if args.frames is None else _int(args.frames, "--frames", 1)
    width, height = _size(args.size)
    if args.bag:
        try:
            import rosbag  # noqa: F401
            import sensor_msgs.msg  # noqa: F401
        except ImportError:
            raise UserError("--bag needs ROS 1's rosbag and sensor_msgs Python packages") from None
    _prepare_out(args.out, args.force)
    from .output import simulate

    start = time.perf_counter()
    counts = {}

    def progress(i):
        if not args.quiet and (i % 50 == 0):
            print(f"softtrack simulate: frame {i}", file=sys.stderr)

    try:
        scene = simulate(args.scenario, args.out, seed=seed, frames=frames, width=width, height=height,
                         bag=args.bag, progress=progress)
    except OSError as exc:
        raise UserError(f"writing {args.out} failed: {exc}") from None
    elapsed = time.perf_counter() - start
    import json
    with open(os.path.join(args.out, "gt.jsonl")) as f:
        for line in f:
            v = json.loads(line)["visibility"]
            counts[v] = counts.get(v, 0) + 1
    summary = ", ".join(f"{k} {counts[k]}" for k in ("SAV", "PO", "TO", "OFV") if k in counts)
    print(f"wrote {scene.frames} frames of {args.scenario} (seed {seed}, {width}x{height}) to {args.out} "
          f"in {elapsed:.1f} s ({scene.frames / elapsed:.1f} frames/s); visibility: {summary}")
    return 0
