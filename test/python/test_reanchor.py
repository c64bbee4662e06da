"""Re-anchoring (softtrack.reanchor): a tracked AC that has drifted is redrawn where the surgeon's
template aligns with it, and never where the tissue is not.

The frames are the real da Vinci frame of test_reinit_deformed under its known non-rigid warp; the
tracker-level tests use the real in-vivo panning sequence of conftest with the real worker thread,
and the real-texture scene real4 through `softtrack track`.
"""

import functools
import json
import time

import cv2
import numpy as np
import pytest

from softtrack import geometry, motion_model, synthetic
from softtrack.config import TrackerConfig
from softtrack.evaluation.metrics import jaccard
from softtrack.features import detect, make_detector
from softtrack.model_buffer import make_template
from softtrack.motion_model import Motion
from softtrack.preprocess import feature_image, preprocess
from softtrack.reanchor import outline_correspondence, reanchor, resample_outline
from softtrack.tracker import TRACKING, Tracker
from conftest import run_cli, track_scene, write_scene
from test_instruments import composite, irrigator_cutout
from test_reinit_deformed import (PAN, POLYGON, best_homography, displacement, other_tissue_frames, render,
                                  source_frame, true_polygon)

CFG = TrackerConfig()
SIZE = (640, 512)


@pytest.fixture(scope="module")
def template():
    p0 = preprocess(render(source_frame(), 0.0, np.random.default_rng(1)), CFG)
    poly = POLYGON * CFG.scale
    features = detect(make_detector(CFG), feature_image(p0, CFG), geometry.polygon_mask(poly, p0.gray.shape))
    return make_template(features, poly, 0, "surgeon", CFG, gray=p0.gray)


def scaled(h, s):
    k = np.diag([s, s, 1.0])
    return k @ h @ np.linalg.inv(k)


def drifted_motion(strength, drift_px):
    """A track's motion from the drawing's frame to the deformed one that has drifted: the best
    homography of the truth, then a shift of ``drift_px`` input px (processed px as the tracker
    holds them)."""
    h, _ = cv2.findHomography(true_polygon(0.0), true_polygon(strength), 0)
    shift = np.array([[1.0, 0.0, drift_px[0]], [0.0, 1.0, drift_px[1]], [0.0, 0.0, 1.0]])
    return Motion(scaled(shift @ h, CFG.scale), None)


def test_a_drifted_ac_is_redrawn_on_the_tissue(template):
    """The tracked AC 14 px off on deformed tissue (J about 0.75) comes back above 0.9, past the
    best homography, and the new reference outline is what the track's motion takes there."""
    frame = preprocess(render(source_frame(), 1.0, np.random.default_rng(2)), CFG)
    motion = drifted_motion(1.0, (10.0, -10.0))
    tracked = motion.move_polygon(template.polygon)
    truth = true_polygon(1.0)
    before = jaccard(tracked / CFG.scale, truth, SIZE)
    found, why = reanchor(template, tracked, motion, frame, CFG, from_template_frame=True)
    assert found is not None, why
    after = jaccard(found.polygon / CFG.scale, truth, SIZE)
    bound = jaccard(*best_homography(1.0), SIZE)
    assert before < 0.8, f"the drifted AC is at {before:.3f}: no drift to correct"
    assert after >= 0.9 and after > bound, f"redrawn at {after:.3f} (drifted {before:.3f}, best homography {bound:.3f})"
    assert found.score >= CFG.reanchor_min_score
    assert np.abs(motion.move_polygon(found.ref_polygon) - found.polygon).max() < 0.5


def forward(x, strength):
    """The exact forward map of test_reinit_deformed's warp (input px), at any points."""
    z = np.asarray(x, np.float64).copy()
    for _ in range(200):
        z = x + displacement(z, strength)
    return z + np.array(PAN) * strength


