"""`softtrack track`: the tracker on a video file or a folder of images, one JSON line per frame."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from softtrack.cli import UserError


def register(sub) -> None:
    p = sub.add_parser(
        "track", help="track an active constraint through a video or an image folder",
        description="Track the polygon POLY.json (drawn on the first frame) through INPUT. Writes one "
                    "JSON line per input frame to OUT.jsonl: frame, phase, polygon (null = no AC "
                    "claimed), reliability, tracker_reliability, trackers, ms, refind_hops, "
                    "occluded_fraction (share of the AC instruments cover; null = no AC claimed).")
    p.add_argument("input", metavar="INPUT", help="video file, or folder of images (file-name order)")
    p.add_argument("--polygon", required=True, metavar="POLY.json",
                   help='{"polygon": [[x, y], ...]} in INPUT pixel coordinates')
    p.add_argument("--output", required=True, metavar="OUT.jsonl")
    p.add_argument("--overlay", metavar="OUT.mp4", help="also write the surgeon's overlay video")
    p.add_argument("--mode", choices=("realtime", "thesis"), default="realtime",
                   help="realtime: re-initialization in the background (default); thesis: synchronous")
    p.add_argument("--fps", type=float, default=None,
                   help="feed frames no faster than this (default: the video's rate, 25 for folders), "
                        "as a camera would; 0 = as fast as possible")
    p.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                   help="override a tracker parameter of softtrack.config.TrackerConfig (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


#: a polygon file larger than this is refused before it is parsed: the most vertices a polygon may
#: have (geometry.validate_polygon, 1000) take ~40 kB of JSON, and parsing a 15 MB file of a million
#: vertices took 2.4 s before its count could be refused
MAX_POLYGON_FILE_BYTES = 1 << 20


def read_polygon_file(path: str):
    """The "polygon" list of a POLY.json file; UserError naming the problem otherwise."""
    try:
        size = Path(path).stat().st_size
        if size > MAX_POLYGON_FILE_BYTES:
            raise UserError(f"polygon file {path} is {size} bytes; a polygon file is at most "
                            f"{MAX_POLYGON_FILE_BYTES} bytes (1000 vertices fit in ~40 kB)")
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"polygon file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"cannot read polygon file {path}: {exc}") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"polygon file {path} is not JSON: {exc.msg} (line {exc.lineno})") from None
    if not isinstance(data, dict) or "polygon" not in data:
        raise UserError(f'polygon file {path} must hold {{"polygon": [[x, y], ...]}}')
    return data["polygon"]


def parse_params(items):
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise UserError(f"--param needs KEY=VALUE, not {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value  # a bare string such as detector=kaze
    return out


def run(args: argparse.Namespace) -> int:
    import cv2

    from softtrack.config import TrackerConfig
    from softtrack.frames import FrameSource, InputError, wait_until_due
    from softtrack.geometry import PolygonError
    from softtrack.overlay import draw_overlay
    from softtrack.tracker import FrameError, Tracker

    polygon = read_polygon_file(args.polygon)
    try:
        config = TrackerConfig.from_mapping({"mode": args.mode, **parse_params(args.param)})
    except ValueError as exc:
        raise UserError(str(exc)) from None
    try:
        source = FrameSource(args.input)
    except InputError as exc:
        raise UserError(str(exc)) from None
    try:
        out = open(args.output, "w")
    except OSError as exc:
        raise UserError(f"cannot write {args.output}: {exc.strerror}") from None

    fps = source.fps if args.fps is None else args.fps
    tracker = Tracker(config)
    writer = None
    written = 0
    hz = None
    from tqdm import tqdm
    bar = tqdm(total=len(source) or None, unit="frame", file=sys.stderr, disable=args.quiet,
               dynamic_ncols=True)
    start = time.perf_counter()
    try:
        for i, frame in source:
            wait_until_due(start, i, fps)
            try:
                result = tracker.init(frame, polygon) if i == 0 else tracker.update(frame)
            except PolygonError as exc:
                raise UserError(f"bad polygon in {args.polygon}: {exc}") from None
            except FrameError as exc:
                raise UserError(f"frame {i}: {exc}") from None
            out.write(json.dumps(result.to_json()) + "\n")
            out.flush()
            written += 1
            if args.overlay:
                hz = 1000.0 / max(result.ms, 1e-3) if hz is None else 0.9 * hz + 0.1 * 1000.0 / max(result.ms, 1e-3)
                reinit = tracker.last_reinit.reliability if tracker.last_reinit is not None else None
                img = draw_overlay(frame, result, config, hz=hz, last_reinit_reliability=reinit)
                if writer is None:
                    writer = cv2.VideoWriter(args.overlay, cv2.VideoWriter_fourcc(*"mp4v"), fps or 25.0,
                                             (img.shape[1], img.shape[0]))
                    if not writer.isOpened():
                        raise UserError(f"cannot write overlay video {args.overlay}")
                writer.write(img)
            bar.update(1)
    except InputError as exc:
        raise UserError(f"{exc} ({written} frames written to {args.output})") from None
    except UserError as exc:
        if written:
            raise UserError(f"{exc}; stopped there, {written} frames written to {args.output}") from None
        raise
    finally:
        bar.close()
        tracker.close()
        out.close()
        source.close()
        if writer is not None:
            writer.release()
    if written == 0:
        raise UserError(f"no frames could be read from {args.input}")
    return 0
