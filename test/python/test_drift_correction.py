"""Drift correction (softtrack.track.correct_drift, ``drift_max_shift``): each live tracker looked
for by its look in the track's reference frame, the current frame warped into it by the last
motion. On real tissue (real1: SurgT porcine tissue under a known non-rigid warp, the real irrigator
composited over the AC), scored against the scene's forward map, which gives every tissue point's
true place."""

import numpy as np
import pytest

from softtrack import geometry, motion_model
from softtrack.config import TrackerConfig
from softtrack.geometry import polygon_jaccard
from softtrack.preprocess import preprocess
from softtrack.sim import realwarp
from softtrack.track import correct_drift, corner_points, start_track
from softtrack.instruments import on_mask
from softtrack.tracker import Tracker

CFG = TrackerConfig.preset("realtime")
S = CFG.scale


#: real1's frames up to 125: the irrigator is over the AC in frames 40-108 (no instrument in the
#: frame before 35)
REAL1_FRAMES = 126


@pytest.fixture(scope="module")
def real1():
    """(scene, frames, truths): real1's first REAL1_FRAMES frames as `softtrack simulate` renders
    them (0.27 s a frame: rendered once for every test here)."""
    scene = realwarp.make_scene("real1")
    rng = np.random.default_rng(scene.definition.base_seed * 7919 + scene.seed)  # as `softtrack simulate`
    rendered = [scene.render(i, rng) for i in range(REAL1_FRAMES)]
    return scene, [f for f, _ in rendered], [t for _, t in rendered]


def drifted_track(scene, frames, k, error_px, rng):
    """A track from frame 0 to frame ``k`` of real1 (no instrument): trackers on the drawn AC's
    corners, its motion the one of the frame before (fitted to the trackers' true places there,
    as the step before would have), and its trackers off their tissue by ``error_px`` (per
    tracker, in a random direction), as drift leaves them."""
    ref = preprocess(frames[0], CFG)
    here = preprocess(frames[k], CFG)
    drawn = np.asarray(scene.drawn, np.float64) * S
    corners = corner_points(ref.gray, geometry.polygon_mask(drawn, ref.gray.shape), 150)
    tr = start_track(corners, drawn, 1.0, 150, gray=ref.gray, window=CFG.lk_window)
    tr.motion = motion_model.fit(tr.ref_points, scene.forward(tr.ref_points / S, k - 1) * S, CFG)
    true = (scene.forward(tr.ref_points / S, k) * S).astype(np.float32)
    angle = rng.uniform(0, 2 * np.pi, len(true))
    off = np.stack([np.cos(angle), np.sin(angle)], axis=1) * np.asarray(error_px, np.float64).reshape(-1, 1)
    tr.points = (true + off).astype(np.float32)
    return tr, here.gray, true


def test_drifted_trackers_go_back_to_their_tissue(real1):
    scene, frames, _ = real1
    rng = np.random.default_rng(0)
    tr, gray, true = drifted_track(scene, frames, 30, rng.uniform(0.5, 6.0, 150), rng)
    before = np.linalg.norm(tr.points - true, axis=1)
    moved = correct_drift(tr, gray, CFG)
    after = np.linalg.norm(tr.points - true, axis=1)
    assert np.median(before) > 2.5
    assert moved >= 0.8 * len(true), f"{moved} of {len(true)} trackers moved"
    assert np.median(after) < 0.3, f"median error {np.median(after):.2f} px after, {np.median(before):.2f} before"
    assert np.percentile(after, 90) < 1.0, f"90th percentile {np.percentile(after, 90):.2f} px"


def test_no_tracker_moves_further_than_the_bound_and_nothing_without_a_motion(real1):
    scene, frames, _ = real1
    rng = np.random.default_rng(1)
    tr, gray, true = drifted_track(scene, frames, 30, np.full(150, 4.0), rng)
    start = tr.points.copy()
    correct_drift(tr, gray, CFG.replace(drift_max_shift=2.0))
    assert np.linalg.norm(tr.points - start, axis=1).max() <= 2.0 + 1e-3  # 4 px off: none may go back
    tr.points, tr.motion = start.copy(), None
    assert correct_drift(tr, gray, CFG) == 0 and np.array_equal(tr.points, start)
    assert TrackerConfig.preset("thesis").drift_max_shift == 0.0


