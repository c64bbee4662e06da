"""The tracker on real tissue under a known motion: every claimed polygon is checked against the truth."""

import time

import numpy as np
import pytest

from softtrack import reinit
from softtrack.config import TrackerConfig
from softtrack.geometry import polygon_area, polygon_centroid, polygon_jaccard, polygon_mask
from softtrack.reinit_worker import catch_up_stride
from softtrack.tracker import INIT, REINIT, TRACKING, FrameError, Tracker


def run(seq, mode, pace=0.0, **overrides):
    tr = Tracker(TrackerConfig.preset(mode, **overrides))
    results = [tr.init(seq.frames[0], seq.polygon)]
    for f in seq.frames[1:]:
        if pace:
            time.sleep(pace)
        results.append(tr.update(f))
    tr.close()
    return tr, results


@pytest.mark.parametrize("mode", ["realtime", "thesis"])
def test_tracks_a_known_homography_with_jaccard_above_0_9(panning_sequence, mode):
    seq = panning_sequence
    tr, results = run(seq, mode)
    assert results[0].phase == INIT
    claimed = [(r, t) for r, t in zip(results, seq.truth) if r.polygon is not None]
    assert len(claimed) >= 0.95 * len(results)
    jac = [polygon_jaccard(r.polygon, t) for r, t in claimed]
    assert min(jac) >= 0.9, f"worst Jaccard {min(jac):.3f}"
    assert all(r.phase in (INIT, TRACKING) for r, _ in claimed)
    assert all(r.trackers > 0 and 0 < r.tracker_reliability <= 1 for r, _ in claimed)


@pytest.mark.parametrize("mode", ["realtime", "thesis"])
def test_blackout_triggers_reinit_and_claims_nothing(blackout_sequence, mode):
    seq = blackout_sequence
    tr, results = run(seq, mode, pace=0.02 if mode == "realtime" else 0.0)
    dark = [r for r, b in zip(results, seq.blackout) if b]
    assert dark and all(r.phase == REINIT and r.polygon is None for r in dark)
    assert all(r.reliability is None and r.tracker_reliability is None for r in dark)
    # found again once the frames show tissue again: by re-initialization or (realtime) the scene's
    # motion, both counted; black frames are not searched (softtrack.visibility)
    assert results[-1].reinit_count >= 1 and results[-1].polygon is not None


@pytest.mark.parametrize("scene_recovery", [False, True])
def test_realtime_refinds_the_region_at_its_shifted_place(blackout_sequence, scene_recovery):
    """By template re-initialization in the worker, or (default) by finding the scene again."""
    seq = blackout_sequence
    tr, results = run(seq, "realtime", pace=0.03, scene_recovery=scene_recovery)
    after = [(i, r) for i, r in enumerate(results) if i >= 30 and r.polygon is not None]
    assert after, "never re-found"
    first = after[0][0]
    # how fast is a benchmark's business (`softtrack bench`); here only that it is re-found while
    # frames keep coming, even on a loaded CI machine (6 frames when idle, 11 seen under load 10)
    assert first <= 55, f"re-found only at frame {first}"
    # the first claimed polygon was brought forward to its own frame, not left at the frame the
    # re-initialization started on (the pan keeps moving the tissue meanwhile)
    jac = [polygon_jaccard(r.polygon, seq.truth[i]) for i, r in after]
    assert min(jac) >= 0.85, f"worst Jaccard after re-initialization {min(jac):.3f}"
    # the jump is real: the old place would score much worse
    assert polygon_jaccard(results[24].polygon, seq.truth[first]) < jac[0] - 0.1
    assert results[-1].reinit_count >= 1
    if scene_recovery:
        assert first == 30, "the scene is found again on the first frame after the black-out"
        assert tr.scene_recoveries >= 1
    else:
        assert tr.scene_recoveries == 0
        assert tr.reinit_history[-1].accepted and tr.reinit_history[-1].reliability >= 0.6


