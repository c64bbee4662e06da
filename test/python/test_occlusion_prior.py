"""The parts of the AC that no tracker follows. The occlusion prior (softtrack.track.hidden_anchors):
where an instrument hides the AC and no tracker is left, the AC keeps the shape it had instead of
the one the trackers at the instrument's edge extrapolate; on real tissue (real3, the irrigator
over the AC) and in geometry. And softtrack.track.fill_empty: tissue of a young track that no
tracker follows gets trackers, on a real frame."""

import dataclasses

import numpy as np
import pytest

from softtrack import motion_model, track
from softtrack.config import THESIS_OVERRIDES, TrackerConfig
from softtrack.geometry import polygon_area, polygon_jaccard
from softtrack.preprocess import preprocess
from softtrack.sim import realwarp
from softtrack.synthetic import tissue_image
from softtrack.tracker import Tracker

SQUARE = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 200.0], [100.0, 200.0]])


def _left_half_track():
    """A track of the square AC whose trackers are all on its left half (x 105-145), and their
    positions one frame later: still where x <= 125, squashed towards the left beyond (the tissue
    at the edge of an instrument that covers the right half), plus a pan of (3, 2) px."""
    gx, gy = np.meshgrid(np.arange(105.0, 146.0, 5.0), np.arange(105.0, 196.0, 6.0))
    ref = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)
    tr = track.start_track(ref, SQUARE, 1.0, max_trackers=1000)
    track.place_anchors(tr, TrackerConfig().occlusion_prior_grid)
    moved = ref.copy()
    beyond = moved[:, 0] > 125
    moved[beyond, 0] -= 0.5 * (moved[beyond, 0] - 125)
    tr.points = moved + np.float32([3.0, 2.0])
    covering = np.zeros((300, 300), np.uint8)
    covering[:, 150:] = 255  # the instrument over the right half
    return tr, ref, covering


def test_anchors_are_a_grid_inside_the_ac():
    nodes = track.anchor_grid(np.array([[0.0, 0.0], [60.0, 0.0], [0.0, 60.0]]), 6)
    # a 6 x 6 grid of 10 px cells over the triangle's box: the cell centres on or below its diagonal
    assert len(nodes) == 21
    assert np.all(nodes[:, 0] + nodes[:, 1] <= 60.0)


def test_the_hidden_part_keeps_its_shape_where_a_fit_to_the_edge_would_squash_it():
    config = TrackerConfig()
    tr, before, covering = _left_half_track()
    anchors = track.hidden_anchors(tr, before, tr.points, covering, config)
    assert len(anchors[0]) > 0 and np.all(anchors[0][:, 0] > 150), "only the covered half is anchored"
    # the anchors move with the live trackers' similarity (the pan, a little of the squash in it)
    assert np.abs(anchors[1] - anchors[0] - [3.0, 2.0]).max() < 4.0
    _, with_prior = track.fit_and_move(tr, config, anchors)
    _, without = track.fit_and_move(tr, config)
    right_edge = lambda polygon: abs(polygon[:, 0].max() - 203.0)  # noqa: E731  (from x 200, panned by 3)
    assert right_edge(with_prior) < 4.0, f"the hidden edge moved {right_edge(with_prior):.1f} px"
    assert right_edge(without) > 20.0, "the scene does not tell the prior from an extrapolation"
    assert polygon_area(with_prior) > 0.95 * polygon_area(SQUARE) > polygon_area(without)


def test_nothing_is_anchored_where_the_tissue_is_seen():
    config = TrackerConfig()
    tr, before, covering = _left_half_track()
    assert len(track.hidden_anchors(tr, before, tr.points, None, config)[0]) == 0  # masking off
    assert len(track.hidden_anchors(tr, before, tr.points, np.zeros_like(covering), config)[0]) == 0
    # an instrument over the trackers' half: every anchor there has a tracker near it
    left = np.zeros_like(covering)
    left[:, :150] = 255
    assert len(track.hidden_anchors(tr, before, tr.points, left, config)[0]) == 0
    off = TrackerConfig(occlusion_prior_radius=0.0)
    assert len(track.hidden_anchors(tr, before, tr.points, covering, off)[0]) == 0


