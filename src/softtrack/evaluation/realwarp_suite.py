"""The real-texture non-rigid scenes in ``softtrack suite``: issue #17's targets and figures.

Per scene (``softtrack simulate realN``) and method, on top of :func:`.suite.summarize`:

* ``bound``: the scene's best-homography bound (scene.json, computed when the scene was written:
  per frame with a true polygon, the least-squares homography from the resampled drawn polygon to
  the truth, and the Jaccard of the polygon it gives);
* ``low_cover_claimed_pct``: the share of the frames where an instrument covers less than half of
  the AC (and at least half of it is in the image, no blackout) with a claimed AC;
* ``blackout_recovery_frames``: frames from the first half-visible frame after the blackout to a
  claimed AC with J >= 0.5 (None: never within the time it had), and the same after the AC left
  the view (``leave_recovery_frames``).

The targets (realtime mode, strict rule, on the held-out scenes) are checked per scene.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List, Optional

from .report import fmt, table

#: (key, description, comparison, limit); "bound" = the scene's best-homography bound
REAL_TARGETS = (
    ("mean_jaccard_visible", "mean Jaccard while visible", ">=", 0.90),
    ("mean_jaccard_visible", "mean Jaccard while visible, above the best-homography bound", ">",
     "bound"),
    ("f1_08_strict", "F1@0.8 (strict rule)", ">=", 0.85),
    ("blackout_recovery_frames", "recovery after the blackout, frames", "<=", 5),
    ("low_cover_claimed_pct", "AC claimed where an instrument covers < half of it, %", ">=", 95.0),
)
#: an instrument covers "less than half" of the AC below this share of its area
LOW_COVER = 0.5


def _read_jsonl(path: Path) -> List[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def low_cover_claimed_pct(gt: List[dict], out: Dict[int, dict]) -> Optional[float]:
    """% of the frames with the AC present, at least half in the image, no blackout and an
    instrument over less than half of it, in which the method claimed an AC."""
    chosen = [g for g in gt if g["polygon"] is not None and not g.get("blackout")
              and g.get("in_image_fraction", 1.0) >= 0.5
              and g.get("instrument_fraction", 0.0) < LOW_COVER]
    if not chosen:
        return None
    claimed = sum(1 for g in chosen if (out.get(g["frame"]) or {}).get("polygon") is not None)
    return 100.0 * claimed / len(chosen)


def event_after(events: List[dict], frame: Optional[int]) -> Optional[dict]:
    """The first recovery event starting after ``frame`` (None if none)."""
    if frame is None:
        return None
    later = [e for e in events if e["visible_again"] > frame]
    return min(later, key=lambda e: e["visible_again"]) if later else None


def scene_figures(data_dir: Path, out_file: Path, result: dict) -> dict:
    """The real-texture figures of one run (module docstring)."""
    data_dir = Path(data_dir)
    meta = json.loads((data_dir / "scene.json").read_text())
    gt = _read_jsonl(data_dir / "gt.jsonl")
    out = {o["frame"]: o for o in _read_jsonl(out_file)}
    events = result["recovery"]["events"]
    blackout = meta.get("blackout_frames")
    after_blackout = event_after(events, blackout[1] if blackout else None)
    ofv = [g["frame"] for g in gt if g["visibility"] == "OFV"]
    after_leave = event_after(events, max(ofv) if ofv else None)

    def frames_of(event):
        if event is None:
            return None
        return event["frames"]

    return {
        "real": True, "split": meta.get("split"), "bound": meta.get("best_homography_bound"),
        "low_cover_claimed_pct": low_cover_claimed_pct(gt, out),
        "blackout_recovery_frames": frames_of(after_blackout),
        "blackout_recovered": after_blackout is not None and after_blackout["frames"] is not None,
        "leave_recovery_frames": frames_of(after_leave),
        "leave_recovered": after_leave is not None and after_leave["frames"] is not None,
        "instrument_frames_20_60": meta.get("frames_instrument_20_60pct"),
    }


def check_scene(row: dict) -> List[dict]:
    """Each real-texture target of one scene's run, with its value and verdict."""
    checks = []
    for key, description, comparison, limit in REAL_TARGETS:
        value = row.get(key)
        if limit == "bound":
            limit = row.get("bound")
        if key == "blackout_recovery_frames" and value is None and not row.get("blackout_recovered"):
            checks.append({"target": f"{description} <= 5", "value": "not recovered",
                           "passed": False})
            continue
        if value is None or limit is None:
            passed = None
        elif comparison == ">=":
            passed = value >= limit
        elif comparison == ">":
            passed = value > limit
        else:
            passed = value <= limit
        shown_limit = fmt(limit, 3) if isinstance(limit, float) and limit < 1.0 else f"{limit:g}" \
            if isinstance(limit, (int, float)) else "n/a"
        checks.append({"target": f"{description} {comparison} {shown_limit}", "value": value,
                       "passed": passed})
    return checks