def test_realtime_update_never_waits_for_the_reinit(blackout_sequence):
    """While the worker is busy, update() returns with phase reinit: frames are not held back."""
    seq = blackout_sequence
    # without the scene's motion, which would re-claim the AC on the first frame after the black-out
    tr = Tracker(TrackerConfig.preset("realtime", scene_recovery=False))
    tr.init(seq.frames[0], seq.polygon)
    for f in seq.frames[1:25]:
        tr.update(f)
    r = tr.update(seq.frames[25])  # the first black frame loses the AC; the worker starts at frame 30
    assert r.phase == REINIT
    busy_returns = 0
    for f in seq.frames[26:40]:
        r = tr.update(f)
        busy_returns += tr._worker.reinit_busy() and r.phase == REINIT
    tr.close()
    assert busy_returns >= 1


def test_thesis_mode_reinitializes_synchronously(blackout_sequence):
    seq = blackout_sequence
    tr = Tracker(TrackerConfig.preset("thesis"))
    tr.init(seq.frames[0], seq.polygon)
    for f in seq.frames[1:30]:
        tr.update(f)
    before = len(tr.reinit_history)
    r = tr.update(seq.frames[30])  # first frame after the black-out: one attempt inside update()
    assert len(tr.reinit_history) == before + 1
    found = [tr.update(f) for f in seq.frames[31:]]
    claimed = [(i, x) for i, x in enumerate([r] + found, 30) if x.polygon is not None]
    assert claimed, "thesis mode never re-found the region"
    i, x = claimed[0]
    # the Chan-Vese contour is not the drawn shape, but it sits on the region
    dist = np.linalg.norm(polygon_centroid(x.polygon) - polygon_centroid(seq.truth[i]))
    assert dist < 60, f"re-found {dist:.0f} px away"


def test_force_reinit_is_the_surgeons_switch(panning_sequence):
    seq = panning_sequence
    tr = Tracker(TrackerConfig.preset("realtime"))
    tr.init(seq.frames[0], seq.polygon)
    assert tr.update(seq.frames[1]).phase == TRACKING
    tr.force_reinit()
    assert tr.update(seq.frames[2]).phase == REINIT
    got = None
    for i in range(3, 40):
        time.sleep(0.03)
        r = tr.update(seq.frames[i])
        if r.polygon is not None:
            got = (i, r)
            break
    tr.close()
    assert got is not None
    assert polygon_jaccard(got[1].polygon, seq.truth[got[0]]) >= 0.85


def test_bad_frames_are_refused_with_a_reason(panning_sequence):
    seq = panning_sequence
    tr = Tracker(TrackerConfig.preset("thesis"))
    with pytest.raises(RuntimeError):
        tr.update(seq.frames[0])
    with pytest.raises(FrameError, match="3-channel"):
        tr.init(seq.frames[0][:, :, 0], seq.polygon)
    tr.init(seq.frames[0], seq.polygon)
    with pytest.raises(FrameError, match="size changed"):
        tr.update(seq.frames[1][:-10])
    with pytest.raises(FrameError, match="dtype"):
        tr.update(seq.frames[1].astype(np.float32))
    with pytest.raises(FrameError, match="empty"):
        tr.update(np.zeros((0, 0, 3), np.uint8))
    # the tracker is still usable after refused frames
    assert tr.update(seq.frames[1]).polygon is not None


def test_dbscan_parameters_follow_frame_and_ac_size():
    cfg = TrackerConfig()
    eps, n = reinit.dbscan_parameters((640, 360), cfg.dbscan_reference_area, 13, cfg)
    assert eps == pytest.approx(25.0, rel=0.01) and n == 35
    eps2, n2 = reinit.dbscan_parameters((1280, 720), cfg.dbscan_reference_area * 4, 13, cfg)
    assert eps2 == pytest.approx(100.0, rel=0.01) and n2 == 70
    _, n3 = reinit.dbscan_parameters((640, 360), cfg.dbscan_reference_area, 1, cfg)
    assert n3 == cfg.dbscan_min_samples_floor