def test_the_prior_is_realtime_only_and_checked():
    assert TrackerConfig().occlusion_prior_radius > 0
    assert THESIS_OVERRIDES["occlusion_prior_radius"] == 0.0
    for bad in ({"occlusion_prior_radius": -0.1}, {"occlusion_prior_grid": 1}):
        with pytest.raises(ValueError, match="occlusion_prior"):
            TrackerConfig(**bad)


@pytest.fixture(scope="module")
def irrigator_over_real3():
    """Frames 41-80 of the real-texture scene real3 (da Vinci bowel and fat, deforming) while the
    irrigator covers 20-38 % of the AC, and their truth."""
    scene = realwarp.make_scene("real3")
    rng = np.random.default_rng(0)
    return [scene.render(i, rng) for i in range(41, 81)]


def _claimed_jaccards(frames, config):
    tracker = Tracker(config)
    try:
        out = []
        for k, (image, truth) in enumerate(frames):
            result = tracker.init(image, truth.polygon) if k == 0 else tracker.update(image)
            if result.polygon is not None:
                out.append(polygon_jaccard(np.asarray(result.polygon), truth.polygon))
        return out
    finally:
        tracker.close()


def test_an_ac_under_the_irrigator_is_not_squashed_while_claimed(irrigator_over_real3):
    assert max(t.instrument_fraction for _, t in irrigator_over_real3) > 0.2
    # the AC's own trackers alone: the trackers around it (surround_width) hold it here without
    # the prior too, and so does, in part, drift correction (25 Dec: 5 frames below J 0.7 without
    # the prior), so that the prior is tested alone; and so do the instrument margins capped by the
    # AC's size (instrument_ac_margin, 25 Dec, fifth session: more of the AC keeps trackers); the
    # defaults are checked below
    own = dict(surround_width=0.0, min_visible_fraction=0.35, drift_max_shift=0.0, instrument_ac_margin=0.0)
    with_prior = _claimed_jaccards(irrigator_over_real3, TrackerConfig(**own))
    without = _claimed_jaccards(irrigator_over_real3, TrackerConfig(occlusion_prior_radius=0.0, **own))
    defaults = _claimed_jaccards(irrigator_over_real3, TrackerConfig())
    # measured here (with fill_empty on, 22 Dec): every frame claimed, mean J 0.800, lowest 0.715;
    # without the prior mean J 0.770 and 10 frames claimed below J 0.7 (lowest 0.662) as the AC
    # shrank under the irrigator (before fill_empty: 0.794 / 0.703 against 0.745 and 14 frames)
    assert len(with_prior) >= 0.9 * len(irrigator_over_real3)
    wrong = lambda jaccards: sum(j < 0.7 for j in jaccards)  # noqa: E731
    assert wrong(without) >= 8, "without the prior the AC held too: the scene tests nothing"
    assert wrong(with_prior) <= 2 and min(with_prior) >= 0.68, \
        f"{wrong(with_prior)} frames claimed below J 0.7, the lowest at {min(with_prior):.2f}"
    assert np.mean(with_prior) >= np.mean(without) + 0.03
    # the defaults, measured 24 Dec: every frame claimed, mean J 0.801, lowest 0.68 (6 frames at
    # 0.68-0.70 around frame 55, where the AC's own trackers alone dip to 0.72); with drift
    # correction (25 Dec) every frame claimed, mean J 0.830, lowest 0.698
    assert len(defaults) >= 0.9 * len(irrigator_over_real3)
    assert min(defaults) >= 0.65 and np.mean(defaults) >= np.mean(with_prior) - 0.02, \
        f"defaults: lowest J {min(defaults):.3f}, mean J {np.mean(defaults):.3f}"


def _young_track_on_real_tissue():
    """A real in-vivo frame at processing scale, a square AC over its tissue whose trackers are the
    corners of its left half only (the right half as an instrument that has just left leaves it),
    one frame into the track, the motion the identity."""
    config = TrackerConfig()
    p = preprocess(tissue_image(), config)
    square = np.array([[200.0, 150.0], [360.0, 150.0], [360.0, 310.0], [200.0, 310.0]])
    left = np.zeros(p.gray.shape, np.uint8)
    left[150:310, 200:280] = 255
    corners = track.corner_points(p.gray, left, 40)
    tr = track.start_track(corners, square, 1.0, config.max_trackers)
    track.place_anchors(tr, config.occlusion_prior_grid)
    tr.frames = 1
    identity = motion_model.Motion(np.eye(3), np.ones(len(corners), bool))
    return config, p, tr, identity, len(corners)


