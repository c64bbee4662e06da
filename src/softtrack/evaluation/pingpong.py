"""GT-free ping-pong check on the real ``davinci_stereo/clip`` (issue #17).

The polygon ``[[250,200],[380,190],[420,280],[330,340],[240,300]]`` is drawn on frame 0000 and
tracked forward through the clip, then backward to frame 0000 (one sequence of 2n - 1 frames).
Two figures per method:

* the round-trip Jaccard: the polygon claimed on the last frame (frame 0000 again) against the
  drawn one.  A polygon that never moves passes it too;
* a texture score per frame: the normalized cross-correlation between the drawn AC's interior in
  frame 0 and the tracked AC's interior warped back into frame 0 by the fitted motion (here the
  least-squares homography from the drawn polygon to the tracked one, point to point: exact for
  a homography tracker), against the same score for the polygon that never moves (the current
  frame's pixels inside the drawn polygon).  Frames "where the tissue has moved" are those whose
  still score is below ``MOVED_NCC``.

Run as ``python -m softtrack.evaluation.pingpong [--out DIR] [--methods realtime,thesis,lk]``
(``softtrack suite`` runs it with the real-texture scenes).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import cv2
import numpy as np

from softtrack.cli import UserError

POLYGON = [[250, 200], [380, 190], [420, 280], [330, 340], [240, 300]]
#: the still polygon's texture score below which the tissue counts as moved
MOVED_NCC = 0.9
#: the interior is the drawn polygon eroded by this many pixels (its rim mixes in the background)
INTERIOR_EROSION_PX = 3
METHODS = ("realtime", "thesis", "lk")


def clip_frames(clip_dir: Path) -> List[Path]:
    frames = sorted(p for p in Path(clip_dir).glob("*.jpg"))
    if len(frames) < 2:
        raise UserError(f"ping-pong: no clip frames (*.jpg) in {clip_dir}")
    return frames


def pingpong_sequence(frames: Sequence[Path]) -> List[Path]:
    """Forward through the clip, then back to its first frame (the last frame once)."""
    frames = list(frames)
    return frames + frames[-2::-1]


def link_sequence(sequence: Sequence[Path], folder: Path) -> None:
    """``folder``/000000.jpg ... as symbolic links to the sequence's frames (read in name order)."""
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.jpg"):
        old.unlink()
    for i, path in enumerate(sequence):
        os.symlink(os.path.abspath(path), folder / f"{i:06d}.jpg")


def _gray(image: np.ndarray) -> np.ndarray:
    return cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (3, 3), 0).astype(np.float32)


def interior_mask(polygon: np.ndarray, size) -> np.ndarray:
    from softtrack.sim.realwarp import rasterize
    mask = rasterize(polygon, size).astype(np.uint8)
    k = 2 * INTERIOR_EROSION_PX + 1
    return cv2.erode(mask, np.ones((k, k), np.uint8)) > 0


def ncc(a: np.ndarray, b: np.ndarray) -> Optional[float]:
    a = a.astype(np.float64) - a.mean()
    b = b.astype(np.float64) - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return None if den <= 0 else float((a * b).sum() / den)