def test_dbscan_gives_scikit_learns_labels():
    """softtrack's numpy DBSCAN against scikit-learn's, label for label: clusters of matches with
    noise, duplicates (a frame feature matched by several templates), points exactly eps apart,
    border points between two clusters, and all-noise and single-cluster cases."""
    from sklearn.cluster import DBSCAN

    rng = np.random.default_rng(7)
    cases = []
    for _ in range(40):
        k = rng.integers(1, 5)
        blobs = [rng.normal(rng.uniform(0, 300, 2), rng.uniform(2, 15), (rng.integers(3, 80), 2)) for _ in range(k)]
        pts = np.vstack(blobs + [rng.uniform(0, 300, (rng.integers(0, 60), 2))])
        pts = np.vstack([pts, pts[rng.integers(0, len(pts), 10)]])  # duplicates
        cases.append((np.round(pts), float(rng.uniform(4, 20)), int(rng.integers(2, 15))))
    line = np.array([[0.0, 0.0], [5.0, 0.0], [10.0, 0.0], [15.0, 0.0]])  # neighbours exactly eps apart
    cases.append((line, 5.0, 2))
    bridge = np.vstack([[[0, 0]] * 3, [[6, 0]], [[12, 0]] * 3]).astype(float)  # one border point, two clusters
    cases.append((bridge, 6.0, 3))
    cases.append((np.array([[0.0, 0.0], [100.0, 100.0]]), 5.0, 2))  # noise only
    cases.append((rng.normal(0, 1, (1200, 2)), 0.5, 8))  # dense: many points a cell, most of them core
    n_clusters = []
    for pts, eps, min_samples in cases:
        expected = DBSCAN(eps=eps, min_samples=min_samples).fit_predict(pts)
        np.testing.assert_array_equal(reinit.dbscan(pts, eps, min_samples), expected)
        n_clusters.append(expected.max() + 1)
    assert min(n_clusters) == 0 and max(n_clusters) >= 3  # the cases span none to several
    assert len(reinit.dbscan(np.zeros((0, 2)), 5.0, 3)) == 0


def test_largest_cluster_and_reliability_index():
    rng = np.random.default_rng(1)
    big = rng.normal([100, 100], 5, (60, 2))
    small = rng.normal([300, 50], 5, (40, 2))
    noise = rng.uniform(0, 400, (30, 2))
    pts = np.vstack([big, small, noise])
    sel = reinit.largest_cluster(pts, eps=10, min_samples=10)
    assert sel[:60].mean() > 0.9 and sel[60:100].sum() == 0
    # reliability of a clean disk: Jaccard(opened, eroded) = ((r - e) / r)^2 roughly
    cfg = TrackerConfig()
    yy, xx = np.mgrid[:200, :200]
    disk = (((xx - 100) ** 2 + (yy - 100) ** 2) <= 50 ** 2).astype(np.uint8) * 255
    mask, rel = reinit.refine_and_score(disk, cfg)
    assert rel == pytest.approx(((50 - cfg.erosion_radius) / 50) ** 2, abs=0.02)
    # a ragged mask (thin spokes) scores much lower than the accept threshold
    ragged = np.zeros((200, 200), np.uint8)
    ragged[::6, :] = 255
    ragged[:, ::6] = 255
    assert reinit.refine_and_score(ragged, cfg)[1] < cfg.reliability_accept


def test_hue_channel_keeps_red_tissue_together():
    reds = np.array([[[20, 20, 200], [20, 10, 200], [10, 20, 200]]], np.uint8)  # hue ~ 0 and ~ 1
    hue = reinit.hue_channel(reds)
    assert np.ptp(hue) < 0.1


def test_realtime_scene_motion_recovers_right_after_an_occluder_leaves():
    """An instrument-gray box covers the AC for 10 frames while the camera keeps panning: no AC is
    claimed under it, and the AC is claimed again, in its moved place, within 2 frames after."""
    from softtrack.synthetic import make_sequence, Motion

    seq = make_sequence(60, Motion(pan=(2.5, 1.2)), occluders=[(20, 30, (480, 180, 820, 540))])
    tr, results = run(seq, "realtime", pace=0.02)
    covered = results[21:30]
    assert all(r.polygon is None for r in covered), [r.phase for r in covered]
    back = [i for i in range(30, 60) if results[i].polygon is not None]
    assert back and back[0] <= 32, back[:3]
    assert min(polygon_jaccard(results[i].polygon, seq.truth[i]) for i in back) >= 0.85
    assert tr.scene_recoveries + results[-1].reinit_count >= 1


def test_thesis_preset_has_no_scene_recovery():
    cfg = TrackerConfig.preset("thesis")
    assert not cfg.scene_recovery and not cfg.exits_are_not_losses and cfg.feature_image == "edges"


