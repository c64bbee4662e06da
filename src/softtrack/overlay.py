"""The surgeon's overlay (thesis figure 4.35): phase, Hz, re-initialization Jaccard, an
AC-reliability circle, a tracker-reliability circle and the AC polygon."""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

from softtrack.config import TrackerConfig

RED, YELLOW, GREEN, WHITE, GRAY = (40, 40, 230), (0, 215, 255), (60, 200, 60), (255, 255, 255), (150, 150, 150)


def reliability_color(value: Optional[float], config: TrackerConfig):
    """Red below the acceptance threshold, green at or above the green one, yellow between;
    gray when there is no value (nothing claimed)."""
    if value is None:
        return GRAY
    if value < config.reliability_accept:
        return RED
    return GREEN if value >= config.reliability_green else YELLOW


def draw_overlay(frame: np.ndarray, result, config: TrackerConfig, hz: Optional[float] = None,
                 last_reinit_reliability: Optional[float] = None) -> np.ndarray:
    """A copy of ``frame`` with the HUD drawn on it; ``result`` is a TrackResult."""
    out = frame.copy()
    h, w = out.shape[:2]
    s = max(0.5, w / 1280.0)
    thick = max(1, int(round(2 * s)))
    if result.polygon is not None:
        pts = np.round(result.polygon).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, reliability_color(result.reliability, config), thick + 1, cv2.LINE_AA)
    # text panel
    lines = [f"phase: {result.phase}",
             f"{hz:5.1f} Hz" if hz is not None else f"{result.ms:5.1f} ms",
             "reinit J: " + ("-" if last_reinit_reliability is None else f"{last_reinit_reliability:.2f}"),
             f"trackers: {result.trackers}"]
    panel_w, line_h = int(250 * s), int(26 * s)
    cv2.rectangle(out, (0, 0), (panel_w, line_h * len(lines) + int(10 * s)), (0, 0, 0), -1)
    for i, text in enumerate(lines):
        cv2.putText(out, text, (int(8 * s), line_h * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * s, WHITE,
                    thick if s > 1 else 1, cv2.LINE_AA)
    # the two reliability circles, labelled
    r = int(16 * s)
    for j, (label, value) in enumerate((("AC", result.reliability), ("TR", result.tracker_reliability))):
        cx, cy = w - int((40 + 70 * j) * s), int(30 * s)
        cv2.circle(out, (cx, cy), r, reliability_color(value, config), -1, cv2.LINE_AA)
        cv2.circle(out, (cx, cy), r, WHITE, 1, cv2.LINE_AA)
        cv2.putText(out, label, (cx - int(12 * s), cy + int(r + 18 * s)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.5 * s, WHITE, 1, cv2.LINE_AA)
    return out
