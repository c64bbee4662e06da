#!/usr/bin/env python3
# Run with the venv's python: .venv/bin/python tools/instrument_mask_reach.py [--json]
"""What colour and motion cues can reach on davinci_stereo/tools: a learned per-pixel baseline.

Issue #17 asks of the instrument mask a recall of the drawn instrument pixels >= 0.90 at a
precision >= 0.60 on the held-out frames 0021-0036 (left and right), and says: if a measured
baseline shows this is out of reach for colour and motion cues, report it and say what is
reachable. softtrack's own mask (softtrack.instruments, tools/bench_instrument_mask.py) is a
hand-made rule. This tool measures the ceiling such a rule is up against, with a classifier far
stronger than any rule: gradient-boosted trees (scikit-learn's HistGradientBoostingClassifier)
trained on the tune frames 0005-0020 (both views) and scored on the held-out ones, at the tracker's
processing scale (``TrackerConfig.scale``), on the same drawn masks and the same pixel counts as
bench_instrument_mask.py. Feature sets, per pixel:

* ``colour``: BGR, HSV (hue as cos/sin), Lab, and each of them blurred over 9 and 33 px (the
  colour of the neighbourhood: a rule's margin and opening see that much);
* ``colour+texture``: and the local mean and standard deviation of the lightness and of its
  gradient magnitude over 9 and 33 px (metal and plastic are smooth, tissue is veined);
* ``colour+texture+difference``: and, from the frame before (0004 does not exist: frame 0005
  uses 0006), the absolute gray difference, blurred over 9 and 33 px (cheap: no flow);
* ``colour+texture+motion``: and, with the difference, Farneback flow's deviation from the
  frame's median flow (magnitude, blurred the same): instruments move differently from the
  tissue;
* then each set with a second stage: the first stage's probability (cross-fitted on the tune
  frames: each half's probabilities from a model trained on the other half) blurred over 9, 33
  and 65 px, so that the loose band of tissue drawn around each instrument can be claimed from
  its neighbourhood.

For each it prints, on the held-out frames, the largest recall at precision >= 0.60, the largest
precision at recall >= 0.90, and the best IoU, all over the classifier's probability thresholds;
for comparison softtrack's mask there; and the first stage's time per frame (features and
trees, on this machine; the target for a mask is <= 3 ms). A benchmark: it asserts nothing, and nothing in
softtrack imports scikit-learn (the tracker would not carry a trained model of 32 frames).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Dict, List

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src"))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_instrument_mask import HELD_OUT, TUNE, VIEWS, evaluate, load_frame  # noqa: E402
from softtrack import instruments  # noqa: E402
from softtrack.cli import UserError  # noqa: E402
from softtrack.config import TrackerConfig  # noqa: E402

TARGET_PRECISION = 0.60
TARGET_RECALL = 0.90
#: pixels per tune frame the classifier is trained on (all frames' pixels are scored)
TRAIN_PIXELS_PER_FRAME = 6000
FEATURE_SETS = ("colour", "colour+texture", "colour+texture+difference", "colour+texture+motion")
RADII = (9, 33)
STAGE2_RADII = (9, 33, 65)


def blur(channels: np.ndarray, size: int) -> np.ndarray:
    return cv2.blur(channels, (size, size), borderType=cv2.BORDER_REFLECT)


def colour_features(color: np.ndarray) -> List[np.ndarray]:
    """BGR, HSV (hue on the circle) and Lab, as float32 (H, W, C) arrays, and their blurs."""
    hsv = cv2.cvtColor(color, cv2.COLOR_BGR2HSV).astype(np.float32)
    hue = hsv[..., 0] * (np.pi / 90.0)
    base = np.dstack([color.astype(np.float32), np.cos(hue) * hsv[..., 1], np.sin(hue) * hsv[..., 1],
                      hsv[..., 1:], cv2.cvtColor(color, cv2.COLOR_BGR2LAB).astype(np.float32)])
    return [base] + [blur(base, r) for r in RADII]


def texture_features(color: np.ndarray) -> List[np.ndarray]:
    """Local mean and standard deviation of the lightness and of its gradient magnitude."""
    light = cv2.cvtColor(color, cv2.COLOR_BGR2LAB)[..., 0].astype(np.float32)
    grad = cv2.magnitude(cv2.Sobel(light, cv2.CV_32F, 1, 0), cv2.Sobel(light, cv2.CV_32F, 0, 1))
    out = []
    for r in RADII:
        for ch in (light, grad):
            mean = blur(ch, r)
            out.append(np.dstack([mean, np.sqrt(np.maximum(blur(ch * ch, r) - mean * mean, 0.0))]))
    return out


def motion_features(color: np.ndarray, other: np.ndarray, flow: bool = True) -> List[np.ndarray]:
    """Gray difference from a neighbouring frame and (``flow``) the flow's deviation from its
    median."""
    g0 = cv2.cvtColor(other, cv2.COLOR_BGR2GRAY)
    g1 = cv2.cvtColor(color, cv2.COLOR_BGR2GRAY)
    diff = cv2.absdiff(g1, g0).astype(np.float32)
    if not flow:
        return [diff[..., None]] + [blur(diff, r)[..., None] for r in RADII]
    flow = cv2.calcOpticalFlowFarneback(g0, g1, None, 0.5, 3, 15, 3, 5, 1.2, 0)
    dev = np.linalg.norm(flow - np.median(flow.reshape(-1, 2), axis=0), axis=2).astype(np.float32)
    both = np.dstack([diff, dev])
    return [both] + [blur(both, r) for r in RADII]


def features(color: np.ndarray, other: np.ndarray, feature_set: str) -> np.ndarray:
    """(H*W, F) float32 features of ``color`` (``other``: its neighbouring frame, for motion)."""
    parts = colour_features(color)
    if "texture" in feature_set:
        parts += texture_features(color)
    if "motion" in feature_set or "difference" in feature_set:
        parts += motion_features(color, other, flow="motion" in feature_set)
    stack = np.dstack(parts)
    return stack.reshape(-1, stack.shape[2])


def stage2_features(probability: np.ndarray) -> np.ndarray:
    """The first stage's probability map (H, W) and its blurs, as (H*W, 4)."""
    p = probability.astype(np.float32)
    return np.dstack([p] + [blur(p, r) for r in STAGE2_RADII]).reshape(-1, 1 + len(STAGE2_RADII))