def test_no_tracker_is_moved_onto_an_instrument(real1):
    # the step sets aside the trackers an instrument covers before the correction: a tracker
    # moved onto it afterwards would stay live there
    scene, frames, _ = real1
    rng = np.random.default_rng(2)
    tr, gray, true = drifted_track(scene, frames, 30, rng.uniform(0.5, 6.0, 150), rng)
    covering = np.zeros(gray.shape, np.uint8)
    covering[:, : gray.shape[1] // 2] = 255  # an instrument over the left half of the frame
    start = tr.points.copy()
    moved = correct_drift(tr, gray, CFG, covering)
    assert moved > 0
    changed = np.linalg.norm(tr.points - start, axis=1) > 0
    assert changed.any() and not on_mask(covering, tr.points[changed]).any()


def follow_real1(real1, **overrides):
    """The realtime tracker on real1's frames; per frame from 112 on (the irrigator has left),
    the live trackers' median distance from their tissue (processing px) and the AC's Jaccard."""
    scene, frames, truths = real1
    cfg = TrackerConfig.preset("realtime", **overrides)
    tracker, out = Tracker(cfg), []
    try:
        for k, (image, truth) in enumerate(zip(frames, truths)):
            r = tracker.init(image, scene.drawn) if k == 0 else tracker.update(image)
            if k >= 112:
                assert r.polygon is not None, f"the AC was lost at frame {k}"
                track = tracker._track
                err = np.linalg.norm(track.points - scene.forward(track.ref_points / cfg.scale, k) * cfg.scale, axis=1)
                out.append((float(np.median(err)), polygon_jaccard(np.asarray(r.polygon), truth.polygon)))
    finally:
        tracker.close()
    return np.array(out), tracker


def test_trackers_back_from_under_the_instrument_follow_their_own_tissue(real1):
    """Trackers the irrigator covered come back where the motion puts them: on real1 3 px from
    their tissue (median) for the rest of the track without the correction (tools/tracker_errors.py),
    and the motion they vote on is that far off. The drawing's own track is then not re-anchored:
    its outline is the drawn one and its trackers are on the tissue they started on."""
    on, tracker = follow_real1(real1)
    off, _ = follow_real1(real1, drift_max_shift=0.0)
    assert np.median(off[:, 0]) > 2.0, f"without the correction trackers are {np.median(off[:, 0]):.2f} px off"
    assert np.median(on[:, 0]) < 1.0, f"with it {np.median(on[:, 0]):.2f} px off"
    assert tracker.reanchors == 0 and tracker.last_reanchor is None, tracker.last_reanchor
    # measured (25 Dec, every 3rd frame corrected): J 0.875-0.902 in frames 112-114 while the
    # returning trackers are corrected, then 0.945-0.968; without, re-anchored on frame 113 to
    # 0.95 and drifting back to 0.887-0.933 in frames 118-125
    later = slice(3, None)  # frames 115-125
    assert on[:, 1].min() >= 0.85 and on[later, 1].min() >= 0.93, f"the AC at J {np.round(on[:, 1], 3)}"
    assert on[later, 1].mean() >= off[later, 1].mean() + 0.015, \
        f"mean J {on[later, 1].mean():.3f} with the correction, {off[later, 1].mean():.3f} without"


@pytest.mark.parametrize("bad", [{"drift_max_shift": -1.0}, {"drift_fb_threshold": 0.0}, {"drift_every": 0}])
def test_bad_drift_parameters_are_refused(bad):
    with pytest.raises(ValueError, match="drift_max_shift >= 0, drift_fb_threshold > 0 and drift_every >= 1"):
        TrackerConfig(**bad)