def test_an_ac_tracked_right_is_left_as_it_is(template):
    """The surgeon's track following the tissue as it is (a deformable motion fitted to the exact
    warp): the alignment looks no more as the template than the tracked AC does, and the outline
    is not redrawn (an alignment is less exact than good tracking)."""
    frame = preprocess(render(source_frame(), 1.0, np.random.default_rng(2)), CFG)
    lo, hi = POLYGON.min(axis=0), POLYGON.max(axis=0)
    grid = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 10), np.linspace(lo[1], hi[1], 10)), -1).reshape(-1, 2)
    motion = motion_model.fit(grid * CFG.scale, forward(grid, 1.0) * CFG.scale, CFG)
    assert motion.deformable
    tracked = motion.move_polygon(template.polygon)
    assert jaccard(tracked / CFG.scale, true_polygon(1.0), SIZE) >= 0.97
    found, why = reanchor(template, tracked, motion, frame, CFG, from_template_frame=True)
    assert found is None and why.startswith("looks no more as the template"), why


def test_no_ac_is_redrawn_where_the_tissue_is_not(template):
    """The tracked AC placed on other tissue (parts of the frame away from the AC, other footage):
    the template never aligns there well enough to be redrawn."""
    centre = template.polygon.mean(axis=0)
    for k, image in enumerate(other_tissue_frames(source_frame())):
        frame = preprocess(image, CFG)
        w, hgt = frame.size
        h = np.eye(3)
        h[:2, 2] = np.array([w / 2.0, hgt / 2.0]) - centre
        motion = Motion(h, None)
        found, why = reanchor(template, motion.move_polygon(template.polygon), motion, frame, CFG)
        assert found is None, f"other tissue {k}: redrawn with {found.score:.2f} of the blocks"


def test_an_alignment_away_from_the_tracked_ac_is_no_correction_of_it(template):
    frame = preprocess(render(source_frame(), 1.0, np.random.default_rng(2)), CFG)
    motion = drifted_motion(1.0, (10.0, -10.0))
    found, why = reanchor(template, motion.move_polygon(template.polygon), motion, frame,
                          CFG.replace(reanchor_min_overlap=0.99))
    assert found is None and why.startswith("overlaps the tracked AC by"), why


def test_the_first_guess_takes_the_drawn_outline_onto_the_tracked_one():
    """The tracked outline has more vertices than drawn (split edges) and may turn the other way;
    its first vertex is the drawn first vertex moved."""
    h = np.array([[1.1, 0.05, 12.0], [-0.04, 0.95, -7.0], [0.0, 0.0, 1.0]])
    target = geometry.transform_points(h, resample_outline(POLYGON, 90))
    for outline in (target, np.vstack([target[:1], target[:0:-1]])):
        found = outline_correspondence(POLYGON, outline)
        assert found is not None
        guess = found[2]
        err = np.abs(geometry.transform_points(guess, POLYGON) - geometry.transform_points(h, POLYGON)).max()
        # evenly resampled outlines correspond only as far as the map keeps arc length: a few px,
        # well inside the alignment's reach (its pyramid's coarsest level covers tens of px)
        assert err < 8.0, f"the first guess is {err:.1f} px off"


def track_with_drift(seq, drift, refound=False, **overrides):
    """The realtime tracker on ``seq`` (paced, as frames from a camera), its trackers' reference
    places shifted by ``drift`` of the AC's size after 5 frames, as drift leaves them (a tracker
    replenished or uncovered takes its reference place from the motion of its frame, and keeps
    that motion's error): the motion, and the AC with it, is that far off from then on; with
    ``refound``, the track is from then on one re-find away from the drawing, as an AC placed off
    by a re-initialization. The Jaccard of each later frame and the tracker. Drift correction
    is off (``drift_max_shift`` 0): it moves each tracker to the tissue at its reference place, so
    shifted reference places would make a consistently shifted, right motion, and the drawing's
    own track is not re-anchored with it on (test_drift_correction.py)."""
    overrides.setdefault("drift_max_shift", 0.0)
    tr = Tracker(TrackerConfig.preset("realtime", **overrides))
    tr.init(seq.frames[0], seq.polygon)
    scores = []
    for i, (f, truth) in enumerate(zip(seq.frames[1:], seq.truth[1:]), 1):
        if i == 5:
            track = tr._track
            shift = np.float32(drift * np.sqrt(geometry.polygon_area(track.ref_polygon)))
            track.ref_points, track.ref_anchor = track.ref_points - shift, track.ref_anchor - shift
            track.hidden_ref = track.hidden_ref - shift
            if refound:
                track.hops = 1
        time.sleep(0.02)
        r = tr.update(f)
        assert r.phase == TRACKING
        if i >= 5:
            scores.append(geometry.polygon_jaccard(r.polygon, truth))
    tr.close()
    return scores, tr


