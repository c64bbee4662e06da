"""The tracking step's bound on projective warps (``track_horizon_distance``), on a real frame.

A homography whose horizon (the line it sends to infinity) crosses the view, but lies several AC
sizes from the AC, is a mild local perspective there: the realtime tracker follows it. The check
before 24 Dec 2026 (the thesis mode's, ``track_horizon_distance`` 0) refused it as soon as the
horizon passed between the image origin and the AC, wherever the AC was, and lost the AC.
"""

import cv2
import numpy as np

from softtrack.config import TrackerConfig
from softtrack.geometry import polygon_jaccard, transform_points
from softtrack.synthetic import tissue_image

#: the AC's centre and size (full-resolution px) and where the horizon ends up: this many AC sizes
#: left of the centre (3 from the nearest vertex)
CENTRE, SIZE, HORIZON_SIZES = np.array([900.0, 560.0]), 200.0, 3.5
FRAMES = 24


def _perspective(t: float) -> np.ndarray:
    """The warp of frame ``t`` in [0, 1]: the identity at the AC's centre, a horizon that moves in
    from far left of the origin (t small) to HORIZON_SIZES AC sizes left of the AC (t = 1)."""
    p = t / (HORIZON_SIZES * SIZE)
    centred = np.array([[1.0, 0, 0], [0, 1.0, 0], [p, 0, 1.0]])
    to_centre = np.array([[1.0, 0, -CENTRE[0]], [0, 1.0, -CENTRE[1]], [0, 0, 1.0]])
    return np.linalg.inv(to_centre) @ centred @ to_centre


def _run(config: TrackerConfig):
    from softtrack.tracker import Tracker

    image = tissue_image()
    h, w = image.shape[:2]
    half = SIZE / 2
    ac = CENTRE + np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    tracker = Tracker(config)
    jaccards, failures = [], []
    try:
        for i in range(FRAMES):
            warp = _perspective(i / (FRAMES - 1))
            frame = cv2.warpPerspective(image, warp, (w, h), flags=cv2.INTER_LINEAR)
            result = tracker.init(frame, ac) if i == 0 else tracker.update(frame)
            truth = transform_points(warp, ac)
            jaccards.append(None if result.polygon is None else polygon_jaccard(np.asarray(result.polygon), truth))
            failures.append(tracker.last_failure)
            tracker.last_failure = ""
    finally:
        tracker.close()
    return jaccards, failures, warp, ac


def test_the_scene_has_its_horizon_between_the_origin_and_the_ac():
    warp = _perspective(1.0)
    half = SIZE / 2
    ac = CENTRE + np.array([[-half, -half], [half, -half], [half, half], [-half, half]])
    denom = warp[2, 0] * ac[:, 0] + warp[2, 1] * ac[:, 1] + warp[2, 2]
    assert np.all(denom > 0) and warp[2, 2] < 0  # the origin on the horizon's other side
    nearest = np.abs(denom).min() / np.hypot(warp[2, 0], warp[2, 1])
    assert abs(nearest / SIZE - (HORIZON_SIZES - 0.5)) < 1e-6


def test_a_mild_perspective_with_its_horizon_in_view_is_followed():
    jaccards, failures, _, _ = _run(TrackerConfig())
    assert all(j is not None for j in jaccards), f"lost: {failures}"
    assert min(jaccards) >= 0.85, [round(j, 3) for j in jaccards]


def test_the_origin_side_rule_refused_it():
    jaccards, failures, _, _ = _run(TrackerConfig(track_horizon_distance=0.0))
    assert "implausible warp" in failures
    assert any(j is None for j in jaccards)


def test_a_warp_whose_horizon_is_near_the_ac_is_refused():
    # the same scene with a bound beyond where the horizon ends (3 AC sizes from a vertex)
    jaccards, failures, _, _ = _run(TrackerConfig(track_horizon_distance=3.2))
    assert "implausible warp" in failures