def train(x: np.ndarray, y: np.ndarray, seed: int):
    from sklearn.ensemble import HistGradientBoostingClassifier  # a benchmark's import only
    model = HistGradientBoostingClassifier(max_iter=200, learning_rate=0.1, max_leaf_nodes=63,
                                           random_state=seed)
    return model.fit(x, y)


def sample(n: int, k: int, rng) -> np.ndarray:
    return rng.choice(n, size=min(k, n), replace=False)


def operating_points(probability: np.ndarray, truth: np.ndarray) -> Dict[str, float]:
    """Over every threshold of ``probability``: the largest recall at precision >=
    TARGET_PRECISION, the largest precision at recall >= TARGET_RECALL, and the best IoU."""
    order = np.argsort(-probability, kind="stable")
    t = truth[order]
    tp = np.cumsum(t)
    fp = np.cumsum(~t)
    positives = max(1, int(t.sum()))
    recall = tp / positives
    precision = tp / np.maximum(1, tp + fp)
    iou = tp / (positives + fp)
    ok_p = precision >= TARGET_PRECISION
    ok_r = recall >= TARGET_RECALL
    best = int(np.argmax(iou))
    return {"recall_at_precision": float(recall[ok_p].max()) if ok_p.any() else 0.0,
            "precision_at_recall": float(precision[ok_r].max()) if ok_r.any() else 0.0,
            "best_iou": float(iou[best]), "best_iou_recall": float(recall[best]),
            "best_iou_precision": float(precision[best])}


