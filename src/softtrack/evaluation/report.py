"""Readable tables of an evaluation result, as plain text (terminal) or markdown (report.md)."""

from __future__ import annotations

from typing import List, Optional, Sequence

from . import metrics
from .records import VISIBILITIES


def fmt(value, digits: int = 3) -> str:
    """A number for a table: None -> "n/a", integers as they are, floats to ``digits``."""
    if value is None:
        return "n/a"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}f}"


def table(headers: Sequence[str], rows: Sequence[Sequence], markdown: bool = False) -> str:
    """An aligned text table, or a GitHub markdown table."""
    cells = [[str(c) for c in headers]] + [[str(c) for c in row] for row in rows]
    if markdown:
        lines = ["| " + " | ".join(cells[0]) + " |",
                 "|" + "|".join("---" for _ in headers) + "|"]
        lines += ["| " + " | ".join(row) + " |" for row in cells[1:]]
        return "\n".join(lines)
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _stats_row(name: str, stats: dict, digits: int = 3) -> List[str]:
    return [name, fmt(stats["n"]), fmt(stats["mean"], digits), fmt(stats["std"], digits),
            fmt(stats["min"], digits), fmt(stats["max"], digits)]


STATS_HEADERS = ("figure", "n", "mean", "std", "min", "max")


def sections(result: dict, markdown: bool = False) -> List[tuple]:
    """(title, body) of every section of the report."""
    out = []
    frames = result["frames"]
    inputs = result["inputs"]
    size = inputs["image_size"]
    out.append(("Frames", table(("figure", "value"), [
        ("GT frames", frames["gt"]), ("OUT frames", frames["out"]),
        ("scored frames (every %d)" % inputs["every"], frames["scored"]),
        ("scored frames with the AC present (SAV/PO)", frames["scored_present"]),
        ("image size / clipped to image", f"{size[0]}x{size[1]} / yes" if size else "unknown / no"),
    ], markdown)))
    if result["notes"]:
        out.append(("Notes", "\n".join(f"- {note}" for note in result["notes"])))

    quality = result["quality"]
    out.append(("AC quality (Jaccard with the truth, scored frames with the AC present)", table(
        STATS_HEADERS,
        [_stats_row("Jaccard, frames with a claimed AC", quality["claimed_while_visible"]),
         _stats_row("Jaccard, unclaimed frames as 0", quality["visible_unclaimed_as_zero"])],
        markdown)))

    for rule in metrics.RULES:
        rows = []
        for threshold, cell in result["detection"][rule].items():
            rows.append((threshold, cell["TP"], cell["FP"], cell["FN"], cell["TN"],
                         cell["ignored"], fmt(cell["precision"]), fmt(cell["recall"]),
                         fmt(cell["accuracy"]), fmt(cell["f1"])))
        title = ("Detection, strict rule (J < t with a claimed AC = one FP and one FN)"
                 if rule == "strict" else
                 "Detection, thesis rule (J < t with a claimed AC = ignored)")
        out.append((title, table(("J >=", "TP", "FP", "FN", "TN", "ignored", "precision",
                                  "recall", "accuracy", "F1"), rows, markdown)))

    vis = result["visibility"]
    out.append(("Visibility (scored frames)", table(
        ("visibility", "frames", "AC claimed", "claimed %", "mean J of claimed"),
        [(name, vis[name]["frames"], vis[name]["claimed"],
          fmt(None if vis[name]["claimed_fraction"] is None
              else 100 * vis[name]["claimed_fraction"], 1),
          fmt(vis[name]["mean_jaccard_claimed"])) for name in VISIBILITIES + ("TO+OFV",)],
        markdown)))

    rec = result["recovery"]
    event_rows = [(e["visible_again"], fmt(e["recovered_at"]), fmt(e["frames"]),
                   fmt(e["window"])) for e in rec["events"]]
    body = (f"events: {len(rec['events'])}, recovered: {rec['recovered']},"
            f" not recovered: {rec['not_recovered']}, mean frames: {fmt(rec['mean_frames'], 1)},"
            f" max frames: {fmt(rec['max_frames'], 0)}")
    if event_rows:
        body += "\n\n" + table(("half visible again at", "recovered at (J >= 0.5)", "frames",
                                "frames available if not recovered"), event_rows, markdown)
    out.append(("Recovery after total occlusion / out of view", body))

    speed = result["speed"]
    out.append(("Trackers, speed, reliability", table(STATS_HEADERS, [
        _stats_row("live trackers", result["trackers"], 1),
        _stats_row("ms per frame", speed["ms"], 2),
        _stats_row("Hz (1000 / ms per frame)", speed["hz"], 1),
        _stats_row("reliability index", result["reliability"]),
        _stats_row("tracker reliability", result["tracker_reliability"]),
    ], markdown) + f"\n\nms per frame: median {fmt(speed['ms']['median'], 2)},"
        f" p99 {fmt(speed['ms']['p99'], 2)}; Hz of the mean ms: {fmt(speed['hz_of_mean_ms'], 1)}"))

    phases = result["phases"]
    counts = ", ".join(f"{name}: {n}" for name, n in sorted(phases["counts"].items()))
    out.append(("Tracking phases (runs of consecutive 'tracking' frames)", table(
        STATS_HEADERS,
        [_stats_row("phase length, frames", phases["tracking"], 1),
         _stats_row(f"effective phase (>= {phases['effective_min_frames']} frames)",
                    phases["effective"], 1)], markdown) + f"\n\nframes per phase: {counts}"))
    return out


def format_text(result: dict) -> str:
    """The report for a terminal."""
    parts = []
    for title, body in sections(result, markdown=False):
        parts.append(f"{title}\n{'=' * len(title)}\n{body}")
    return "\n\n".join(parts) + "\n"


def format_markdown(result: dict, title: str, plots: Optional[Sequence[tuple]] = None) -> str:
    """report.md: the same tables, then the plots ((caption, relative path) pairs) linked."""
    parts = [f"# {title}"]
    for section_title, body in sections(result, markdown=True):
        parts.append(f"## {section_title}\n\n{body}")
    if plots:
        parts.append("## Plots\n\n" + "\n\n".join(f"![{caption}]({path})"
                                                   for caption, path in plots))
    return "\n\n".join(parts) + "\n"
