"""The thesis-style figures of one run as PNG files (matplotlib, Agg backend: no display)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Tuple

PHASE_COLOURS = {"tracking": "#cfe8cf", "reinit": "#f6d0d0", "init": "#d0dcf6"}
HIDDEN_COLOUR = "#bbbbbb"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _spans(frames, labels):
    """(first frame, last frame + 1, label) of runs of equal labels."""
    spans = []
    start = 0
    for i in range(1, len(frames) + 1):
        if i == len(frames) or labels[i] != labels[start]:
            spans.append((frames[start], frames[i - 1] + 1, labels[start]))
            start = i
    return spans


def _shade_phases(ax, series) -> None:
    for first, last, phase in _spans(series["frames"], series["phase"]):
        colour = PHASE_COLOURS.get(phase, "#eeeeee")
        ax.axvspan(first, last, color=colour, alpha=0.6, lw=0)


def write_plots(series: dict, phase_lengths: List[int], directory, title: str
                ) -> List[Tuple[str, str]]:
    """Write jaccard.png, trackers.png, hz.png, phases.png into ``directory``.

    Returns (caption, file name) pairs for the report.
    """
    plt = _pyplot()
    from matplotlib.patches import Patch

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    frames = series["frames"]
    written = []

    fig, ax = plt.subplots(figsize=(10, 3.5))
    _shade_phases(ax, series)
    hidden = [f for f, v in zip(frames, series["visibility"]) if v in ("TO", "OFV")]
    if hidden:
        ax.plot(hidden, [0.02] * len(hidden), "|", color="k", ms=6, label="AC hidden (TO/OFV)")
    # NaN where there is no Jaccard (AC absent or not claimed), so the line breaks there
    ys = [float("nan") if j is None else j for j in series["jaccard"]]
    ax.plot(frames, ys, ".-", ms=2, lw=0.8, color="#1f4e9c", label="Jaccard")
    ax.set_ylim(0, 1.02)
    ax.set_xlim(frames[0], frames[-1] + 1)
    ax.set_xlabel("frame")
    ax.set_ylabel("Jaccard with the truth")
    handles = [Patch(color=c, label=p) for p, c in PHASE_COLOURS.items()]
    ax.legend(handles=ax.get_legend_handles_labels()[0] + handles, fontsize=7, loc="lower right")
    ax.set_title(f"{title}: AC quality, phases shaded")
    fig.tight_layout()
    fig.savefig(directory / "jaccard.png", dpi=100)
    plt.close(fig)
    written.append(("Jaccard over time, phases shaded", "jaccard.png"))

    fig, ax = plt.subplots(figsize=(10, 3))
    _shade_phases(ax, series)
    ax.plot(frames, series["trackers"], lw=0.9, color="#2c7a2c")
    ax.set_xlim(frames[0], frames[-1] + 1)
    ax.set_xlabel("frame")
    ax.set_ylabel("live trackers")
    ax.set_title(f"{title}: live trackers")
    fig.tight_layout()
    fig.savefig(directory / "trackers.png", dpi=100)
    plt.close(fig)
    written.append(("Live trackers over time", "trackers.png"))

    fig, ax = plt.subplots(figsize=(10, 3))
    pairs = [(f, 1000.0 / ms) for f, ms in zip(frames, series["ms"]) if ms > 0]
    if pairs:
        ax.plot([p[0] for p in pairs], [p[1] for p in pairs], lw=0.8, color="#9c4e1f")
    ax.set_xlim(frames[0], frames[-1] + 1)
    ax.set_yscale("log")
    ax.set_xlabel("frame")
    ax.set_ylabel("Hz (1000 / ms)")
    ax.set_title(f"{title}: execution speed")
    fig.tight_layout()
    fig.savefig(directory / "hz.png", dpi=100)
    plt.close(fig)
    written.append(("Execution speed over time", "hz.png"))

    fig, ax = plt.subplots(figsize=(6, 3.5))
    if phase_lengths:
        ax.hist(phase_lengths, bins=min(30, max(5, len(phase_lengths))), color="#555599")
    ax.set_xlabel("tracking phase length, frames")
    ax.set_ylabel("phases")
    ax.set_title(f"{title}: tracking phase lengths")
    fig.tight_layout()
    fig.savefig(directory / "phases.png", dpi=100)
    plt.close(fig)
    written.append(("Histogram of tracking phase lengths", "phases.png"))
    return written
