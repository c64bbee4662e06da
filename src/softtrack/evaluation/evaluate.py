"""All figures of one tracker output against its ground truth, as one JSON-ready dictionary.

Which frames feed which figure:

* scored frames = GT frames whose number is a multiple of ``every`` (``every`` = 50 reproduces
  the thesis's labelling step).  AC quality, the confusion tables and the visibility table use
  the scored frames only.
* recovery times always use every GT frame: with a 50-frame step they could not be measured.
* live trackers, speed, reliability and phases come from the OUT file alone (all its frames).

Missing frames are counted, never dropped silently: a GT frame without an OUT line is scored as
"not claimed" (the tracker said nothing); an OUT frame without a GT line is not scored (there is
no truth for it) but still counts for speed and phases.  An OUT polygon with fewer than 3 points
is a claim with Jaccard 0.  Each of these cases adds a line to ``notes``.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Tuple

from . import metrics
from .records import VISIBILITIES, GtFrame, OutFrame

HIDDEN_VISIBILITIES = ("TO", "OFV")


def frame_table(out: Dict[int, OutFrame], gt: Dict[int, GtFrame],
                image_size: Optional[Tuple[int, int]]) -> List[dict]:
    """Per GT frame (in order): present, claimed, Jaccard (present and claimed only), visibility,
    half_visible, and whether the OUT line exists."""
    rows = []
    for frame in sorted(gt):
        truth = gt[frame]
        output = out.get(frame)
        claimed = output is not None and output.claimed
        value = None
        if truth.present and claimed:
            value = metrics.jaccard(output.polygon, truth.polygon, image_size)
        # at least half visible: by the GT's own visible fraction when it has one (an AC under an
        # instrument is labelled PO from the first uncovered pixel on), else by the image bounds
        if truth.visible_fraction is not None:
            half_visible = truth.present and truth.visible_fraction >= metrics.HALF_VISIBLE_FRACTION
        else:
            half_visible = truth.present and (
                image_size is None
                or metrics.inside_fraction(truth.polygon, image_size) >= metrics.HALF_VISIBLE_FRACTION)
        rows.append({"frame": frame, "visibility": truth.visibility, "present": truth.present,
                     "claimed": claimed, "jaccard": value, "half_visible": half_visible,
                     "has_out": output is not None})
    return rows


def _detection(rows: List[dict]) -> Dict[str, Dict[str, dict]]:
    triples = [(row["present"], row["claimed"], row["jaccard"]) for row in rows]
    result = {}
    for rule in metrics.RULES:
        result[rule] = {}
        for threshold in metrics.THRESHOLDS:
            counts = metrics.confusion(triples, threshold, rule)
            result[rule][f"{threshold:g}"] = {**counts, **metrics.detection_scores(counts)}
    return result


def _visibility(rows: List[dict]) -> Dict[str, dict]:
    table = {}
    for visibility in VISIBILITIES:
        chosen = [row for row in rows if row["visibility"] == visibility]
        claimed = [row for row in chosen if row["claimed"]]
        values = [row["jaccard"] for row in claimed if row["jaccard"] is not None]
        table[visibility] = {
            "frames": len(chosen), "claimed": len(claimed),
            "claimed_fraction": len(claimed) / len(chosen) if chosen else None,
            "mean_jaccard_claimed": metrics.summary_stats(values)["mean"]}
    hidden = [row for row in rows if row["visibility"] in HIDDEN_VISIBILITIES]
    hidden_claimed = sum(row["claimed"] for row in hidden)
    table["TO+OFV"] = {"frames": len(hidden), "claimed": hidden_claimed,
                       "claimed_fraction": hidden_claimed / len(hidden) if hidden else None,
                       "mean_jaccard_claimed": None}
    return table


def _recovery(rows: List[dict]) -> dict:
    events = metrics.recovery_events(
        [row["frame"] for row in rows],
        [row["visibility"] in HIDDEN_VISIBILITIES for row in rows],
        [row["half_visible"] for row in rows],
        [row["jaccard"] is not None and row["jaccard"] >= metrics.RECOVERY_JACCARD
         for row in rows])
    done = [event["frames"] for event in events if event["frames"] is not None]
    stats = metrics.summary_stats(done)
    return {"events": events, "recovered": len(done), "not_recovered": len(events) - len(done),
            "mean_frames": stats["mean"], "max_frames": stats["max"]}


def _phases(out_frames: List[OutFrame]) -> dict:
    phases = [frame.phase for frame in out_frames]
    counts: Dict[str, int] = {}
    for phase in phases:
        counts[phase] = counts.get(phase, 0) + 1
    runs = metrics.runs_of(phases, "tracking")
    lengths = [length for _, length in runs]
    effective = [length for length in lengths if length >= metrics.EFFECTIVE_PHASE_FRAMES]
    return {"counts": counts, "tracking_runs": lengths,
            "tracking_run_starts": [out_frames[start].frame for start, _ in runs],
            "tracking": metrics.summary_stats(lengths),
            "effective_min_frames": metrics.EFFECTIVE_PHASE_FRAMES,
            "effective_runs": effective, "effective": metrics.summary_stats(effective)}


def evaluate(out: Dict[int, OutFrame], gt: Dict[int, GtFrame], every: int = 1,
             image_size: Optional[Tuple[int, int]] = None,
             rows: Optional[List[dict]] = None) -> dict:
    """Every figure of the thesis for one run (see the module docstring for which frames count).

    ``image_size`` = (width, height) clips polygons to the image and defines "half visible"
    (see :mod:`.metrics`); None means no clipping and every present frame counts as half visible.
    ``rows`` is :func:`frame_table`'s result when the caller has it already (the plots need it).
    """
    if every < 1:
        raise ValueError("every must be >= 1")
    if rows is None:
        rows = frame_table(out, gt, image_size)
    scored = [row for row in rows if row["frame"] % every == 0]
    out_frames = [out[frame] for frame in sorted(out)]
    notes = []

    missing_out = [row["frame"] for row in rows if not row["has_out"]]
    missing_out_scored = [row for row in scored if not row["has_out"]]
    if missing_out:
        notes.append(f"{len(missing_out)} GT frame(s) have no OUT line"
                     f" ({len(missing_out_scored)} of them scored): counted as not claimed")
    missing_gt = sorted(set(out) - set(gt))
    if missing_gt:
        notes.append(f"{len(missing_gt)} OUT frame(s) have no GT line: not scored"
                     " (still counted for speed, trackers and phases)")
    degenerate = [frame.frame for frame in out_frames if frame.degenerate]
    if degenerate:
        notes.append(f"{len(degenerate)} OUT polygon(s) with fewer than 3 points:"
                     " counted as claimed with Jaccard 0")
    if image_size is None:
        notes.append("image size unknown: polygons not clipped to the image, every present"
                     " frame counts as half visible")

    present = [row for row in scored if row["present"]]
    claimed_values = [row["jaccard"] for row in present if row["claimed"]]
    visible_values = [row["jaccard"] if row["claimed"] else 0.0 for row in present]
    ms = [frame.ms for frame in out_frames]
    hz = [1000.0 / value for value in ms if value > 0]
    if len(hz) < len(ms):
        notes.append(f"{len(ms) - len(hz)} OUT frame(s) with ms = 0: left out of the Hz figures")

    return {
        "inputs": {"every": every, "image_size": list(image_size) if image_size else None,
                   "clipped_to_image": image_size is not None},
        "frames": {"gt": len(gt), "out": len(out), "scored": len(scored),
                   "scored_present": len(present), "gt_without_out": len(missing_out),
                   "scored_gt_without_out": len(missing_out_scored),
                   "out_without_gt": len(missing_gt), "degenerate_out_polygons": len(degenerate)},
        "quality": {"claimed_while_visible": metrics.summary_stats(claimed_values),
                    "visible_unclaimed_as_zero": metrics.summary_stats(visible_values)},
        "detection": _detection(scored),
        "visibility": _visibility(scored),
        "recovery": _recovery(rows),
        "trackers": metrics.summary_stats(frame.trackers for frame in out_frames),
        "speed": {"ms": metrics.summary_stats(ms), "hz": metrics.summary_stats(hz),
                  "hz_of_mean_ms": (1000.0 / (sum(ms) / len(ms))) if ms and sum(ms) > 0 else None},
        "reliability": metrics.summary_stats(
            f.reliability for f in out_frames if f.reliability is not None),
        "tracker_reliability": metrics.summary_stats(
            f.tracker_reliability for f in out_frames if f.tracker_reliability is not None),
        "phases": _phases(out_frames),
        "notes": notes,
    }


def time_series(out: Dict[int, OutFrame], rows: List[dict]) -> dict:
    """Per-frame series for the plots: frame numbers, Jaccard (None where not scored), phase,
    trackers and ms from the OUT file."""
    frames = sorted(out)
    by_frame = {row["frame"]: row for row in rows}
    return {
        "frames": frames,
        "jaccard": [by_frame[f]["jaccard"] if f in by_frame else None for f in frames],
        "visibility": [by_frame[f]["visibility"] if f in by_frame else None for f in frames],
        "phase": [out[f].phase for f in frames],
        "trackers": [out[f].trackers for f in frames],
        "ms": [out[f].ms for f in frames],
    }
