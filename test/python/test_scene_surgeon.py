"""An AC that had itself been re-found, lost as it leaves the view, is claimed again where the
scene's motion puts it once the surgeon's template aligns there (``scene_surgeon_check``): one
re-find from the drawing, as soon as it is back in view, instead of when a whole-frame
re-initialization next completes.

Real tissue: the real-texture scene real2 as `softtrack simulate real2` renders it (real da Vinci
tissue under a known non-rigid warp, a real instrument composited). Its 0.5 s black-out (frames
178-190) makes the tracked AC a re-found one (1 hop from the drawing), the camera then takes it out
of the view (frames 230-258) and brings it back.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from softtrack import geometry
from softtrack.config import TrackerConfig
from softtrack.sim import realwarp
from softtrack.tracker import Tracker
from conftest import track_scene, write_scene

@pytest.fixture(scope="module")
def real2():
    """real2's 300 frames as (image, truth), and the polygon the surgeon draws on frame 0."""
    scene = realwarp.make_scene("real2")
    rng = np.random.default_rng(scene.definition.base_seed * 7919 + scene.seed)  # as `softtrack simulate`
    return [scene.render(i, rng) for i in range(scene.frames)], scene.drawn


def track(scene, **overrides):
    """The realtime tracker fed at 25 fps, as `softtrack track` feeds a folder: per frame (frame
    number, result, Jaccard or None, scene recoveries so far)."""
    frames, drawn = scene
    tr = Tracker(TrackerConfig.preset("realtime", **overrides))
    out, start = [], time.perf_counter()
    try:
        for k, (image, truth) in enumerate(frames):
            time.sleep(max(0.0, start + k / 25.0 - time.perf_counter()))
            r = tr.init(image, drawn) if k == 0 else tr.update(image)
            j = None if r.polygon is None or truth.polygon is None else \
                geometry.polygon_jaccard(np.asarray(r.polygon), truth.polygon)
            out.append((k, r, j, tr.scene_recoveries))
    finally:
        tr.close()
    return out


def back_in_view(frames):
    """The first frame after the AC has left the view in which at least half of it is in the view."""
    h, w = frames[0][0].shape[:2]
    gone = False
    for k, (_, truth) in enumerate(frames):
        share = 0.0 if truth.polygon is None else geometry.in_view_fraction(truth.polygon, (w, h))
        gone = gone or (truth.visibility == "OFV")
        if gone and share >= 0.5:
            return k
    raise AssertionError("the AC does not leave the view and come back in these frames")


def reclaim_after(rows, frame):
    """(frame, result, Jaccard, whether by the scene) of the first claim at or after ``frame``."""
    for i, (f, r, j, scene) in enumerate(rows):
        if f >= frame and r.polygon is not None:
            return f, r, j, scene > rows[i - 1][3]
    raise AssertionError(f"not claimed again after frame {frame}")


def test_a_refound_ac_back_in_view_is_claimed_where_the_surgeons_template_aligns(real2):
    half = back_in_view(real2[0])
    on = track(real2)
    claimed = [j for _, r, j, _ in on if r.polygon is not None]
    assert claimed and min(j for j in claimed if j is not None) >= 0.7, "an AC claimed wrongly"
    lost_at = next(f for f, r, _, _ in on if f > 200 and r.polygon is None)
    hops = [r.refind_hops for f, r, _, _ in on if 195 <= f < lost_at and r.polygon is not None]
    assert hops and set(hops) == {1}, f"the AC leaving the view is not a re-found one: hops {set(hops)}"
    f, r, j, by_scene = reclaim_after(on, lost_at)
    assert by_scene, f"claimed again on frame {f} by a re-initialization, not where the scene put it"
    assert r.refind_hops == 1, "not placed from the drawing's template"
    assert j >= 0.85, f"claimed again at J {j:.3f}"
    # aligned on every frame the guess is half in view (scene_deformed_every 1): every third
    # frame claimed it 3 frames after it was half in view
    assert f <= half + 2, f"claimed again on frame {f}, {f - half} frames after half of it was back in view"

    off = track(real2, scene_surgeon_check=False)
    f_off, _, _, by_scene_off = reclaim_after(off, lost_at)
    assert not by_scene_off, "without the check the scene re-claimed a re-found AC: one re-find too many"


def test_the_check_is_a_realtime_parameter_the_thesis_has_no_scene_follower_for():
    assert TrackerConfig().scene_surgeon_check
    assert not TrackerConfig.preset("thesis").scene_recovery


def test_softtrack_track_claims_the_refound_ac_back_in_view_only_on_the_tissue(tmp_path):
    """The same scene through `softtrack track` as a user runs it (a folder, fed at 25 fps, no
    hidden options): no frame of the JSONL is claimed below J 0.7, and the AC back in view is
    claimed within 2 frames of being half in view, at J >= 0.85."""
    scene = write_scene("real2", 300, tmp_path)
    truths = scene[1]
    h, w = cv2.imread(str(tmp_path / "frames" / "000000.png")).shape[:2]
    half = back_in_view([(np.zeros((h, w)), t) for t in truths])
    jaccards = track_scene(scene)
    claimed = [j for j in jaccards if j is not None]
    assert claimed and min(claimed) >= 0.7, f"an AC claimed at J {min(claimed):.3f}"
    again = next(k for k in range(half, len(jaccards)) if jaccards[k] is not None)
    assert again <= half + 2, f"claimed again on frame {again}, {again - half} frames after half of it was back"
    assert jaccards[again] >= 0.85, f"claimed again at J {jaccards[again]:.3f}"
