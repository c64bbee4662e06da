"""The instrument mask (softtrack.instruments) and the tracker's use of it, on real da Vinci frames.

``davinci_stereo/tools`` has drawn instrument masks (1 = tissue, 0 = instrument, drawn loosely);
``davinci_stereo/clip`` is real tissue motion without instruments, over which a real instrument,
cut out of a tools frame with its mask, is composited.
"""

import json

import cv2
import numpy as np
import pytest

from softtrack import instruments
from softtrack.config import TrackerConfig
from softtrack.geometry import polygon_area, polygon_jaccard, polygon_mask
from softtrack.preprocess import resize
from softtrack.synthetic import data_dir
from softtrack.tracker import TRACKING, Tracker, TrackResult

#: the AC of issue 17's ping-pong check, on davinci_stereo/clip frame 0000
CLIP_POLYGON = np.array([[250, 200], [380, 190], [420, 280], [330, 340], [240, 300]], float)
#: what tools/bench_instrument_mask.py reported on the held-out frames 0021-0036 (both views), and
#: the margin below it a change may cost before this test says so
HELD_OUT_RECALL, HELD_OUT_PRECISION, MARGIN = 0.738, 0.522, 0.03


def tools_frame(index, view="left"):
    """A tools frame (740x540 BGR) and its instrument truth (bool, True = instrument)."""
    root = data_dir() / "davinci_stereo" / "tools"
    color = cv2.imread(str(root / view / f"{index:04d}.jpg"), cv2.IMREAD_COLOR)
    mask_dir = "tool_mask" if view == "left" else "tool_mask_right"
    truth = cv2.imread(str(root / mask_dir / f"{index:04d}.png"), cv2.IMREAD_GRAYSCALE) == 0
    return color, truth


def clip_frames(n):
    root = data_dir() / "davinci_stereo" / "clip" / "left"
    return [cv2.imread(str(root / f"{i:04d}.jpg"), cv2.IMREAD_COLOR) for i in range(n)]


