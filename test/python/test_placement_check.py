"""Every re-found AC is checked by its appearance before it is claimed (issue #17: wrong ACs marked
valid after re-finds), and tracking can check it too (``track_min_blocks``, off by default).

:func:`softtrack.reinit.place_checked` takes a first guess of where a template's (or the last
good frame's) AC is now, a homography: the tight re-find's, or the scene's motion. It claims the
AC there when its blocks look as in the patch, else where aligning the patch with the frame puts
it (a deformable fit), else nowhere. The frames are the real da Vinci frame of
test_reinit_deformed under its known non-rigid warp.
"""

import cv2
import numpy as np
import pytest

from softtrack import appearance, geometry
from softtrack.config import TrackerConfig
from softtrack.evaluation.metrics import jaccard
from softtrack.features import detect, make_detector
from softtrack.model_buffer import make_template
from softtrack.motion_model import Motion
from softtrack.preprocess import feature_image, preprocess
from softtrack.reinit import claim_share, place_checked
from softtrack.track import looks_as_found, start_track
from test_reinit_deformed import POLYGON, best_homography, other_tissue_frames, render, source_frame, true_polygon

CFG = TrackerConfig()


@pytest.fixture(scope="module")
def template():
    p0 = preprocess(render(source_frame(), 0.0, np.random.default_rng(1)), CFG)
    poly = POLYGON * CFG.scale
    features = detect(make_detector(CFG), feature_image(p0, CFG), geometry.polygon_mask(poly, p0.gray.shape))
    return p0, make_template(features, poly, 0, "surgeon", CFG, gray=p0.gray)


def scaled(h, s):
    """A homography of input pixels as one of processed pixels (scale ``s``)."""
    k = np.diag([s, s, 1.0])
    return k @ h @ np.linalg.inv(k)


def test_a_deformed_ac_is_placed_by_aligning_where_its_homography_fails_the_check(template):
    """The best homography of the deformed truth is a rigid guess: its AC fails the block check,
    and the aligned one is claimed, past what any homography reaches."""
    _, t = template
    frame = preprocess(render(source_frame(), 1.0, np.random.default_rng(2)), CFG)
    h, _ = cv2.findHomography(true_polygon(0.0), true_polygon(1.0), 0)
    found, why = place_checked(t.patch, t.polygon, scaled(h, CFG.scale), frame, CFG)
    assert found is not None, why
    assert found.aligned > 0, "claimed where the homography put it"
    assert found.score >= claim_share(CFG)
    size = (640, 512)
    j = jaccard(found.polygon / CFG.scale, true_polygon(1.0), size)
    bound = jaccard(*best_homography(1.0), size)
    assert j >= 0.9 and j > bound, f"aligned AC at Jaccard {j:.3f}, the best homography {bound:.3f}"


def test_an_ac_that_looks_as_before_keeps_its_homographys_place(template):
    p0, t = template
    found, why = place_checked(t.patch, t.polygon, np.eye(3), p0, CFG)
    assert found is not None, why
    assert found.aligned == 0 and np.allclose(found.polygon, t.polygon)


def test_an_ac_placed_where_it_is_not_is_refused(template):
    p0, t = template
    centre, size = t.polygon.mean(axis=0), np.sqrt(geometry.polygon_area(t.polygon))
    targets = [preprocess(f, CFG) for f in other_tissue_frames(source_frame())]
    refused = 0
    for k, target in enumerate(targets):
        w, hgt = target.size
        h = np.eye(3)
        h[:2, 2] = np.array([w / 2.0, hgt / 2.0]) - centre + (k - 2) * 0.2 * size
        found, why = place_checked(t.patch, t.polygon, h, target, CFG)
        refused += found is None
        assert found is None, f"other tissue {k}: claimed with {found.score:.2f} of the blocks"
    assert refused == len(targets)


