"""``softtrack simulate SCENARIO --out DIR [--seed N] [--frames N] [--bag] [--size WxH]``."""

from __future__ import annotations

import glob
import os
import sys
import time

SCENARIO_NAMES = ("exp1", "exp2", "exp3", "exp4", "exp5")
#: real-texture non-rigid scenes (softtrack.sim.realwarp; kept in step with REAL_SCENES by a test)
REAL_SCENE_NAMES = ("real1", "real2", "real3", "real4")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="render a synthetic stereo endoscopy scene with ground truth",
        description="Render a synthetic stereo endoscopy scene (exp1..exp5) with its ground truth: "
                    "left/ and right/ PNG frames, depth/, calibration YAML, polygon.json, gt.jsonl, "
                    "ac_points.jsonl, frames.jsonl, scene.json and optionally a ROS 1 bag; or a "
                    "real-texture non-rigid scene (real1..real4: a real frame under a known "
                    "non-rigid warp with a real instrument over the AC; left/, polygon.json, "
                    "gt.jsonl, scene.json; docs/simulator.md).")
    p.add_argument("scenario", metavar="SCENARIO",
                   help="one of: " + ", ".join(SCENARIO_NAMES + REAL_SCENE_NAMES))
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--seed", default="0", metavar="N", help="random seed (default 0)")
    p.add_argument("--frames", default=None, metavar="N",
                   help="number of frames (default: the scenario's, >= 400)")
    p.add_argument("--size", default=None, metavar="WxH",
                   help="image size, multiples of 4 (default 1280x720; dVRK also 1280x1024);"
                        " real-texture scenes have their source frame's size")
    p.add_argument("--bag", action="store_true", help="also write DIR/scene.bag (ROS 1)")
    p.add_argument("--tools", default=None, metavar="DIR",
                   help="real-texture scenes: instrument frames and masks (DIR/left/NNNN.jpg,"
                        " DIR/tool_mask/NNNN.png; default: the shared davinci_stereo/tools)")
    p.add_argument("--source", default=None, metavar="IMAGE",
                   help="real-texture scenes: use this image instead of the scene's source frame")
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


def run_real(args, seed, frames) -> int:
    """A real-texture non-rigid scene (softtrack.sim.realwarp)."""
    from softtrack.cli import UserError
    from . import realwarp

    for option, value in (("--size", args.size), ("--bag", args.bag or None)):
        if value is not None:
            raise UserError(f"{option} is not available for the real-texture scene {args.scenario}")
    if frames is not None and frames < 30:
        raise UserError(f"--frames must be >= 30 for a real-texture scene, got {frames}")
    start = time.perf_counter()
    try:
        # inputs are read and checked before anything in --out is touched
        scene = realwarp.make_scene(args.scenario, seed=seed, frames=frames, tools_dir=args.tools,
                                    source=args.source)
    except realwarp.RealWarpError as exc:
        raise UserError(str(exc)) from None
    _prepare_out(args.out, args.force)

    def progress(i):
        if not args.quiet and (i % 50 == 0):
            print(f"softtrack simulate: frame {i}", file=sys.stderr)

    try:
        meta = realwarp.write_scene(scene, args.out, progress=progress, source=args.source)
    except OSError as exc:
        raise UserError(f"writing {args.out} failed: {exc}") from None
    elapsed = time.perf_counter() - start
    counts = meta["visibility_counts"]
    summary = ", ".join(f"{k} {counts[k]}" for k in ("SAV", "PO", "TO", "OFV") if k in counts)
    bound = meta["best_homography_bound"]
    print(f"wrote {meta['frames']} frames of {args.scenario} ({meta['split']}, seed {seed},"
          f" {meta['width']}x{meta['height']}) to {args.out} in {elapsed:.1f} s; visibility: {summary};"
          f" instrument over 20-60 % of the AC in {meta['frames_instrument_20_60pct']} frames;"
          f" best-homography bound {'n/a' if bound is None else f'{bound:.3f}'}")
    return 0


def run(args) -> int:
    from softtrack.cli import UserError
    if args.scenario not in SCENARIO_NAMES + REAL_SCENE_NAMES:
        raise UserError(f"unknown scenario {args.scenario!r}; choose one of"
                        f" {', '.join(SCENARIO_NAMES + REAL_SCENE_NAMES)}")
    seed = _int(args.seed, "--seed", 0)
    frames = None if args.frames is None else _int(args.frames, "--frames", 1)
    if args.scenario in REAL_SCENE_NAMES:
        return run_real(args, seed, frames)
    for option, value in (("--tools", args.tools), ("--source", args.source)):
        if value is not None:
            raise UserError(f"{option} is only for the real-texture scenes"
                            f" ({', '.join(REAL_SCENE_NAMES)})")
    width, height = _size(args.size or "1280x720")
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
