#!/usr/bin/python3
# Run with the venv's python: .venv/bin/python tools/eval_dense_cloud.py SCENE_DIR
"""Depth accuracy of the dense-cloud matcher on a simulator scene (`softtrack simulate`).

For the chosen frames of SCENE_DIR, runs softtrack_stereo_eval (the C++ core of
softtrack/DenseCloudNodelet: rectify/downsample as the nodelet's raw or ~rectified path, grey, match,
depth) and compares the depth with the ground-truth depth of the left view, both at
the working resolution (GT: mean over each factor x factor block, blocks with a hole skipped).

Counted pixels: ground-truth depth within [--near-mm, --far-mm]. Printed per frame and overall:
- median (and p90) absolute depth error in mm, over counted pixels that have an estimate;
- valid fraction over counted pixels that the matcher can match at all: seen by the right camera
  (u - d >= 0) and right of the matcher's first `min_disparity + num_disparities` columns (OpenCV's
  block matchers leave those empty by construction); also the fraction over all counted pixels.
Targets (docs/dense_cloud.md): median <= 1 mm and valid >= 90 %. Exit status 0 if both are met, 1 if
not, 2 on bad input.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import cv2
import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_EXE = os.path.join(REPO, "build", "catkin_ws", "devel", "lib", "softtrack", "softtrack_stereo_eval")


def block_mean_depth(depth_mm, factor):
    """Ground truth at the working resolution: block means, NaN where a block has a hole."""
    h, w = depth_mm.shape[0] // factor, depth_mm.shape[1] // factor
    blocks = depth_mm[:h * factor, :w * factor].reshape(h, factor, w, factor).astype(np.float64)
    mean = blocks.mean(axis=(1, 3))
    mean[(blocks <= 0).any(axis=(1, 3))] = np.nan
    return mean


def evaluate_frame(estimate_mm, truth_mm, fx_working, baseline_mm, first_column, near_mm, far_mm):
    """Per-frame error and coverage figures (see the module docstring)."""
    counted = np.isfinite(truth_mm) & (truth_mm >= near_mm) & (truth_mm <= far_mm)
    columns = np.arange(truth_mm.shape[1])[None, :]
    disparity = fx_working * baseline_mm / np.where(counted, truth_mm, np.inf)
    matchable = counted & (columns - disparity >= 0) & (columns >= first_column)
    has_estimate = np.isfinite(estimate_mm)
    errors = np.abs(estimate_mm - truth_mm)[counted & has_estimate]
    return {"counted": int(counted.sum()), "matchable": int(matchable.sum()),
            "valid_matchable": int((matchable & has_estimate).sum()),
            "valid_counted": int((counted & has_estimate).sum()), "errors": errors}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", help="output folder of `softtrack simulate`")
    parser.add_argument("--frames", default="", help="comma-separated frame indices (default: 5 spread over the scene)")
    parser.add_argument("--factor", type=int, default=2, help="downsampling factor (nodelet default 2)")
    parser.add_argument("--num-disparities", type=int, help="default: the nodelet's (cfg/DenseCloud.cfg)")
    parser.add_argument("--path", choices=("raw", "rectified"), default="raw",
                        help="the nodelet's input path: raw (default; remap to the working resolution) or "
                             "rectified (~rectified true; area downsampling)")
    parser.add_argument("--near-mm", type=float, default=50.0)
    parser.add_argument("--far-mm", type=float, default=150.0)
    parser.add_argument("--exe", default=DEFAULT_EXE, help="softtrack_stereo_eval (built by make workspace)")
    args = parser.parse_args(argv)

    def fail(message):
        print("eval_dense_cloud: error: " + message, file=sys.stderr)
        return 2

    try:
        with open(os.path.join(args.scene, "scene.json")) as f:
            scene = json.load(f)
        fx, baseline_mm = float(scene["fx"]), 1000.0 * float(scene["baseline_m"])
        cx, cy = float(scene["cx"]), float(scene["cy"])
        unit_mm = 1000.0 * float(scene["depth"]["unit_m"])
    except (OSError, ValueError, KeyError) as error:
        return fail("%s is not a simulator scene (%s)" % (args.scene, error))
    if not os.access(args.exe, os.X_OK):
        return fail("%s not built (make workspace)" % args.exe)
    count = int(scene.get("frames", 0))
    if args.frames:
        try:
            frames = [int(x) for x in args.frames.split(",")]
        except ValueError:
            return fail("--frames must be comma-separated integers")
    else:
        frames = sorted(set(np.linspace(0, max(count - 1, 0), min(5, max(count, 1))).astype(int).tolist()))

    totals = {"counted": 0, "matchable": 0, "valid_matchable": 0, "valid_counted": 0}
    all_errors = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in frames:
            name = "%06d.png" % i
            left, right = (os.path.join(args.scene, side, name) for side in ("left", "right"))
            truth_raw = cv2.imread(os.path.join(args.scene, "depth", name), cv2.IMREAD_UNCHANGED)
            if truth_raw is None or not os.path.isfile(left) or not os.path.isfile(right):
                return fail("frame %d missing in %s" % (i, args.scene))
            depth_path = os.path.join(tmp, "depth.tiff")
            command = [args.exe, left, right, "--fx", repr(fx), "--cx", repr(cx), "--cy", repr(cy),
                       "--baseline", repr(baseline_mm / 1000.0), "--factor", str(args.factor),
                       "--path", args.path, "--depth-out", depth_path]
            if args.num_disparities:
                command += ["--num-disparities", str(args.num_disparities)]
            run = subprocess.run(command, capture_output=True, text=True)
            if run.returncode != 0:
                return fail("softtrack_stereo_eval failed on frame %d: %s" % (i, run.stderr.strip()))
            used = json.loads(run.stdout)
            first_column = used["min_disparity"] + used["num_disparities"]
            estimate_mm = 1000.0 * cv2.imread(depth_path, cv2.IMREAD_UNCHANGED).astype(np.float64)
            truth_mm = block_mean_depth(truth_raw.astype(np.float64) * unit_mm, args.factor)
            r = evaluate_frame(estimate_mm, truth_mm, fx / args.factor, baseline_mm, first_column,
                               args.near_mm, args.far_mm)
            for key in totals:
                totals[key] += r[key]
            all_errors.append(r["errors"])
            median = float(np.median(r["errors"])) if r["errors"].size else float("nan")
            print("frame %4d: median |dz| %.3f mm, valid %.1f %% (matchable) %.1f %% (all in range), "
                  "%d px in %g-%g mm" % (i, median, 100.0 * r["valid_matchable"] / max(r["matchable"], 1),
                                         100.0 * r["valid_counted"] / max(r["counted"], 1), r["counted"],
                                         args.near_mm, args.far_mm))
    errors = np.concatenate(all_errors) if all_errors else np.array([])
    if totals["counted"] == 0 or errors.size == 0:
        return fail("no ground-truth pixels within %g-%g mm with an estimate" % (args.near_mm, args.far_mm))
    median, p90 = float(np.median(errors)), float(np.percentile(errors, 90))
    valid = totals["valid_matchable"] / max(totals["matchable"], 1)
    valid_all = totals["valid_counted"] / totals["counted"]
    ok = median <= 1.0 and valid >= 0.9
    print("overall (%s, %d frames, %s path, factor %d, %d disparities): median |dz| %.3f mm (p90 %.3f mm), valid %.1f %% of matchable "
          "pixels, %.1f %% of all pixels in range -> %s (targets: median <= 1 mm, valid >= 90 %%)"
          % (scene.get("scenario", "?"), len(frames), args.path, args.factor, used["num_disparities"], median, p90, 100 * valid, 100 * valid_all,
             "PASS" if ok else "FAIL"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