def test_a_refused_init_leaves_the_tracker_uninitialized(panning_sequence):
    seq = panning_sequence
    tr = Tracker(TrackerConfig.preset("realtime"))
    flat = np.full_like(seq.frames[0], 128)  # no texture: no trackable points inside the polygon
    with pytest.raises(ValueError, match="trackable|no usable tissue texture"):
        tr.init(flat, seq.polygon)
    with pytest.raises(RuntimeError, match="before init"):
        tr.update(seq.frames[1])
    tr.init(seq.frames[0], seq.polygon)
    tr.close()  # closed, then used again: the worker comes back
    assert tr.update(seq.frames[1]).polygon is not None
    tr.close()


def test_warm_up_imports_what_the_worker_needs_and_leaves_no_thread():
    """warm_up (called by the tracker node before its first frame) goes through init, tracking and
    a re-initialization on a synthetic clip, then stops its worker and its frame thread.  In a fresh interpreter, so that
    what it imported is its doing. scikit-learn is not among it: its import holds the interpreter
    lock for 1-2 s, and in the worker's thread it stalled the tracker's first frames (DBSCAN is
    softtrack.reinit.dbscan)."""
    import subprocess
    import sys

    code = ("import sys, threading\n"
            "from softtrack.config import TrackerConfig\n"
            "from softtrack.tracker import warm_up\n"
            "assert 'sklearn.cluster' not in sys.modules\n"
            "s = warm_up(TrackerConfig(mode='realtime', scale=1.0), (320, 240))\n"
            "t = warm_up(TrackerConfig(mode='thesis'), (320, 240))\n"
            "print(0 < s < 10, 0 < t < 10, 'sklearn.cluster' in sys.modules,\n"
            "      [th.name for th in threading.enumerate() if th.name.startswith('softtrack')])\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "True", "False", "[]"], out.stdout


@pytest.mark.parametrize("size", [640, [640], [640, 360, 3], ["a", 360], [0, 360], [-640, 360], None])
def test_warm_up_refuses_a_bad_size_with_a_value_error(size):
    """The node's ~warm_up_size reaches warm_up as given: a bad one is one clear ValueError (the
    node's "bad parameter" line), not an OpenCV error from deep inside."""
    from softtrack.tracker import warm_up

    with pytest.raises(ValueError, match="warm-up size"):
        warm_up(TrackerConfig(mode="thesis"), size)


@pytest.mark.parametrize("scene_recovery", [False, True])
@pytest.mark.parametrize("bound", [2.2, 0.0])
def test_an_ac_found_again_at_another_size_is_refused(blackout_sequence, scene_recovery, bound):
    """The AC re-found after the black-out has the drawn size; tell the tracker it was drawn a
    third as large: with the bound on, neither the worker's re-initialization nor the scene
    recovery may claim it; with it off (0), both do."""
    seq = blackout_sequence
    tr = Tracker(TrackerConfig.preset("realtime", scene_recovery=scene_recovery,
                                      reacquire_max_area_change=bound))
    tr.init(seq.frames[0], seq.polygon)
    claimed_after = []
    for i, f in enumerate(seq.frames[1:], start=1):
        time.sleep(0.03)
        r = tr.update(f)
        if i == 26:
            assert r.phase == REINIT
            drawn = tr._drawn_area() / 3.0
            tr._drawn_area = lambda: drawn
        if i >= 30 and r.polygon is not None:
            claimed_after.append(i)
    tr.close()
    if bound:
        assert not claimed_after, f"claimed at frames {claimed_after[:5]}"
        if not scene_recovery:
            assert any(o.reason.startswith("refused:") for o in tr.reinit_history)
    else:
        assert claimed_after and claimed_after[0] <= 55


def test_reacquired_size_is_checked_against_the_drawn_area(panning_sequence):
    seq = panning_sequence
    tr = Tracker(TrackerConfig.preset("realtime"))
    tr.init(seq.frames[0], seq.polygon)
    poly = np.asarray(seq.polygon, float) * tr.config.scale
    centre = poly.mean(axis=0)

    def scaled(area_factor):
        return centre + (poly - centre) * np.sqrt(area_factor)

    assert tr._size_consistent(scaled(2.0)) and tr._size_consistent(scaled(0.5))
    assert not tr._size_consistent(scaled(2.9)) and not tr._size_consistent(scaled(0.3))
    tr._last_area *= 2.0  # what was tracked last does not move the bound: no step-by-step growth
    assert not tr._size_consistent(scaled(2.9))
    message = tr._size_refusal(scaled(2.9))
    assert message.startswith("refused:") and "2.90x" in message
    tr.close()


def test_reacquire_bound_is_realtime_only_and_checked():
    assert TrackerConfig.preset("thesis").reacquire_max_area_change == 0.0
    assert TrackerConfig().reacquire_max_area_change > 1.0
    with pytest.raises(ValueError, match="reacquire_max_area_change"):
        TrackerConfig(reacquire_max_area_change=0.5)


@pytest.fixture(scope="module")
def three_blackouts():
    """Three black-outs, the view jumping after each: three re-finds in a row."""
    from softtrack.synthetic import make_sequence, Motion

    return make_sequence(135, Motion(pan=(1.5, 0.8), jumps=[(30, 45.0, 25.0), (65, -40.0, 20.0),
                                                            (100, 30.0, -25.0)]),
                         blackouts=[(25, 30), (60, 65), (95, 100)])


@pytest.mark.parametrize("bound", [1, 0])
def test_refinds_stay_within_the_hop_bound(three_blackouts, bound):
    """Each black-out is one re-find. Without a bound (0) the third AC is three re-finds from the
    drawing (scene recovery from scene recovery); with a bound of 1 every claimed AC is at most one
    re-find away (re-found from the drawing's templates), is still re-found after each black-out,
    and no template of a re-found AC enters the buffer."""
    seq = three_blackouts
    tr, results = run(seq, "realtime", pace=0.03, max_refind_hops=bound)
    hops = [r.refind_hops for r in results]
    assert hops[0] == 0 and all(h is None for h, r in zip(hops, results) if r.polygon is None)
    # re-found after each black-out, and right. How soon is the benchmark's business: within 8
    # frames at this pace on an idle machine, 9-21 with two busy loops beside it; here 25
    for start, end in ((30, 60), (65, 95), (100, 135)):
        back = [i for i in range(start, end) if results[i].polygon is not None]
        assert back and back[0] <= start + 25, f"not re-found after frame {start}: {back[:3]}"
        assert min(polygon_jaccard(results[i].polygon, seq.truth[i]) for i in back) >= 0.85
    claimed = [h for h in hops if h is not None]
    if bound:
        assert max(claimed) == 1, sorted(set(claimed))
        assert all(t.hops == 0 for t in tr.buffer.templates())
    else:
        assert max(claimed) >= 3, sorted(set(claimed))


def test_a_reinitialized_ac_is_one_hop_beyond_its_template(blackout_sequence):
    """reinitialize() counts hops from the template whose homography placed the AC."""
    from dataclasses import replace

    from softtrack.features import detect
    from softtrack.preprocess import feature_image, preprocess

    seq = blackout_sequence
    tr = Tracker(TrackerConfig.preset("realtime"))
    tr.init(seq.frames[0], seq.polygon)
    surgeon = replace(tr.buffer.surgeon, hops=4)
    p = preprocess(seq.frames[35], tr.config)
    features = detect(tr._detector, feature_image(p, tr.config), None, tr.config.max_frame_features)
    outcome = reinit.reinitialize(p, features, [surgeon], tr._last_area, tr.config)
    tr.close()
    assert outcome.accepted, outcome.reason
    assert outcome.hops == 5


@pytest.mark.parametrize("share", [1.0, 0.7])
def test_reinitialization_prefers_the_template_fewer_hops_away(blackout_sequence, share):
    """Of two templates that both place the AC, one two re-finds away (its polygon a fifth too
    large, as in the hour-long soak's tenth run) and the surgeon's with 85 % of its features, the
    surgeon's wins when fewer_hops_inlier_share lets its inliers suffice, the other otherwise."""
    from dataclasses import replace

    from softtrack.features import FeatureSet, detect
    from softtrack.preprocess import feature_image, preprocess

    seq = blackout_sequence
    tr = Tracker(TrackerConfig.preset("realtime", fewer_hops_inlier_share=share))
    tr.init(seq.frames[0], seq.polygon)
    surgeon = tr.buffer.surgeon
    f = surgeon.features
    k = int(0.85 * len(f))
    drawn = replace(surgeon, features=FeatureSet(f.points[:k], f.responses[:k], f.descriptors[:k]))
    centre = surgeon.polygon.mean(axis=0)
    grown = replace(surgeon, hops=2, polygon=centre + (surgeon.polygon - centre) * np.sqrt(1.2))
    p = preprocess(seq.frames[35], tr.config)
    features = detect(tr._detector, feature_image(p, tr.config), None, tr.config.max_frame_features)
    outcome = reinit.reinitialize(p, features, [grown, drawn], tr._last_area, tr.config)
    tr.close()
    assert outcome.accepted, outcome.reason
    truth_area = polygon_area(seq.truth[35]) * tr.config.scale ** 2
    if share < 1.0:
        assert outcome.hops == 1
        assert polygon_area(outcome.polygon) / truth_area == pytest.approx(1.0, abs=0.1)
    else:
        assert outcome.hops == 3
        assert polygon_area(outcome.polygon) / truth_area == pytest.approx(1.2, abs=0.1)


def test_hop_bound_is_realtime_only_and_checked():
    assert TrackerConfig.preset("thesis").max_refind_hops == 0
    assert TrackerConfig().max_refind_hops >= 1
    with pytest.raises(ValueError, match="max_refind_hops"):
        TrackerConfig(max_refind_hops=-1)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="fewer_hops_inlier_share"):
            TrackerConfig(fewer_hops_inlier_share=bad)


