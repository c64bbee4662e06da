#!/usr/bin/env python3
# Run with the venv's python: .venv/bin/python tools/bench_instrument_mask.py [--tune] [--json]
"""Benchmark: softtrack's instrument mask (softtrack.instruments) on real da Vinci frames.

The footage's ``davinci_stereo/tools`` has 32 consecutive stereo frames (740x540) with drawn
per-frame instrument masks (1 = tissue, 0 = instrument), left and right.  The masks are drawn
loosely, with a band of tissue around each instrument: a mask that keeps to the instrument loses
precision against them, so precision here is a lower bound.

Frames 0005-0020 tune the parameters (``--tune`` prints the grid it chose them from), 0021-0036
are held out.  Printed per split and view, for softtrack's mask with the given parameters and for
the saturation rule it replaced (HSV S < 0.15 is an instrument): recall and precision of the
instrument pixels, and their IoU, all at the tracker's processing scale (``TrackerConfig.scale``).
Then the time the mask takes per frame at that scale (median, p99) on these frames and on the
same frames resized to a 1280x720 input.  A benchmark: it asserts nothing.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from typing import Dict, List, Sequence, Tuple

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src"))

from softtrack import instruments  # noqa: E402
from softtrack.cli import UserError  # noqa: E402
from softtrack.config import TrackerConfig  # noqa: E402
from softtrack.preprocess import resize  # noqa: E402
from softtrack.synthetic import data_dir  # noqa: E402

TUNE = range(5, 21)
HELD_OUT = range(21, 37)
VIEWS = {"left": "tool_mask", "right": "tool_mask_right"}
#: what --tune asks of the tune frames: the largest recall at at least this precision
TUNE_MIN_PRECISION = 0.60
TUNE_GRID = dict(instrument_max_redness=[5.0, 6.0, 7.0, 8.0, 9.0],
                 instrument_min_area=[0.005, 0.015, 0.03],
                 instrument_margin=[0.02, 0.03, 0.042, 0.055],
                 instrument_opening=[0.0, 0.011, 0.02])


def load_frame(view: str, index: int, scale: float) -> Tuple[np.ndarray, np.ndarray]:
    """Frame ``index`` of ``view`` at processing ``scale`` (as the tracker resizes it) and its
    instrument truth (bool, True = instrument) at the same size."""
    root = data_dir() / "davinci_stereo" / "tools"
    color = cv2.imread(str(root / view / f"{index:04d}.jpg"), cv2.IMREAD_COLOR)
    truth = cv2.imread(str(root / VIEWS[view] / f"{index:04d}.png"), cv2.IMREAD_GRAYSCALE)
    if color is None or truth is None:
        print(f"softtrack: error: tools frame {view}/{index:04d} or its mask is missing under {root}",
              file=sys.stderr)
        raise SystemExit(2)
    color = resize(color, scale)
    truth = cv2.resize(truth, (color.shape[1], color.shape[0]), interpolation=cv2.INTER_NEAREST) == 0
    return color, truth


def pixel_counts(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(true positives, false positives, false negatives) of instrument pixels."""
    p = predicted > 0
    return np.array([np.count_nonzero(p & truth), np.count_nonzero(p & ~truth),
                     np.count_nonzero(~p & truth)], np.int64)


def scores(counts: np.ndarray) -> Dict[str, float]:
    """Recall, precision and IoU of summed pixel counts."""
    tp, fp, fn = (int(c) for c in counts)
    return {"recall": tp / max(1, tp + fn), "precision": tp / max(1, tp + fp),
            "iou": tp / max(1, tp + fp + fn)}


def evaluate(frames: Sequence[Tuple[np.ndarray, np.ndarray]], mask_of) -> Dict[str, float]:
    return scores(sum(pixel_counts(mask_of(color), truth) for color, truth in frames))


def timing_ms(images: Sequence[np.ndarray], mask_of, passes: int) -> Dict[str, float]:
    """Median and p99 time (ms) of ``mask_of`` per image over ``passes`` passes (first pass dropped:
    OpenCV's first calls allocate)."""
    times: List[float] = []
    for k in range(passes + 1):
        for img in images:
            t0 = time.perf_counter()
            mask_of(img)
            if k > 0:
                times.append((time.perf_counter() - t0) * 1000.0)
    return {"median": float(np.median(times)), "p99": float(np.percentile(times, 99)), "n": len(times)}