@pytest.mark.parametrize("drift, worst", [(0.1, 0.85), (0.3, 0.6)])
def test_the_tracker_redraws_a_drifted_ac_and_keeps_tracking(panning_sequence, drift, worst):
    """A tenth of the AC's size (the drift real1 keeps after its instrument), and three tenths
    (a wrong AC marked valid, as real4's scene recovery once claimed at Jaccard 0.55)."""
    off, _ = track_with_drift(panning_sequence, drift, reanchor_interval=0)
    on, tr = track_with_drift(panning_sequence, drift)
    assert max(off[-10:]) < worst, "the shifted outline is no drift: nothing to correct"
    assert tr.reanchors >= 1, tr.last_reanchor
    assert min(on[-10:]) >= 0.9, f"last frames at Jaccard {min(on[-10:]):.3f} after {tr.reanchors} re-anchorings"


def test_a_refound_ac_is_redrawn_on_its_first_uncovered_frame(panning_sequence):
    """An AC re-found off (exp3 frame 333: placed from the visible two thirds, 1.46x too large,
    claimed at J 0.68) is re-anchored on the first frame no instrument covers it, not after
    reanchor_interval frames of the track; the surgeon's own track waits for the interval."""
    interval = len(panning_sequence.frames) + 1  # never reached in the sequence
    refound, tr = track_with_drift(panning_sequence, 0.3, refound=True, reanchor_interval=interval)
    assert tr.reanchors >= 1, tr.last_reanchor
    assert min(refound[-10:]) >= 0.9, f"last frames at Jaccard {min(refound[-10:]):.3f}"
    own, tr = track_with_drift(panning_sequence, 0.3, reanchor_interval=interval)
    assert tr.reanchors == 0 and tr.last_reanchor is None, tr.last_reanchor
    assert max(own[-10:]) < 0.6


#: real4 (held out) up to its blackout: the instrument covers the AC from frame 38 to 113
REAL4_FRAMES = 178


@pytest.fixture(scope="module")
def real4_until_the_blackout(tmp_path_factory):
    """real4's frames 0-177 as `softtrack simulate real4` renders them (conftest.write_scene)."""
    return write_scene("real4", REAL4_FRAMES, tmp_path_factory.mktemp("real4"))


def track_real4(scene, *params):
    """`softtrack track` on the scene with template re-finds off (no template matches enough, no
    deformed re-find), the AC's own trackers alone (no ring around it, which keeps it under the
    instrument) and the origin-side horizon rule (``track_horizon_distance`` 0, which refuses the
    warp of frame 57: with the default bound the AC is tracked on under the instrument until frame
    88, lost with too few trackers, and not claimed again by the scene) and no drift correction
    (with it, 25 Dec 2026, frames 140-177 stayed at J >= 0.80 without re-anchoring: no drift
    left for this test to see corrected) and the instrument margins uncapped (instrument_ac_margin 0:
    capped, more of the AC keeps trackers under the instrument and it is not lost there), so that
    the AC lost under the instrument is claimed again by the scene's motion; each frame's Jaccard
    (None: nothing claimed)."""
    return track_scene(scene, "min_reinit_inliers=100000", "refind_deformable=false", "surround_width=0",
                       "min_visible_fraction=0.35", "track_horizon_distance=0", "drift_max_shift=0",
                       "instrument_ac_margin=0", *params)