def test_the_pixels_of_an_instrument_over_the_ac_are_left_out_of_the_check(template):
    """A flat grey box over ~40 % of the AC: compared, it fails the check; left out (the frame's
    instrument mask), the tissue beside it decides."""
    p0, t = template
    frame = render(source_frame(), 0.0, np.random.default_rng(3))
    box = (330, 150, 460, 380)  # input px
    frame[box[1]:box[3], box[0]:box[2]] = (150, 150, 155)
    ac = geometry.polygon_mask(POLYGON, frame.shape[:2]) > 0
    share = ac[box[1]:box[3], box[0]:box[2]].sum() / ac.sum()
    assert 0.3 < share < 0.5
    p = preprocess(frame, CFG)
    mask = np.zeros(p.gray.shape, np.uint8)
    b = (np.array(box) * CFG.scale).astype(int)
    mask[b[1] - 3:b[3] + 3, b[0] - 3:b[2] + 3] = 255
    ref = t.patch.to_patch(t.polygon)
    args = (t.patch, ref, Motion(np.eye(3), None), p.gray, CFG.refind_block, CFG.refind_block_ncc)
    compared, left_out = appearance.agreement(*args), appearance.agreement(*args, exclude=mask)
    assert compared.score < claim_share(CFG) <= left_out.score
    assert left_out.tiles < compared.tiles
    found, why = place_checked(t.patch, t.polygon, np.eye(3), p, CFG, mask)
    assert found is not None and found.aligned == 0, why


def test_tracking_can_check_that_the_ac_looks_as_where_its_track_started(template):
    """``track_min_blocks``: a motion that puts the AC where it is not fails after
    ``track_check_patience`` checks in a row; the right one passes."""
    p0, t = template
    cfg = CFG.replace(track_min_blocks=0.7, track_check_patience=2)
    track = start_track(t.features.points, t.polygon, 1.0, cfg.max_trackers, gray=p0.gray, window=cfg.lk_window)
    assert looks_as_found(track, Motion(np.eye(3), None), p0, None, cfg)
    assert track.appearance.score >= 0.9
    size = np.sqrt(geometry.polygon_area(t.polygon))
    off = np.eye(3)
    off[0, 2] = 0.6 * size
    assert looks_as_found(track, Motion(off, None), p0, None, cfg), "failed before its patience ran out"
    assert not looks_as_found(track, Motion(off, None), p0, None, cfg)
    # off (the default): no check, nothing computed
    quiet = start_track(t.features.points, t.polygon, 1.0, CFG.max_trackers, gray=p0.gray)
    assert looks_as_found(quiet, Motion(off, None), p0, None, CFG) and quiet.appearance is None


def test_an_ac_mostly_hidden_is_not_vouched_for_by_the_little_left(template):
    """Under an instrument over most of it, the few blocks left may all match, yet they cannot
    vouch for where the rest of the AC is (real1: a homography 1.9x the AC's size passed on 8 of
    its 68 blocks): fewer than refind_min_compared of its blocks compared, it is not claimed."""
    p0, t = template
    poly = t.polygon
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    mask = np.zeros(p0.gray.shape, np.uint8)
    x_cut = int(lo[0] + 0.7 * (hi[0] - lo[0]))  # all but the right 30 % of its width
    mask[:, :x_cut] = 255
    ref = t.patch.to_patch(poly)
    left = appearance.agreement(t.patch, ref, Motion(np.eye(3), None), p0.gray, CFG.refind_block,
                                CFG.refind_block_ncc, mask)
    assert left.tiles >= CFG.track_check_min_tiles and left.score >= claim_share(CFG)
    assert left.compared < CFG.refind_min_compared
    found, why = place_checked(t.patch, poly, np.eye(3), p0, CFG, mask)
    assert found is None and "blocks uncovered" in why
    # the same AC with a third of it hidden is compared on enough of it
    third = np.zeros_like(mask)
    third[:, :int(lo[0] + 0.33 * (hi[0] - lo[0]))] = 255
    found, why = place_checked(t.patch, poly, np.eye(3), p0, CFG, third)
    assert found is not None, why


@pytest.mark.parametrize("change", [dict(track_min_blocks=1.5), dict(track_min_blocks=-0.1),
                                    dict(track_check_interval=0), dict(track_check_patience=0),
                                    dict(track_check_min_tiles=0), dict(refind_min_compared=1.5)])
def test_bad_appearance_check_parameters_are_refused(change):
    with pytest.raises(ValueError):
        TrackerConfig(**change)