def test_tissue_no_tracker_follows_gets_trackers_early_in_a_track():
    config, p, tr, identity, n = _young_track_on_real_tissue()
    assert n >= 20
    no_instrument = np.zeros(p.gray.shape, np.uint8)
    track.fill_empty(tr, p, identity, config, no_instrument, no_instrument)
    new = tr.points[n:]
    assert len(new) >= 10, f"{len(new)} trackers added"
    assert np.all(new[:, 0] > 270), "added where trackers already were"
    assert np.allclose(tr.ref_points[n:], new) and tr.n_started == n + len(new)


def test_no_tracker_is_added_under_an_instrument_or_late_in_a_track():
    config, p, tr, identity, n = _young_track_on_real_tissue()
    covering = np.zeros(p.gray.shape, np.uint8)
    covering[:, 280:] = 255  # the instrument still over the right half
    track.fill_empty(tr, p, identity, config, covering, covering)
    assert np.all(tr.points[n:, 0] < 280), "a tracker started on the instrument"
    assert len(tr.points) < n + 10, "the hidden half was filled"
    tr = dataclasses.replace(tr, points=tr.points[:n], ref_points=tr.ref_points[:n])
    nothing = np.zeros_like(covering)
    tr.frames = config.fill_empty_frames + 1  # the track's motion has had time to drift
    track.fill_empty(tr, p, identity, config, nothing, nothing)
    assert len(tr.points) == n
    tr.frames = 1
    track.fill_empty(tr, p, identity, TrackerConfig(fill_empty_radius=0.0), nothing, nothing)
    assert len(tr.points) == n


def test_filling_is_realtime_only_and_checked():
    assert TrackerConfig().fill_empty_radius > 0 and TrackerConfig().fill_empty_frames > 0
    assert THESIS_OVERRIDES["fill_empty_radius"] == 0.0
    for bad in ({"fill_empty_radius": -1.0}, {"fill_empty_frames": -1}):
        with pytest.raises(ValueError, match="fill_empty"):
            TrackerConfig(**bad)


def test_a_tracker_back_from_under_an_instrument_is_found_by_its_look_in_the_reference_frame():
    """softtrack.track.reacquire (uncover_fb_threshold > 0): on a real frame moved by a known
    rotation and pan, trackers guessed 4 px off their tissue are found again within 0.3 px; a
    guess whose backward pass does not come back (a blank reference) is kept as it was."""
    import cv2

    cfg = TrackerConfig(uncover_fb_threshold=1.0)
    ref_gray = preprocess(tissue_image(), cfg).gray
    h, w = ref_gray.shape
    warp = cv2.getRotationMatrix2D((w / 2, h / 2), 2.0, 1.0)
    warp[:, 2] += (5.3, -3.1)
    gray = cv2.warpAffine(ref_gray, warp, (w, h), flags=cv2.INTER_LINEAR)
    ref = cv2.goodFeaturesToTrack(ref_gray[60:-60, 60:-60], 60, 0.01, 8).reshape(-1, 2) + 60
    true = ref @ warp[:, :2].T + warp[:, 2]
    guess = (true + (3.0, -2.6)).astype(np.float32)
    lk = track.reacquire_params(cfg)
    found = track.reacquire(ref_gray, gray, ref, guess, lk, cfg.uncover_fb_threshold)
    err = np.linalg.norm(found - true, axis=1)
    assert np.mean(err < 0.3) >= 0.9 and np.linalg.norm(guess - true, axis=1).min() > 3.9, np.sort(err)
    blank = np.full_like(ref_gray, 128)
    assert np.array_equal(track.reacquire(blank, gray, ref, guess, lk, 1.0), guess)
    assert TrackerConfig().uncover_fb_threshold == 0.0  # measured, not adopted (config.py)