def _verdict(passed) -> str:
    return {True: "PASS", False: "FAIL", None: "not measured"}[passed]


def scenes_table(rows, scenes, methods, markdown=False) -> str:
    headers = ("scene", "split", "method", "best-homography bound", "mean J visible",
               "beats bound", "F1@0.8 strict", "F1@0.5 strict", "blackout recovery frames",
               "leave-view recovery frames", "claimed where instrument < half, %",
               "TO/OFV claimed %", "claimed wrongly (J < 0.7 or absent), frames", "ms median",
               "ms p99")
    body = []
    for scene in scenes:
        for method in methods:
            r = rows.get(scene, {}).get(method)
            if r is None:
                body.append((scene, "", method, "failed") + ("",) * (len(headers) - 4))
                continue
            beats = None if r["bound"] is None or r["mean_jaccard_visible"] is None \
                else r["mean_jaccard_visible"] > r["bound"]
            blackout = fmt(r["blackout_recovery_frames"]) if r["blackout_recovered"] \
                else "not recovered"
            leave = fmt(r["leave_recovery_frames"]) if r.get("leave_recovered") \
                else "not recovered"
            body.append((scene, r["split"], method, fmt(r["bound"]), fmt(r["mean_jaccard_visible"]),
                         {True: "yes", False: "no", None: "n/a"}[beats], fmt(r["f1_08_strict"]),
                         fmt(r["f1_05_strict"]), blackout, leave,
                         fmt(r["low_cover_claimed_pct"], 1), fmt(r["hidden_claimed_pct"], 1),
                         fmt(r.get("wrong_claims_07")), fmt(r["ms_median"], 1), fmt(r["ms_p99"], 1)))
    return table(headers, body, markdown)


def targets_table(rows, scenes, method, markdown=False) -> str:
    body = []
    for scene in scenes:
        r = rows.get(scene, {}).get(method)
        if r is None:
            body.append((scene, "(run failed)", "", "FAIL"))
            continue
        for check in check_scene(r):
            value = check["value"]
            shown = value if isinstance(value, str) else fmt(value, 3 if isinstance(value, float)
                                                          and value <= 1.0 else 1)
            body.append((f"{scene} ({r['split']})", check["target"], shown,
                         _verdict(check["passed"])))
    return table(("scene", f"target ({method} mode, strict rule)", "measured", "verdict"), body,
                 markdown)


def markdown_lines(rows, scenes, methods, target_method, pingpong: Optional[dict]) -> List[str]:
    """The real-texture section of docs/results.md."""
    from softtrack.sim.realwarp import REAL_SCENES
    held_out = [s for s in scenes if REAL_SCENES[s].split == "held-out"]
    tuning = [s for s in scenes if REAL_SCENES[s].split == "tuning"]

    def names(chosen):
        return ", ".join(f"`{s}`" for s in chosen) or "none run"

    lines = [
        "## Real-texture non-rigid scenes (issue #17)",
        "",
        "Real frames of `../shared/data` under a known smooth non-rigid warp, a real instrument"
        " (cut out of `davinci_stereo/tools`) over the AC, a 0.5 s blackout and the AC leaving"
        " the view (`softtrack simulate realN`, docs/simulator.md). Tuning scenes: "
        + names(tuning) + "; held-out: " + names(held_out) + ". The best-homography bound"
        " is what any tracker moving the drawn polygon by one homography could at best reach.",
        "",
        scenes_table(rows, scenes, methods, markdown=True),
        "",
        f"### Targets on the held-out scenes ({target_method})",
        "",
        targets_table(rows, held_out, target_method, markdown=True) if held_out else "none run",
        "",
    ]
    if pingpong:
        from .pingpong import markdown_lines as pingpong_lines
        lines += pingpong_lines(pingpong)
    return lines