def tune(config: TrackerConfig, frames) -> Tuple[dict, List[tuple]]:
    """The grid's parameters with the largest recall at precision >= TUNE_MIN_PRECISION on
    ``frames``, and every grid point's (recall, precision, parameters)."""
    keys = list(TUNE_GRID)
    rows = []
    for values in itertools.product(*(TUNE_GRID[k] for k in keys)):
        params = dict(zip(keys, values))
        cfg = config.replace(**params)
        s = evaluate(frames, lambda c: instruments.instrument_mask(c, cfg))
        rows.append((s["recall"], s["precision"], params))
    ok = [r for r in rows if r[1] >= TUNE_MIN_PRECISION]
    best = max(ok, key=lambda r: (r[0], r[1]))[2] if ok else max(rows, key=lambda r: r[1])[2]
    return best, sorted(rows, key=lambda r: r[0])


def main(argv=None) -> int:
    try:
        return run(argv)
    except (UserError, ValueError) as exc:  # no footage, a bad --param
        print(f"softtrack: error: {exc}", file=sys.stderr)
        return 2


def param_value(text: str):
    """A --param value: JSON (numbers, true/false), else the text itself."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def run(argv) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                    help="a TrackerConfig override (e.g. instrument_margin=0.03)")
    ap.add_argument("--tune", action="store_true", help="choose instrument_* on frames 0005-0020 first")
    ap.add_argument("--passes", type=int, default=10, help="timing passes over the frames")
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    args = ap.parse_args(argv)
    overrides = {}
    for item in args.param:
        key, sep, value = item.partition("=")
        if not sep:
            ap.error(f"--param needs KEY=VALUE, not {item!r}")
        overrides[key] = param_value(value)
    config = TrackerConfig.from_mapping(overrides)
    data = {(view, split): [load_frame(view, i, config.scale) for i in frames]
            for view in VIEWS for split, frames in (("tune", TUNE), ("held-out", HELD_OUT))}
    out: dict = {"scale": config.scale}
    if args.tune:
        best, grid = tune(config, data[("left", "tune")] + data[("right", "tune")])
        config = config.replace(**best)
        out["tuned"] = best
        out["grid"] = [{"recall": r, "precision": p, **params} for r, p, params in grid]
    out["params"] = {k: getattr(config, k) for k in TUNE_GRID}
    rules = {"softtrack": lambda c: instruments.instrument_mask(c, config),
             "saturation<0.15": lambda c: instruments.saturation_rule_mask(c, 0.15)}
    out["accuracy"] = []
    for rule, mask_of in rules.items():
        for split in ("tune", "held-out"):
            per_view = {view: data[(view, split)] for view in VIEWS}
            per_view["both"] = per_view["left"] + per_view["right"]
            for view, frames in per_view.items():
                out["accuracy"].append({"rule": rule, "split": split, "view": view,
                                        **evaluate(frames, mask_of)})
    processed = [c for frames in data.values() for c, _ in frames]
    hd = [resize(cv2.resize(c, (1280, 720), interpolation=cv2.INTER_LINEAR), config.scale)
          for c in processed[::4]]
    out["ms"] = {f"{processed[0].shape[1]}x{processed[0].shape[0]}": timing_ms(
                     processed, rules["softtrack"], args.passes),
                 f"{hd[0].shape[1]}x{hd[0].shape[0]} (1280x720 input)": timing_ms(
                     hd, rules["softtrack"], 4 * args.passes)}
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    if args.tune:
        print(f"tuned on 0005-0020 (largest recall at precision >= {TUNE_MIN_PRECISION}): {out['tuned']}")
    print(f"parameters: {out['params']}, processing scale {config.scale}")
    print(f"{'rule':<16} {'split':<9} {'view':<6} {'recall':>6} {'prec':>6} {'IoU':>6}")
    for row in out["accuracy"]:
        print(f"{row['rule']:<16} {row['split']:<9} {row['view']:<6} {row['recall']:6.3f} "
              f"{row['precision']:6.3f} {row['iou']:6.3f}")
    for size, t in out["ms"].items():
        print(f"mask time at {size}: median {t['median']:.2f} ms, p99 {t['p99']:.2f} ms ({t['n']} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