def test_catch_up_stride_follows_every_frame_until_eight_behind_then_strides():
    assert catch_up_stride(0, 4) == 0
    assert [catch_up_stride(b, 4) for b in (1, 2, 7)] == [1, 1, 1]
    assert [catch_up_stride(b, 4) for b in (8, 15, 16, 24, 200)] == [2, 2, 3, 4, 4]
    assert all(catch_up_stride(b, 1) == 1 for b in range(1, 300))
    assert all(1 <= catch_up_stride(b, 50) <= b for b in range(1, 300))  # never past the newest


def _catch_up_through(seq, max_stride, log):
    """A worker's catch-up of the frame-0 AC's corners through the logged frames ``log``."""
    import cv2
    from softtrack.preprocess import preprocess
    from softtrack.reinit_worker import ReinitWorker as _Worker
    from softtrack.track import Track as _Track

    cfg = TrackerConfig.preset("realtime", catchup_max_stride=max_stride)
    grays = {k: preprocess(seq.frames[k], cfg).gray for k in [0, *log]}
    polygon = (seq.polygon * cfg.scale).astype(np.float32)
    pts = cv2.goodFeaturesToTrack(grays[0], 150, 0.01, 8, mask=polygon_mask(polygon, grays[0].shape))
    pts = pts.reshape(-1, 2).astype(np.float32)
    track = _Track(ref_points=pts.copy(), ref_polygon=polygon.copy(), points=pts.copy(), n_started=len(pts),
                   ref_anchor=pts.mean(axis=0), polygon=polygon.copy(), reliability=1.0, hops=1)
    worker = _Worker(cfg)
    try:
        for k in log:
            worker.log_frame(k, grays[k])
        lk = dict(winSize=(cfg.lk_window, cfg.lk_window), maxLevel=cfg.lk_levels - 1,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.lk_max_iterations, 0.01))
        track, frame_at, _, steps, why = worker._catch_up(track, 0, grays[0], worker._generation, lk)
    finally:
        worker.stop()
    return cfg, track, frame_at, steps, why


