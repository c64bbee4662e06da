"""An AC that changes size faster than tissue can is never claimed (frame_area_change,
softtrack.track.resized_too_fast): on a real frame through the tracking step, in geometry, and as
a checked parameter that the thesis mode leaves off."""

import dataclasses

import numpy as np
import pytest

from softtrack import track
from softtrack.config import THESIS_OVERRIDES, TrackerConfig
from softtrack.geometry import polygon_area
from softtrack.preprocess import preprocess
from softtrack.synthetic import tissue_image

SQUARE = np.array([[200.0, 150.0], [330.0, 150.0], [330.0, 280.0], [200.0, 280.0]])


def scaled(polygon, k):
    c = polygon.mean(axis=0)
    return c + k * (polygon - c)


def test_resized_too_fast_compares_the_areas_both_ways():
    assert not track.resized_too_fast(SQUARE, scaled(SQUARE, 1.2), 1.5)   # area 1.44
    assert track.resized_too_fast(SQUARE, scaled(SQUARE, 1.25), 1.5)      # 1.56
    assert not track.resized_too_fast(SQUARE, scaled(SQUARE, 0.83), 1.5)  # 0.69
    assert track.resized_too_fast(SQUARE, scaled(SQUARE, 0.75), 1.5)      # 0.56: real2's jump
    assert not track.resized_too_fast(SQUARE, scaled(SQUARE, 0.5), 0.0)   # off
    assert not track.resized_too_fast(None, SQUARE, 1.5)                  # no frame before


@pytest.fixture(scope="module")
def real_frame_track():
    """A track on a real in-vivo frame (processing scale), its trackers the AC's corners."""
    config = TrackerConfig()
    p = preprocess(tissue_image(), config)
    inside = np.zeros(p.gray.shape, np.uint8)
    inside[150:280, 200:330] = 255
    corners = track.corner_points(p.gray, inside, 80)
    tr = track.start_track(corners, SQUARE, 1.0, config.max_trackers)
    lk, lk_back = track.lk_params(config)
    return config, p, tr, lk, lk_back


def step(real_frame_track, last_polygon, **params):
    """One tracking step from the frame to itself (the tissue did not move), the AC of the frame
    before given as ``last_polygon``."""
    config, p, tr, lk, lk_back = real_frame_track
    before = dataclasses.replace(tr, polygon=np.asarray(last_polygon, float))
    return track.advance(before, p, p, config.replace(**params), lk, lk_back)


def test_a_step_whose_ac_changed_size_too_fast_is_refused_on_a_real_frame(real_frame_track):
    # the trackers did not move, so the fit gives back the drawn square; the AC of the frame before
    # was 1.3x its side (area 1.69): the new AC is 0.59 of the last one's area, as on real2
    nxt, why = step(real_frame_track, scaled(SQUARE, 1.3))
    assert nxt is None and why == "the AC changed size too fast"
    # the same step with the check off claims the square
    nxt, why = step(real_frame_track, scaled(SQUARE, 1.3), frame_area_change=0.0)
    assert why == "" and nxt is not None
    assert polygon_area(nxt.polygon) == pytest.approx(polygon_area(SQUARE), rel=0.02)


def test_a_step_within_the_tissues_pace_is_claimed(real_frame_track):
    # 1.1x the side (area 1.21, about the fastest real change the scenes' truth has in a frame)
    for k in (1.1, 1 / 1.1):
        nxt, why = step(real_frame_track, scaled(SQUARE, k))
        assert why == "" and nxt is not None, (k, why)


def test_the_check_is_realtime_only_and_checked():
    assert TrackerConfig().frame_area_change == 1.5
    assert THESIS_OVERRIDES["frame_area_change"] == 0.0
    assert TrackerConfig.preset("thesis").frame_area_change == 0.0
    for bad in (1.0, 0.5, -2.0):
        with pytest.raises(ValueError, match="frame_area_change"):
            TrackerConfig(frame_area_change=bad)