def test_a_scene_recovery_that_drifts_is_redrawn_on_real_tissue(real4_until_the_blackout):
    """real4's AC is lost under the instrument (frame 57) and claimed again by the scene's motion
    as the instrument leaves (about frame 116, J 0.71). Tracked on as claimed, it drifts below
    J 0.7 (measured: frames 151-175); redrawn on the surgeon's template it stays on the tissue
    (measured: J 0.90-0.95 in frames 125-156). The redrawn track's origin-side horizon rule,
    pinned here for the scenario, then refuses a warp (frame 157, 24 Dec 2026: the redrawing now
    comes on the recovery's first uncovered frame, and the track goes otherwise): a loss, which
    is never a wrong claim, so the redrawn AC is judged on the frames it is claimed, and must be
    claimed on at least 15 of frames 140-177 (measured: 17)."""
    off = track_real4(real4_until_the_blackout, "reanchor_interval=0")
    on = track_real4(real4_until_the_blackout)
    late = slice(140, REAL4_FRAMES)
    assert all(j is not None for j in off[late]), "not claimed again by the scene"
    assert min(off[late]) < 0.7, f"without re-anchoring the AC stays at J >= {min(off[late]):.3f}: nothing to correct"
    claimed = [j for j in on[late] if j is not None]
    assert len(claimed) >= 15, f"with re-anchoring claimed on {len(claimed)} of frames 140-177"
    assert min(claimed) >= 0.85, f"J {min(claimed):.3f} with re-anchoring"


#: the real irrigator lies over the AC's right part in frames [IRRIGATOR_FROM, IRRIGATOR_UNTIL)
IRRIGATOR_FROM, IRRIGATOR_UNTIL = 15, 50


@pytest.fixture(scope="module")
def blackout_then_uncovered():
    """conftest's blackout_sequence (black frames 25-29, then the view jumps), 90 frames long: 40
    frames after the irrigator has left, for the re-anchoring to come back on a loaded machine
    (measured: 3 frames idle, 14 with a scene being rendered on the other core)."""
    return synthetic.make_sequence(90, synthetic.Motion(pan=(1.5, 0.8), jumps=[(30, 45.0, 25.0)]),
                                   blackouts=[(25, 30)])


@functools.cache
def large_irrigator():
    """irrigator_cutout at twice the size, cut out once (every covered frame pastes it)."""
    return irrigator_cutout(2.0)


def under_the_irrigator(seq, k):
    """Frame ``k`` of ``seq`` (blackout_then_uncovered), with the real irrigator (tools frame
    0005, cut out with its mask) over the right part of the AC in frames [IRRIGATOR_FROM,
    IRRIGATOR_UNTIL): about a fifth of it covered."""
    frame, truth = seq.frames[k], seq.truth[k]
    if truth is None or not IRRIGATOR_FROM <= k < IRRIGATOR_UNTIL:
        return frame
    crop, cut = large_irrigator()
    x0, x1, y0 = truth[:, 0].min(), truth[:, 0].max(), truth[:, 1].min()
    return composite(frame, crop, cut, (x1 - 0.6 * (x1 - x0) - 0.1 * crop.shape[1], y0 - 0.3 * crop.shape[0]))


def track_refound_under_the_irrigator(seq, **overrides):
    """The realtime tracker, paced at 25 fps, on ``seq`` (blackout_then_uncovered) with a real
    irrigator (tools frame 0005, cut out with its mask) over the right part of the AC from before
    the black-out until frame IRRIGATOR_UNTIL: the AC is re-found while the instrument covers
    about a fifth of it. Per frame: (result, Jaccard or None, whether the tracker held its AC)."""
    tr = Tracker(TrackerConfig.preset("realtime", **overrides))
    tr.init(seq.frames[0], seq.polygon)
    out, start = [], time.perf_counter()
    for k in range(1, len(seq.frames)):
        truth = seq.truth[k]
        time.sleep(max(0.0, start + k / 25.0 - time.perf_counter()))
        r = tr.update(under_the_irrigator(seq, k))
        j = None if r.polygon is None or truth is None else geometry.polygon_jaccard(r.polygon, truth)
        out.append((r, j, tr.held))
    tr.close()
    return out


