"""Tool-tip distance against known geometry, and the cases that must say UNKNOWN."""

import numpy as np
import pytest

from softtrack.tool_distance import (OK, REFUSE, STOP, UNKNOWN, USE, WAIT, WARN, ConstraintIndex,
                                     ConstraintHistory, assess, level_for, outside_instrument,
                                     points_verdict)


def plane(n=200, z=0.08, half=0.01):
    """An n x n grid of points on the plane Z = z, 2*half wide, as a stereo cloud of tissue would be."""
    g = np.linspace(-half, half, n)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def test_distance_closest_point_and_direction_to_a_plane():
    idx = ConstraintIndex(plane())
    tip = np.array([0.002, -0.001, 0.07])  # 10 mm in front of the plane, over its interior
    a = assess(idx, tip, True, 0.0, 0.5, 0.015, 0.006)
    assert a.distance == pytest.approx(0.010, abs=1e-4)
    assert np.allclose(a.closest[:2], tip[:2], atol=1e-4) and a.closest[2] == pytest.approx(0.08)
    assert np.allclose(a.direction, [0, 0, -1], atol=0.01)  # from the tissue towards the tip (grid: 0.1 mm)
    assert a.level == WARN
    # beside the patch: the closest point is on its edge
    a = assess(idx, np.array([0.03, 0.0, 0.08]), True, 0.0, 0.5, 0.015, 0.006)
    assert a.distance == pytest.approx(0.02, abs=1e-4) and a.level == OK
    assert a.closest[0] == pytest.approx(0.01)


def test_levels_from_the_two_thresholds():
    assert level_for(0.020, 0.015, 0.006) == OK
    assert level_for(0.015, 0.015, 0.006) == WARN
    assert level_for(0.006, 0.015, 0.006) == STOP
    assert level_for(float("nan"), 0.015, 0.006) == UNKNOWN


def test_the_level_is_that_of_the_lower_bound():
    # 7 mm measured with a 2 mm error: the tip may be 5 mm away, under the STOP threshold
    assert level_for(0.007, 0.015, 0.006, error=0.002) == STOP
    assert level_for(0.0165, 0.015, 0.006, error=0.002) == WARN
    assert level_for(0.0175, 0.015, 0.006, error=0.002) == OK
    a = assess(ConstraintIndex(plane()), np.array([0.0, 0.0, 0.073]), True, 0.0, 0.5, 0.015, 0.006, error=0.002)
    assert a.level == STOP and a.distance == pytest.approx(0.007, abs=1e-4)  # the measured distance is kept


def test_the_constraint_history_keys_on_stamps_not_arrival():
    h = ConstraintHistory()
    assert h.seen(100, True) and h.seen(200, True)
    assert not h.seen(150, False)  # a late "lost" of an older frame: not the newest ...
    assert (h.stamp, h.valid) == (200, True)
    assert h.barred(150) and h.barred(120) and not h.barred(180)  # ... but it bars its frame and before
    assert h.seen(200, False) and not h.valid  # the same frame again: the later word counts
    assert h.barred(200)
    assert h.seen(300, True, new_definition=True)
    assert h.barred(250) and not h.barred(300)  # points of the AC before the new one
    h.reset()  # ROS time went back
    assert h.seen(50, True) and (h.stamp, h.valid) == (50, True) and not h.barred(50)


def test_a_lost_constraint_stamped_before_the_newest_one_still_ends_it():
    # The watchdog's "lost" carries the tracker's clock, not an image's stamp: with a paused bag
    # (ROS time held) or a camera clock ahead of the tracker's, it is older than the newest valid
    # constraint. It must bar that constraint's points all the same: before, the newest stayed
    # valid, its points gave OK after "lost" until the cloud's own watchdog fired.
    h = history((100, True), (200, True))
    h.seen(150, False, lost=True)
    assert (h.stamp, h.valid) == (200, False) and h.barred(200)
    assert points_verdict(200, h, 0.0, patience=0.1)[0] == REFUSE
    assert h.seen(250, True) and points_verdict(250, h, 0.0, patience=0.1)[0] == USE  # the next image
    # an invalid message of an image (reinit) keeps its own stamp
    h = history((100, True), (200, True), (150, False))
    assert (h.stamp, h.valid) == (200, True)


def test_a_dropped_frame_says_nothing_of_the_constraint():
    # an image the tracker had no time for, between two valid ones of the same AC: the older
    # frame's points (the dense cloud lags) still give a level; a reinit in its place would bar them
    h = history((100, True), (200, True))
    assert not h.seen(300, False, dropped=True)
    assert points_verdict(100, h, 0.0, patience=0.1)[0] == USE
    h.seen(300, False)
    assert points_verdict(100, h, 0.0, patience=0.1)[0] == REFUSE


