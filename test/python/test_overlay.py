import numpy as np

from softtrack.config import TrackerConfig
from softtrack.overlay import GRAY, GREEN, RED, YELLOW, draw_overlay, reliability_color
from softtrack.tracker import TrackResult

CFG = TrackerConfig()


def test_reliability_colours_follow_the_thesis_thresholds():
    assert reliability_color(0.59, CFG) == RED
    assert reliability_color(0.6, CFG) == YELLOW
    assert reliability_color(0.849, CFG) == YELLOW
    assert reliability_color(0.85, CFG) == GREEN
    assert reliability_color(None, CFG) == GRAY


def test_overlay_draws_polygon_panel_and_circles_without_touching_the_input():
    frame = np.full((720, 1280, 3), 90, np.uint8)
    poly = np.array([[500, 300], [700, 300], [650, 450]], float)
    res = TrackResult(poly, "tracking", 0.9, 0.5, 120, 12.0, 7)
    out = draw_overlay(frame, res, CFG, hz=48.0, last_reinit_reliability=0.9)
    assert (frame == 90).all()  # a copy is drawn on
    assert out.shape == frame.shape
    # the polygon's edge, in the AC-reliability colour (green at 0.9)
    edge = out[300, 550:650]
    assert (np.abs(edge.astype(int) - GREEN).sum(axis=1) < 60).any()
    # the text panel (black box, white text) at the top left
    panel = out[5:100, 5:300]
    assert (panel == 0).mean() > 0.5 and (panel > 200).any()
    # circles at the top right: AC green (0.9), tracker reliability red (0.5)
    right = out[10:60, 1100:1280].reshape(-1, 3).astype(int)
    assert (np.abs(right - GREEN).sum(axis=1) < 30).sum() > 200
    assert (np.abs(right - RED).sum(axis=1) < 30).sum() > 200
    # no polygon claimed: nothing drawn in the middle, gray circles
    none = draw_overlay(frame, TrackResult(None, "reinit", None, None, 0, 3.0, 8), CFG)
    assert (none[300:460, 480:720] == 90).all()
    right = none[10:60, 1100:1280].reshape(-1, 3).astype(int)
    assert (np.abs(right - GRAY).sum(axis=1) < 30).sum() > 400