def resample_outline(polygon: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced along the closed outline of ``polygon``, from its first vertex."""
    poly = np.asarray(polygon, np.float64).reshape(-1, 2)
    ring = np.vstack([poly, poly[:1]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ring, axis=0), axis=1))])
    at = np.linspace(0.0, arc[-1], n, endpoint=False)
    return np.stack([np.interp(at, arc, ring[:, 0]), np.interp(at, arc, ring[:, 1])], axis=1)


#: points along both outlines when the claimed polygon has another vertex count than the drawn one
OUTLINE_POINTS = 64


def texture_scores(first: np.ndarray, current: np.ndarray, drawn: np.ndarray,
                   tracked: Optional[np.ndarray]) -> Dict[str, Optional[float]]:
    """The tracked and still texture scores of one frame (module docstring); the tracked one is
    None when nothing is claimed. The homography is fitted vertex to vertex; when the claimed
    polygon has another number of vertices (a deformable motion model splits the drawn edges so
    that the outline can bend: its first vertex is still the drawn first one), between points
    evenly spaced along both outlines from their first vertices."""
    h, w = first.shape[:2]
    mask = interior_mask(drawn, (w, h))
    g0, g = _gray(first), _gray(current)
    still = ncc(g0[mask], g[mask])
    score = None
    if tracked is not None and len(tracked) >= 3:
        src, dst = np.asarray(drawn, np.float64), np.asarray(tracked, np.float64)
        if len(src) != len(dst):
            src, dst = resample_outline(src, OUTLINE_POINTS), resample_outline(dst, OUTLINE_POINTS)
        H, _ = cv2.findHomography(src, dst, 0)
        if H is not None:
            # frame-0 pixel p shows what the tracker says is at H p in the current frame
            back = cv2.warpPerspective(g, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
            valid = cv2.warpPerspective(np.ones_like(g), H, (w, h),
                                        flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
            inside = mask & valid
            if inside.sum() >= 0.5 * mask.sum():
                score = ncc(g0[inside], back[inside])
    return {"tracked": score, "still": still}


def score_run(sequence: Sequence[Path], out_file: Path) -> dict:
    """Round-trip Jaccard and per-frame texture scores of one method's output."""
    from .metrics import jaccard
    from .records import load_out

    drawn = np.asarray(POLYGON, np.float64)
    out = load_out(out_file)
    first = cv2.imread(str(sequence[0]))
    size = (first.shape[1], first.shape[0])
    rows = []
    for i, path in enumerate(sequence):
        frame = out.get(i)
        tracked = None if frame is None else frame.polygon
        scores = texture_scores(first, cv2.imread(str(path)), drawn, tracked)
        rows.append({"frame": i, "source": path.name, "claimed": tracked is not None, **scores})
    last = out.get(len(sequence) - 1)
    round_trip = None if last is None or last.polygon is None else jaccard(last.polygon, drawn, size)
    moved = [r for r in rows if r["still"] is not None and r["still"] < MOVED_NCC]
    beaten = [r for r in moved if r["tracked"] is not None and r["tracked"] > r["still"]]
    tracked_values = [r["tracked"] for r in rows if r["tracked"] is not None]
    return {
        "frames": len(rows), "round_trip_jaccard": round_trip,
        "claimed_frames": sum(r["claimed"] for r in rows),
        "mean_tracked_ncc": float(np.mean(tracked_values)) if tracked_values else None,
        "min_tracked_ncc": float(np.min(tracked_values)) if tracked_values else None,
        "mean_still_ncc": float(np.mean([r["still"] for r in rows])),
        "min_still_ncc": float(np.min([r["still"] for r in rows])),
        "moved_frames": len(moved), "moved_frames_tracked_above_still": len(beaten),
        "rows": rows,
    }


def _track_command(method: str, folder: Path, polygon: Path, out_file: Path) -> List[str]:
    if method in ("lk", "csrt"):
        return [sys.executable, "-m", "softtrack", "baseline", method, str(folder), "--polygon",
                str(polygon), "--output", str(out_file)]
    return [sys.executable, "-m", "softtrack", "track", str(folder), "--polygon", str(polygon),
            "--output", str(out_file), "--mode", method, "--quiet"]


def run_pingpong(out_dir: Path, methods: Sequence[str], clip_dir: Optional[Path] = None) -> dict:
    """Track the ping-pong sequence with every method and score it; {method: figures}."""
    if clip_dir is None:
        from softtrack.synthetic import data_dir
        clip_dir = data_dir() / "davinci_stereo" / "clip" / "left"
    clip_dir = Path(clip_dir)
    if not clip_dir.is_dir():
        raise UserError(f"ping-pong: clip folder not found: {clip_dir}")
    sequence = pingpong_sequence(clip_frames(clip_dir))
    out_dir = Path(out_dir)
    folder = out_dir / "frames"
    link_sequence(sequence, folder)
    polygon = out_dir / "polygon.json"
    polygon.write_text(json.dumps({"polygon": POLYGON}) + "\n")
    results = {}
    for method in methods:
        out_file = out_dir / f"{method}.jsonl"
        done = subprocess.run(_track_command(method, folder, polygon, out_file),
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if done.returncode != 0:
            lines = done.stderr.strip().splitlines()
            results[method] = {"error": (lines[-1] if lines else f"exit {done.returncode}")[:300]}
            continue
        figures = score_run(sequence, out_file)
        with open(out_dir / f"{method}.scores.jsonl", "w") as f:
            for row in figures.pop("rows"):
                f.write(json.dumps(row) + "\n")
        results[method] = figures
    return {"clip": str(clip_dir), "frames": len(sequence), "polygon": POLYGON,
            "moved_ncc": MOVED_NCC, "methods": results}


def summary_rows(summary: dict) -> List[tuple]:
    from .report import fmt
    body = []
    for method, r in summary["methods"].items():
        if "error" in r:
            body.append((method, "failed: " + r["error"]) + ("",) * 6)
            continue
        body.append((method, fmt(r["round_trip_jaccard"]), f"{r['claimed_frames']}/{r['frames']}",
                     fmt(r["mean_tracked_ncc"]), fmt(r["min_tracked_ncc"]), fmt(r["mean_still_ncc"]),
                     fmt(r["min_still_ncc"]),
                     f"{r['moved_frames_tracked_above_still']}/{r['moved_frames']}"))
    return body


HEADERS = ("method", "round-trip Jaccard", "claimed frames", "texture NCC tracked (mean)",
           "tracked (min)", "still polygon (mean)", "still (min)",
           "moved frames with tracked > still")


def markdown_lines(summary: dict) -> List[str]:
    from .report import table
    return [
        "### Ping-pong on `davinci_stereo/clip` (no ground truth)",
        "",
        f"The polygon {json.dumps(summary['polygon'])} drawn on frame 0000, tracked forward"
        f" through the clip and back ({summary['frames']} frames). Texture score: NCC between the"
        " drawn AC's interior in frame 0 and the tracked AC's interior warped back by the"
        " homography from the drawn to the tracked polygon; the still polygon's is the current"
        f" frame's pixels inside the drawn polygon. Moved frames: the still score < {MOVED_NCC}."
        " Target: round-trip Jaccard >= 0.95 and tracked > still on every moved frame."
        " Per-frame scores: `<suite out>/pingpong/<method>.scores.jsonl`.",
        "",
        table(HEADERS, summary_rows(summary), markdown=True),
        "",
    ]


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m softtrack.evaluation.pingpong",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="pingpong-out", metavar="DIR")
    parser.add_argument("--methods", default=",".join(METHODS), metavar="LIST")
    parser.add_argument("--clip", default=None, metavar="DIR",
                        help="folder of the clip's frames"
                             " (default: the shared davinci_stereo/clip/left)")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    args = parser.parse_args(argv)
    try:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        unknown = [m for m in methods if m not in ("realtime", "thesis", "lk", "csrt")]
        if unknown or not methods:
            raise UserError(f"--methods: unknown {', '.join(unknown) or '(none)'}")
        summary = run_pingpong(Path(args.out), methods, Path(args.clip) if args.clip else None)
    except UserError as exc:
        print(f"softtrack: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(summary))
    else:
        from .report import table
        print(table(HEADERS, summary_rows(summary)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