def history(*messages):
    h = ConstraintHistory()
    for m in messages:
        h.seen(*m)
    return h


@pytest.mark.parametrize("points, h, waited, verdict, words", [
    (200, history((200, True)), 0.0, USE, ""),
    (None, history((200, True)), 5.0, REFUSE, "no constraint points received yet"),
    # older valid points after a newer invalid constraint: never a level, at once, whatever the order
    (100, history((100, True), (200, False)), 0.0, REFUSE, "not valid"),
    (100, history((100, True), (200, False), (300, True)), 0.0, REFUSE, "lost, re-initialized"),
    (100, history((100, True), (300, True), (200, False)), 0.0, REFUSE, "lost, re-initialized"),
    # ... or after a new AC was defined
    (100, history((100, True), (200, True, True)), 0.0, REFUSE, "redefined"),
    # older points of a valid frame, every constraint since valid: the dense cloud lags the tracker
    (100, history((100, True), (200, True)), 0.0, USE, ""),
    # points whose constraint message has not come: wait for it, then UNKNOWN
    (300, history((200, True)), 0.01, WAIT, ""),
    (300, history((200, True)), 0.2, REFUSE, "no constraint message"),
    (300, ConstraintHistory(), 0.01, WAIT, ""),
    (300, ConstraintHistory(), 0.2, REFUSE, "no constraint message"),
    (150, history((100, True), (200, True)), 0.2, REFUSE, "no valid constraint message of the"),
])
def test_which_points_may_give_a_level(points, h, waited, verdict, words):
    v, why = points_verdict(points, h, waited, patience=0.1)
    assert v == verdict and words in why


@pytest.mark.parametrize("index, tip, valid, age, words", [
    (None, np.zeros(3), True, 0.0, "no constraint"),
    ("plane", np.zeros(3), False, 0.0, "not valid"),
    ("plane", np.zeros(3), True, 1.0, "old"),
    ("empty", np.zeros(3), True, 0.0, "no 3D points"),
    ("plane", None, True, 0.0, "no transform"),
])
def test_unknown_is_never_ok(index, tip, valid, age, words):
    idx = {None: None, "plane": ConstraintIndex(plane(20)), "empty": ConstraintIndex(np.zeros((0, 3)))}[index]
    a = assess(idx, tip, valid, age, 0.5, 0.015, 0.006)
    assert a.level == UNKNOWN and words in a.reason and np.isnan(a.distance)


def test_the_instruments_own_points_are_left_out():
    tissue = plane(100)
    tip = np.array([0.0, 0.0, 0.074])  # 6 mm above the tissue
    shaft = np.array([0.0, 0.0, -1.0])  # the shaft goes back towards the camera
    instrument = np.stack([np.zeros(50), np.zeros(50), np.linspace(0.074, 0.03, 50)], axis=1)
    idx = ConstraintIndex(np.vstack([tissue, instrument]))
    naive = assess(idx, tip, True, 0.0, 0.5, 0.015, 0.005)
    assert naive.distance < 1e-6 and naive.level == STOP  # the tip's own points
    a = assess(idx, tip, True, 0.0, 0.5, 0.015, 0.005, shaft_dir=shaft, radius=0.004, length=0.2)
    assert a.distance == pytest.approx(0.006, abs=2e-4) and a.level == WARN
    assert outside_instrument(instrument, tip, shaft, 0.004, 0.2).sum() == 0


def test_fifty_thousand_points_query_is_a_tree_query():
    rng = np.random.default_rng(0)
    idx = ConstraintIndex(rng.uniform(-0.02, 0.02, (50000, 3)) + [0, 0, 0.08])
    tips = rng.uniform(-0.03, 0.03, (20, 3)) + [0, 0, 0.06]
    for tip in tips:
        d, q = idx.closest(tip)
        brute = np.min(np.linalg.norm(idx.points - tip, axis=1))
        assert d == pytest.approx(brute)


def test_thinning_bounds_the_tree_and_keeps_the_distance():
    pts = plane(300)  # 90 000 points, 0.067 mm apart
    full = ConstraintIndex(pts)
    thin = ConstraintIndex(pts, max_points=8000)
    assert len(thin) <= 8000 and thin.thinned_from == 90000
    tip = np.array([0.0013, -0.0027, 0.07])
    d_full, _ = full.closest(tip)
    d_thin, _ = thin.closest(tip)
    assert d_full == pytest.approx(0.010, abs=1e-5)
    assert abs(d_thin - d_full) < 0.0005  # thinning costs well under a millimetre
