"""``softtrack evaluate``, ``softtrack suite`` and ``softtrack baseline``."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from softtrack.cli import UserError

from .run import run_evaluation

EVALUATE_EPILOG = """\
scoring:
  Jaccard: both polygons rasterised with cv2.fillPoly on a grid of 1000 cells along the longer
  side of their common bounding box (precision ~0.001), after clipping both to the image.
  Target present = GT visibility SAV or PO; AC claimed = OUT polygon not null.
  strict rule: present & claimed & J < t -> one FP and one FN.  thesis rule: -> "ignored".
  --every K scores only frames 0, K, 2K, ... (AC quality, confusion, visibility tables);
  recovery always uses every frame; trackers, speed and phases use every OUT frame.
  Recovery: frames from the AC being at least half visible again (SAV/PO and >= 50 % of the
  GT polygon inside the image) after TO/OFV to the first claimed AC with J >= 0.5.

bad input:
  exit 2 with one line: missing/unreadable/empty file, a line that is not a JSON object,
  missing keys, wrong types, duplicate frame numbers, a GT polygon with < 3 points, a SAV/PO
  GT frame without polygon, an unknown visibility, an unknown image size.
  counted and reported: GT frames without OUT line (scored as not claimed), OUT frames without
  GT line (not scored), OUT polygons with < 3 points (claimed, Jaccard 0).
"""


def _image_size(text: str):
    match = re.fullmatch(r"(\d+)x(\d+)", text or "")
    if not match or int(match.group(1)) == 0 or int(match.group(2)) == 0:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 1280x1024, not {text!r}")
    return int(match.group(1)), int(match.group(2))


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1: {value}")
    return value


def _evaluate(args) -> int:
    from .report import format_text

    try:
        result = run_evaluation(args.out, args.gt, args.every, args.image_size, args.report)
    except OSError as exc:
        raise UserError(f"cannot write the report: {exc}") from None
    if args.json:
        print(json.dumps(result))
    else:
        print(format_text(result), end="")
        if args.report:
            print(f"\nreport: {result['inputs']['report']}")
    return 0


def _suite(args) -> int:
    from .suite import run_suite

    return run_suite(out_dir=Path(args.out), frames=args.frames, scenarios=args.scenarios,
                     seed=args.seed, methods=args.methods, markdown_path=args.markdown)


def _baseline(args) -> int:
    from .baselines import run_baseline_cli

    return run_baseline_cli(args.method, args.input, args.polygon, args.output)


def register(subparsers) -> None:
    evaluate = subparsers.add_parser(
        "evaluate", help="score a tracker output (OUT.jsonl) against ground truth",
        description="Score a tracker output against ground truth with every metric of the"
                    " thesis: AC quality, precision/recall/accuracy/F1 at 0.3/0.5/0.7/0.8"
                    " (strict and thesis rule), visibility, live trackers, speed, reliability,"
                    " tracking phases, recovery time.",
        epilog=EVALUATE_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    evaluate.add_argument("out", metavar="OUT.jsonl", help="tracker output (softtrack track)")
    evaluate.add_argument("--gt", required=True, metavar="GT.jsonl", help="ground truth")
    evaluate.add_argument("--every", type=_positive_int, default=1, metavar="K",
                          help="score only frames 0, K, 2K, ... (50 = the thesis's labels;"
                               " default 1: every frame)")
    evaluate.add_argument("--report", metavar="DIR",
                          help="write DIR/report.md and the plots (PNG) there")
    evaluate.add_argument("--json", action="store_true",
                          help="print all figures as one JSON object")
    evaluate.add_argument("--image-size", type=_image_size, metavar="WxH",
                          help="image size for clipping (default: from GT's folder left/*.png)")
    evaluate.set_defaults(func=_evaluate)

    suite = subparsers.add_parser(
        "suite", help="benchmark: simulate -> track -> evaluate over scenarios and methods",
        description="Run every scenario with the tracker (realtime and thesis modes) and the"
                    " baselines, evaluate each run, print a summary with the issue's targets"
                    " (pass/fail).  Steps run one after another; a step that fails is reported"
                    " and the rest still run.  Exit status 0 when every step ran (whatever the"
                    " targets say), 1 when some step failed, 2 on bad options.")
    suite.add_argument("--out", default="suite-out", metavar="DIR",
                       help="working folder (default suite-out)")
    suite.add_argument("--frames", type=_positive_int, metavar="N",
                       help="frames per scenario (default: the simulator's)")
    from .suite import DEFAULT_SCENARIOS
    suite.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS), metavar="LIST",
                       help="comma-separated scenarios (default: exp1..exp5 and the real-texture"
                            " scenes real1..real4)")
    suite.add_argument("--methods", default="realtime,thesis,lk,csrt", metavar="LIST",
                       help="comma-separated methods (default realtime,thesis,lk,csrt)")
    suite.add_argument("--seed", type=int, default=0, help="simulator seed (default 0)")
    suite.add_argument("--markdown", metavar="FILE",
                       help="also write the combined report there (default DIR/results.md)")
    suite.set_defaults(func=_suite)

    baseline = subparsers.add_parser(
        "baseline", help="run a baseline tracker (lk, csrt) writing OUT.jsonl",
        description="Baseline trackers of other designs, same output format as softtrack track."
                    " lk: goodFeaturesToTrack + pyramidal LK + RANSAC homography from frame 0,"
                    " never re-detects.  csrt: OpenCV CSRT on the polygon's bounding box.")
    baseline.add_argument("method", choices=("lk", "csrt"))
    baseline.add_argument("input", metavar="INPUT", help="video file or folder of images")
    baseline.add_argument("--polygon", required=True, metavar="POLY.json",
                          help='{"polygon": [[x, y], ...]} in INPUT pixels')
    baseline.add_argument("--output", required=True, metavar="OUT.jsonl")
    baseline.set_defaults(func=_baseline)