@pytest.mark.parametrize("max_stride", [1, 4])
def test_catch_up_reaches_the_newest_frame_in_fewer_steps_when_far_behind(panning_sequence, max_stride):
    """59 frames behind (a worker starved under overload): every frame with a stride of 1, about a
    quarter of the steps with 4, and the AC where the truth is either way."""
    import cv2
    from softtrack.geometry import transform_points

    seq = panning_sequence
    cfg, track, frame_at, steps, why = _catch_up_through(seq, max_stride, range(1, 60))
    assert why == "" and track is not None and frame_at == 59
    if max_stride == 1:
        assert steps == 59
    else:
        assert steps <= 59 / 2.5, steps
    h, _ = cv2.findHomography(track.ref_points, track.points, cv2.RANSAC, cfg.ransac_threshold)
    got = transform_points(h, track.ref_polygon)
    assert polygon_jaccard(got, seq.truth[59] * cfg.scale) > 0.95


def test_catch_up_refuses_to_jump_frames_the_log_no_longer_holds(panning_sequence):
    _, track, frame_at, steps, why = _catch_up_through(panning_sequence, 4, range(10, 20))
    assert track is None and steps == 0 and frame_at == 0
    assert "fell behind" in why


def test_catch_up_stride_is_checked():
    with pytest.raises(ValueError, match="catchup_max_stride"):
        TrackerConfig(catchup_max_stride=0)