def irrigator_cutout(scale=1.2):
    """The white irrigator of tools frame 0005 (left), cut out with its drawn mask eroded by 6 px
    (the drawn mask has a band of tissue around it), scaled: (BGR crop, bool mask)."""
    color, truth = tools_frame(5)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(truth.astype(np.uint8))
    right = [k for k in range(1, n) if stats[k, cv2.CC_STAT_LEFT] > 300]  # the needle driver is left
    k = max(right, key=lambda k: stats[k, cv2.CC_STAT_AREA])
    x, y, w, h = stats[k, :4]
    crop = color[y:y + h, x:x + w]
    cut = cv2.erode((labels[y:y + h, x:x + w] == k).astype(np.uint8), np.ones((13, 13), np.uint8))
    crop = cv2.resize(crop, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    cut = cv2.resize(cut, (crop.shape[1], crop.shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    return crop, cut


def composite(frame, crop, cut, top_left):
    """``frame`` with the cut-out pasted with its top-left corner at ``top_left`` (may be partly
    outside the frame)."""
    out = frame.copy()
    H, W = frame.shape[:2]
    h, w = cut.shape
    x0, y0 = int(top_left[0]), int(top_left[1])
    xs, ys, xe, ye = max(0, x0), max(0, y0), min(W, x0 + w), min(H, y0 + h)
    if xe > xs and ye > ys:
        sub = cut[ys - y0:ye - y0, xs - x0:xe - x0]
        out[ys:ye, xs:xe][sub] = crop[ys - y0:ye - y0, xs - x0:xe - x0][sub]
    return out


def track(frames, polygon, **overrides):
    tracker = Tracker(TrackerConfig.preset("realtime", **overrides))
    results = [tracker.init(frames[0], polygon)]
    results += [tracker.update(f) for f in frames[1:]]
    tracker.close()
    return results


# ------------------------------------------------------------------------------ the mask
def test_mask_recall_and_precision_on_held_out_frames_stay_where_the_benchmark_put_them():
    """Frames 0021-0036, both views, at the tracker's scale: what tools/bench_instrument_mask.py
    reports for them, within MARGIN. Both figures: a mask of everything has recall 1."""
    config = TrackerConfig()
    tp = fp = fn = 0
    for view in ("left", "right"):
        for index in range(21, 37):
            color, truth = tools_frame(index, view)
            color = resize(color, config.scale)
            truth = cv2.resize(truth.astype(np.uint8), (color.shape[1], color.shape[0]),
                               interpolation=cv2.INTER_NEAREST) > 0
            found = instruments.instrument_mask(color, config) > 0
            tp += np.count_nonzero(found & truth)
            fp += np.count_nonzero(found & ~truth)
            fn += np.count_nonzero(~found & truth)
    recall, precision = tp / (tp + fn), tp / (tp + fp)
    assert recall >= HELD_OUT_RECALL - MARGIN, (recall, precision)
    assert precision >= HELD_OUT_PRECISION - MARGIN, (recall, precision)


def test_mask_covers_a_real_instrument_and_not_plain_tissue():
    """The irrigator of tools frame 0010 is masked; the tissue of davinci_stereo/clip frame 0 (no
    instrument in view) mostly is not."""
    config = TrackerConfig()
    color, truth = tools_frame(10)
    crop, cut = irrigator_cutout(scale=0.5)
    found = instruments.instrument_mask(resize(color, 0.5), config) > 0
    small_truth = cv2.resize(truth.astype(np.uint8), (found.shape[1], found.shape[0]),
                             interpolation=cv2.INTER_NEAREST) > 0
    assert np.count_nonzero(found & small_truth) / np.count_nonzero(small_truth) >= 0.8
    tissue = resize(clip_frames(1)[0], 0.5)
    assert np.count_nonzero(instruments.instrument_mask(tissue, config)) / tissue[:, :, 0].size <= 0.1


def test_on_mask_and_covered_fraction():
    mask = np.zeros((10, 20), np.uint8)
    mask[:, :10] = 255
    pts = np.array([[2.2, 3.0], [15.0, 3.0], [-1.0, 3.0], [2.0, 30.0]])
    assert instruments.on_mask(mask, pts).tolist() == [True, False, False, False]
    square = np.array([[5.0, 0.0], [15.0, 0.0], [15.0, 9.0], [5.0, 9.0]])
    assert 0.4 <= instruments.covered_fraction(mask, square) <= 0.6
    assert instruments.covered_fraction(mask, square + 100) == 0.0


def test_a_tracker_lost_where_an_instrument_reaches_its_window_is_covered_not_lost():
    mask = np.zeros((100, 100), np.uint8)
    mask[:, 60:] = 255
    near = np.zeros_like(mask)
    near[:, 55:] = 255  # the instrument with its margin
    before = np.array([[45.0, 50.0], [20.0, 50.0], [70.0, 50.0], [57.0, 40.0]], np.float32)
    after = before + 1
    alive = np.array([False, False, True, True])
    # lost 10 px from the margin: within a 21 px LK window; lost far away: lost; followed onto the
    # instrument: covered; followed on the margin: still on tissue
    assert instruments.covered_trackers(mask, instruments.window_reach(near, 21), before, after, alive).tolist() == [
        True, False, True, False]


def test_margins_are_capped_by_the_ac_size_when_asked():
    config = TrackerConfig(instrument_margin=0.05, instrument_cover_margin=0.04, instrument_ac_margin=0.2)
    assert instruments.margins_px(config, 400.0, 50.0) == pytest.approx((10.0, 10.0))  # capped: 0.2 x 50
    assert instruments.margins_px(config, 400.0, 500.0) == pytest.approx((16.0, 20.0))  # the frame's
    assert instruments.margins_px(config, 400.0, None) == pytest.approx((16.0, 20.0))
    off = TrackerConfig(instrument_margin=0.05, instrument_cover_margin=0.04, instrument_ac_margin=0.0)
    assert instruments.margins_px(off, 400.0, 50.0) == pytest.approx((16.0, 20.0))
    with pytest.raises(ValueError):
        TrackerConfig(instrument_ac_margin=-0.1)


def test_a_small_ac_beside_a_real_instrument_keeps_more_trackers_with_the_margin_capped_by_its_size():
    """A 100 px AC (50 px at the processing scale) whose corner touches the irrigator of tools frame
    0012 (12 % of it on the loosely drawn mask): the frame's margin (25 px at 370x270) masks half of
    it; capped at 0.2 of its size more trackers start, and none on the instrument itself (the drawn
    mask eroded by its band of tissue)."""
    color, truth = tools_frame(12)
    body = cv2.erode(truth.astype(np.uint8), np.ones((13, 13), np.uint8))
    polygon = np.array([[420, 400], [520, 400], [520, 500], [420, 500]], float)
    counts = {}
    for cap in (0.0, 0.2):
        # the AC's own trackers: the ring around it (surround_width) reaches the drawn mask's loose
        # tip above the AC, whose eroded band still holds tissue (a* 21-24, as the tissue's)
        tracker = Tracker(TrackerConfig(instrument_ac_margin=cap, surround_width=0.0))
        try:
            tracker.init(color, polygon)
            counts[cap] = len(tracker.tracker_points)
            assert not instruments.on_mask(body, tracker.tracker_points).any(), cap
        finally:
            tracker.close()
    assert counts[0.2] >= 1.3 * counts[0.0], counts


def test_thesis_preset_has_no_instrument_masking():
    assert not TrackerConfig.preset("thesis").instrument_masking
    assert TrackerConfig.preset("realtime").instrument_masking


# ------------------------------------------------------------------------------ the tracker
def test_instrument_pixels_never_seed_trackers_on_a_real_frame():
    """An AC drawn 43 % over the irrigator's body in tools frame 0012: no tracker starts on the drawn
    instrument, and none is on softtrack's mask (with its margins capped by the AC's size, as the
    tracker makes it) or on the drawn instrument of its frame, at init or in the frames after
    (replenishment)."""
    frames = [tools_frame(i)[0] for i in range(12, 21)]
    truths = [tools_frame(i)[1] for i in range(12, 21)]
    truth = tools_frame(12)[1]
    polygon = np.array([[420, 420], [560, 380], [620, 530], [450, 535]], float)
    inside = polygon_mask(polygon, truth.shape) > 0
    assert 0.3 <= np.count_nonzero(inside & truth) / np.count_nonzero(inside) <= 0.7
    config = TrackerConfig()
    tracker = Tracker(config)
    try:
        tracker.init(frames[0], polygon)
        pts = tracker.tracker_points
        assert len(pts) >= config.min_trackers
        assert not instruments.on_mask(truth.astype(np.uint8), pts).any()
        ac_size = np.sqrt(polygon_area(polygon)) * config.scale  # the tracker's, processing px
        for frame, drawn in zip(frames[1:], truths[1:]):
            result = tracker.update(frame)
            if result.polygon is None:
                continue
            mask = instruments.instrument_mask(resize(frame, config.scale), config, ac_size)
            assert not instruments.on_mask(mask, tracker.tracker_points * config.scale).any()
            assert not instruments.on_mask(drawn.astype(np.uint8), tracker.tracker_points).any()
    finally:
        tracker.close()


def test_an_instrument_over_40_percent_of_the_ac_occludes_trackers_and_the_ac_stays_tracked():
    """A real irrigator arrives over 42 % of a real AC in one frame, stays 28 frames, and leaves
    in one frame, over real tissue motion (davinci_stereo/clip). The AC is claimed in every frame
    and stays where the same clip without the instrument puts it; occluded_fraction says how much
    of it the instrument covers."""
    frames = clip_frames(48)
    crop, cut = irrigator_cutout()
    H, W = frames[0].shape[:2]
    start = np.array([W - 0.35 * crop.shape[1], H - 0.35 * crop.shape[0]])
    over = start - 245.0 * np.array([1.0, 0.75])  # from the lower right, along the irrigator's axis
    occluded = [composite(f, crop, cut, over) if 11 <= k <= 38 else f for k, f in enumerate(frames)]
    clean = track(frames, CLIP_POLYGON)
    seen = track(occluded, CLIP_POLYGON)
    for k in range(1, len(frames)):
        assert seen[k].phase == TRACKING and seen[k].polygon is not None, (k, seen[k].phase)
        assert polygon_jaccard(seen[k].polygon, clean[k].polygon) >= 0.85, k
    assert all(0.3 <= seen[k].occluded_fraction <= 0.7 for k in range(11, 39))
    assert all(seen[k].occluded_fraction <= 0.05 for k in list(range(1, 10)) + list(range(41, 48)))


def test_occluded_fraction_is_in_the_jsonl_and_null_when_nothing_is_claimed():
    claimed = TrackResult(np.zeros((3, 2)), TRACKING, 1.0, 1.0, 10, 1.0, 3, occluded_fraction=0.25)
    assert json.loads(json.dumps(claimed.to_json()))["occluded_fraction"] == 0.25
    unclaimed = TrackResult(None, "reinit", None, None, 0, 1.0, 4)
    assert unclaimed.to_json()["occluded_fraction"] is None
    frames = clip_frames(3)
    thesis = Tracker(TrackerConfig.preset("thesis"))
    assert thesis.init(frames[0], CLIP_POLYGON).occluded_fraction is None  # no mask: nothing said
    thesis.close()