def test_an_ac_refound_under_an_instrument_is_claimed_only_once_checked_uncovered(blackout_then_uncovered):
    """Re-found after the black-out while the irrigator covers a fifth of it, the AC is tracked
    but not claimed (phase reinit, no polygon: valid=false for a robot) until the surgeon's
    template has been aligned with it on a frame the instrument leaves uncovered; then it is
    claimed, on the tissue. On exp3 such an AC, placed from its visible part, was claimed 1.46x
    too large (J 0.68). With refind_hold_covered 1 (never held) the same AC is claimed under the
    instrument: what the hold withholds."""
    held = track_refound_under_the_irrigator(blackout_then_uncovered)
    after_blackout = range(30 - 1, IRRIGATOR_UNTIL - 1)  # frame k is held[k - 1]
    assert sum(held[i][2] for i in after_blackout) >= 10, "the AC was not re-found under the instrument"
    for i in after_blackout:
        r, _, is_held = held[i]
        if is_held:
            assert r.polygon is None and r.phase == "reinit" and r.occluded_fraction is None, i + 1
    claimed_again = [i + 1 for i in range(IRRIGATOR_UNTIL - 1, len(held)) if held[i][0].polygon is not None]
    assert claimed_again, "not claimed again after the instrument left"
    assert claimed_again == list(range(claimed_again[0], len(held) + 1)), "claimed, then not"
    assert min(held[k - 1][1] for k in claimed_again) >= 0.9

    never = track_refound_under_the_irrigator(blackout_then_uncovered, refind_hold_covered=1.0)
    assert not any(is_held for _, _, is_held in never)
    assert sum(never[i][0].polygon is not None for i in after_blackout) >= 10


def test_softtrack_track_claims_no_ac_refound_under_an_instrument_until_checked(blackout_then_uncovered, tmp_path):
    """The same frames through `softtrack track` as a user runs it (a folder, fed at 25 fps): in
    the JSONL no AC is claimed from the black-out until the irrigator has left (polygon null,
    phase reinit), and every frame from the first claim after it is claimed on the tissue; with
    ``--param refind_hold_covered=1`` the AC re-found under the instrument is claimed there."""
    seq = blackout_then_uncovered
    (tmp_path / "frames").mkdir()
    for k in range(len(seq.frames)):
        cv2.imwrite(str(tmp_path / "frames" / f"{k:04d}.png"), under_the_irrigator(seq, k),
                    [cv2.IMWRITE_PNG_COMPRESSION, 1])
    (tmp_path / "poly.json").write_text(json.dumps({"polygon": seq.polygon.tolist()}))

    def rows(*params):
        out = tmp_path / f"ac{len(params)}.jsonl"
        args = [a for p in params for a in ("--param", p)]
        proc = run_cli("track", tmp_path / "frames", "--polygon", tmp_path / "poly.json", "--output", out,
                       "--quiet", *args)
        assert proc.returncode == 0, proc.stderr
        return [json.loads(line) for line in out.read_text().splitlines()]

    held = rows()
    covered_after_blackout = range(30, IRRIGATOR_UNTIL)
    assert all(held[k]["polygon"] is None and held[k]["phase"] == "reinit" for k in covered_after_blackout)
    claimed_again = [k for k in range(IRRIGATOR_UNTIL, len(held)) if held[k]["polygon"] is not None]
    assert claimed_again and claimed_again == list(range(claimed_again[0], len(held))), claimed_again[:1]
    assert min(geometry.polygon_jaccard(np.asarray(held[k]["polygon"]), seq.truth[k]) for k in claimed_again) >= 0.9
    never = rows("refind_hold_covered=1")
    assert sum(never[k]["polygon"] is not None for k in covered_after_blackout) >= 10


def test_reanchoring_is_realtime_only_and_checked():
    assert TrackerConfig.preset("thesis").reanchor_interval == 0
    assert TrackerConfig.preset("thesis").refind_hold_covered == 1.0
    for bad in ({"reanchor_interval": -1}, {"reanchor_min_score": 1.5}, {"reanchor_max_covered": -0.1},
                {"reanchor_min_overlap": 2.0}):
        with pytest.raises(ValueError, match="reanchor"):
            TrackerConfig(**bad)
    with pytest.raises(ValueError, match="refind_hold_covered"):
        TrackerConfig(refind_hold_covered=1.5)