def test_reinit_running_says_when_the_worker_re_initializes(panning_sequence):
    seq = panning_sequence
    tr = Tracker(TrackerConfig.preset("realtime"))
    try:
        tr.init(seq.frames[0], seq.polygon)
        tr.update(seq.frames[1])
        assert not tr.reinit_running
        tr.force_reinit()
        tr.update(seq.frames[2])
        assert tr.reinit_running  # handed to the worker by this very update
        deadline = time.monotonic() + 20.0
        while tr.reinit_running and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not tr.reinit_running
    finally:
        tr.close()
    thesis = Tracker(TrackerConfig.preset("thesis"))
    thesis.init(seq.frames[0], seq.polygon)
    thesis.force_reinit()
    thesis.update(seq.frames[1])
    assert not thesis.reinit_running


def test_cut_ends_the_scene_follower_and_claims_nothing_across_it(blackout_sequence):
    """A time jump back (a looping bag) is a cut: the scene follower that is waiting to re-claim the
    AC after a black-out must not re-claim it in the first frames of the new timeline, which it
    would take for the scene come back (test_realtime_refinds_the_region_at_its_shifted_place);
    the AC is found again by re-initialization on frames after the cut, where it really is."""
    seq = blackout_sequence
    tr = Tracker(TrackerConfig.preset("realtime", scene_recovery=True))
    tr.init(seq.frames[0], seq.polygon)
    for f in seq.frames[1:28]:  # 25-27 black: the AC is lost, the scene follower waits
        tr.update(f)
    assert tr._scene is not None, "precondition: the scene follower is waiting"
    recoveries = tr.scene_recoveries
    tr.cut()
    # the bag from near its start again (the tissue ~40 px from frame 24's place), black-out and
    # all (which loses the AC again: the scene follower may re-claim it then, not before)
    timeline = list(range(2, 70))
    first = tr.update(seq.frames[timeline[0]])
    assert first.polygon is None and first.phase == REINIT
    claimed = []
    for i in timeline[1:]:
        time.sleep(0.03)
        r = tr.update(seq.frames[i])
        if r.polygon is not None:
            if not claimed:
                assert tr.scene_recoveries == recoveries, "the scene follower re-claimed the AC across the cut"
            claimed.append((i, r))
    tr.close()
    assert claimed, "never re-found after the cut"
    worst = min(polygon_jaccard(r.polygon, seq.truth[i]) for i, r in claimed)
    assert worst >= 0.85, f"worst Jaccard after the cut {worst:.3f}"


def test_cut_drops_a_running_reinitialization(blackout_sequence):
    """A re-initialization started before the cut would catch its AC up through the frames after
    it (tracking across the cut): it is dropped, and the first AC claimed after the cut comes from
    a re-initialization on a frame after it."""
    seq = blackout_sequence
    tr = Tracker(TrackerConfig.preset("realtime", scene_recovery=False))
    tr.init(seq.frames[0], seq.polygon)
    for f in seq.frames[1:25]:
        tr.update(f)
    tr.force_reinit()
    r = tr.update(seq.frames[30])  # the worker starts looking for the AC in this frame
    assert r.phase == REINIT and tr.reinit_running
    cut_at = r.frame
    tr.cut()
    assert not tr.reinit_running
    claimed = []
    for i in range(0, 40):  # the new timeline
        time.sleep(0.03)
        r = tr.update(seq.frames[i])
        if r.polygon is not None:
            claimed.append((i, r))
    tr.close()
    assert claimed, "never re-found after the cut"
    accepted = [o for o in tr.reinit_history if o.accepted]
    assert accepted and min(o.frame for o in accepted) > cut_at, \
        [(o.frame, o.accepted) for o in tr.reinit_history]
    worst = min(polygon_jaccard(r.polygon, seq.truth[i]) for i, r in claimed)
    assert worst >= 0.85, f"worst Jaccard after the cut {worst:.3f}"