def run(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    ap.add_argument("--seed", type=int, default=0, help="pixel sampling and the trees' seed")
    ap.add_argument("--sets", default=",".join(FEATURE_SETS),
                    help=f"comma-separated feature sets (default: all of {', '.join(FEATURE_SETS)})")
    args = ap.parse_args(argv)
    sets = [x for x in args.sets.split(",") if x]
    unknown = [x for x in sets if x not in FEATURE_SETS]
    if unknown or not sets:
        raise UserError(f"--sets takes some of {', '.join(FEATURE_SETS)}, not {args.sets!r}")
    config = TrackerConfig()
    rng = np.random.default_rng(args.seed)
    frames = {}
    for view in VIEWS:
        for i in list(TUNE) + list(HELD_OUT):
            frames[(view, i)] = load_frame(view, i, config.scale)

    def neighbour(view: str, i: int) -> np.ndarray:
        return frames[(view, i - 1)][0] if (view, i - 1) in frames else frames[(view, i + 1)][0]

    tune_keys = [(v, i) for v in VIEWS for i in TUNE]
    held_keys = [(v, i) for v in VIEWS for i in HELD_OUT]
    held_truth = np.concatenate([frames[k][1].ravel() for k in held_keys])
    out: dict = {"scale": config.scale, "held_out_frames": len(held_keys), "sets": {}, "ms": {}}
    out["softtrack"] = evaluate([frames[k] for k in held_keys],
                                lambda color: instruments.instrument_mask(color, config))
    for feature_set in sets:
        feats = {k: features(frames[k][0], neighbour(*k), feature_set) for k in tune_keys + held_keys}
        picks = {k: sample(len(feats[k]), TRAIN_PIXELS_PER_FRAME, rng) for k in tune_keys}

        def fit(keys):
            x = np.vstack([feats[k][picks[k]] for k in keys])
            y = np.concatenate([frames[k][1].ravel()[picks[k]] for k in keys])
            return train(x, y, args.seed)

        stage1 = fit(tune_keys)
        shape = frames[held_keys[0]][1].shape
        p1 = {k: stage1.predict_proba(feats[k])[:, 1].reshape(shape) for k in held_keys}
        times = []
        for k in held_keys[:8]:
            t0 = time.perf_counter()
            stage1.predict_proba(features(frames[k][0], neighbour(*k), feature_set))
            times.append((time.perf_counter() - t0) * 1000.0)
        out["ms"][feature_set] = float(np.median(times))
        row = {"stage 1": operating_points(np.concatenate([p1[k].ravel() for k in held_keys]), held_truth)}
        # stage 2, cross-fitted: the tune frames' stage-1 maps come from models that did not see them
        halves = [tune_keys[0::2], tune_keys[1::2]]
        p1_tune = {}
        for a, b in ((0, 1), (1, 0)):
            model = fit(halves[a])
            for k in halves[b]:
                p1_tune[k] = model.predict_proba(feats[k])[:, 1].reshape(shape)
        x2 = np.vstack([stage2_features(p1_tune[k])[picks[k]] for k in tune_keys])
        y2 = np.concatenate([frames[k][1].ravel()[picks[k]] for k in tune_keys])
        stage2 = train(x2, y2, args.seed)
        p2 = np.concatenate([stage2.predict_proba(stage2_features(p1[k]))[:, 1] for k in held_keys])
        row["stage 2"] = operating_points(p2, held_truth)
        out["sets"][feature_set] = row
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    s = out["softtrack"]
    print(f"held-out tools frames 0021-0036, left and right ({len(held_keys)} frames), processing scale "
          f"{config.scale}; target: recall >= {TARGET_RECALL} at precision >= {TARGET_PRECISION}")
    print(f"softtrack's mask: recall {s['recall']:.3f} at precision {s['precision']:.3f} (IoU {s['iou']:.3f})")
    print(f"{'learned baseline':<34} {'recall@P>=0.60':>14} {'prec@R>=0.90':>12} {'best IoU (R, P)':>22}")
    for feature_set, row in out["sets"].items():
        for stage, o in row.items():
            print(f"{feature_set + ', ' + stage:<34} {o['recall_at_precision']:14.3f} "
                  f"{o['precision_at_recall']:12.3f}   {o['best_iou']:.3f} ({o['best_iou_recall']:.2f}, "
                  f"{o['best_iou_precision']:.2f})")
    print("stage 1 per frame (features and trees, median of 8 held-out frames): " +
          ", ".join(f"{name} {ms:.0f} ms" for name, ms in out["ms"].items()))
    return 0


def main(argv=None) -> int:
    try:
        return run(argv)
    except (UserError, ValueError) as exc:
        print(f"softtrack: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