def test_cut_before_init_does_nothing_and_thesis_reinitializes_after_it(panning_sequence):
    seq = panning_sequence
    tr = Tracker(TrackerConfig.preset("thesis"))
    tr.cut()  # nothing to cut yet
    tr.init(seq.frames[0], seq.polygon)
    assert tr.update(seq.frames[1]).phase == TRACKING
    tr.cut()
    before = len(tr.reinit_history)
    r = tr.update(seq.frames[2])  # thesis: re-initialized on this very frame, not tracked into it
    assert len(tr.reinit_history) == before + 1 and r.phase in (REINIT, TRACKING)


@pytest.mark.parametrize("mode", ["realtime", "thesis"])
def test_the_phases_of_a_run_follow_the_transition_table(blackout_sequence, mode):
    """Every change of phase a run reports is one that TRANSITIONS has (tracking -> re-finding at the
    black-out, back to tracking once re-found); a change the table does not have is refused."""
    from softtrack.tracker import TRANSITIONS

    allowed = {(before, after) for (before, _event), after in TRANSITIONS.items()}
    tr, results = run(blackout_sequence, mode, pace=0.02 if mode == "realtime" else 0.0)
    changes = {(a.phase, b.phase) for a, b in zip(results, results[1:]) if a.phase != b.phase}
    assert changes <= allowed, changes - allowed
    assert (TRACKING, REINIT) in changes and (REINIT, TRACKING) in changes, changes
    fresh = Tracker(TrackerConfig.preset(mode))
    fresh.init(blackout_sequence.frames[0], blackout_sequence.polygon)
    with pytest.raises(RuntimeError, match="no transition"):
        fresh._transition("found")  # nothing was being re-found
    fresh.close()


def test_a_tracking_failure_says_why(panning_sequence):
    """last_failure names the step's reason (softtrack.track.advance) when the AC is lost: here a
    frame of noise comes (the visibility check off, so it is tracked into), where no tracker's
    point is found again."""
    seq = panning_sequence
    tr = Tracker(TrackerConfig.preset("realtime", visibility_check=False))
    tr.init(seq.frames[0], seq.polygon)
    assert tr.update(seq.frames[1]).phase == TRACKING and tr.last_failure == ""
    noise = np.random.default_rng(0).integers(0, 256, seq.frames[2].shape, dtype=np.uint8)
    r = tr.update(noise)
    tr.close()
    assert r.phase == REINIT and r.polygon is None
    assert tr.last_failure in ("too few trackers", "no motion fits the trackers", "implausible warp",
                               "the AC folds", "trackers piled on one side"), tr.last_failure


def test_instrument_masks_are_made_once_a_frame_after_a_refind_is_adopted(panning_sequence, monkeypatch):
    """A re-find's AC is adopted with a Processed frame of its own as the previous frame
    (Tracker._refinding_realtime); the tracking steps after it still make each frame's instrument
    masks once. With a cache of two frames, that one miss made every later step make its
    previous frame's masks again (twice the cost, 1.3 ms a frame at 640x360)."""
    import softtrack.tracker as tracker_module
    from softtrack.preprocess import Processed

    made = []
    real = tracker_module.instrument_masks
    monkeypatch.setattr(tracker_module, "instrument_masks", lambda *a, **k: made.append(1) or real(*a, **k))
    seq = panning_sequence
    tr = Tracker(TrackerConfig.preset("realtime"))
    tr.init(seq.frames[0], seq.polygon)
    for f in seq.frames[1:5]:
        assert tr.update(f).phase == TRACKING
    tr._prev = Processed(color=tr._prev.color, gray=tr._prev.gray)  # as an adoption leaves it
    made.clear()
    steps = seq.frames[5:25]
    results = [tr.update(f) for f in steps]
    tr.close()
    assert all(r.phase == TRACKING for r in results)
    assert len(made) <= len(steps) + 1, f"{len(made)} instrument masks made in {len(steps)} frames"
