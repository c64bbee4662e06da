"""Re-claiming tissue that deformed while it was unseen (TrackerConfig.scene_deformed_*): after the
0.5 s black-out of the real-texture scene real3 (da Vinci bowel and fat under a known non-rigid
warp), the scene's one homography puts the AC where only part of it looks as before; aligned
there, it is claimed again at once, where the scene's own check alone waited 19 frames."""

import json

import cv2
import numpy as np
import pytest

from softtrack.config import TrackerConfig
from softtrack.geometry import polygon_jaccard
from softtrack import tracker as tracker_module
from softtrack.tracker import Tracker

from conftest import REAL3_BLACKOUT_FRAMES, run_cli

FIRST, LAST = REAL3_BLACKOUT_FRAMES


def _ac_tissue_replaced(frames):
    """``frames`` with, after the black-out, the AC's box filled with the frame's texture from
    elsewhere, flipped: the tissue around the AC is as before, the AC's own is another's."""
    out = []
    for k, (image, truth) in enumerate(frames):
        if FIRST + k > 190:
            image = image.copy()
            x0, y0 = np.floor(truth.polygon.min(axis=0)).astype(int) - 10
            x1, y1 = np.ceil(truth.polygon.max(axis=0)).astype(int) + 10
            h, w = y1 - y0, x1 - x0
            elsewhere = image[:h, -w:] if x0 > image.shape[1] // 2 else image[-h:, -w:]
            image[y0:y1, x0:x1] = elsewhere[::-1, ::-1]
        out.append((image, truth))
    return out


def _track_with_the_cli(frames, tmp_path):
    """``frames`` as a folder of PNGs, the first one's truth as POLY.json, through `softtrack track`
    as a user runs it (its defaults: realtime, a folder fed at 25 fps); the JSONL rows."""
    folder = tmp_path / "frames"
    folder.mkdir(parents=True)
    for k, (image, _) in enumerate(frames):
        cv2.imwrite(str(folder / f"{k:04d}.png"), image)
    polygon = tmp_path / "poly.json"
    polygon.write_text(json.dumps({"polygon": frames[0][1].polygon.tolist()}))
    out = tmp_path / "out.jsonl"
    proc = run_cli("track", folder, "--polygon", polygon, "--output", out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == len(frames)
    for row, (_, truth) in zip(rows, frames):
        assert not (truth.blackout and row["polygon"] is not None), f"an AC claimed in black frame {row}"
    return rows


def _after_blackout(frames, config):
    """(frame, Jaccard against the truth) of every AC claimed after the black-out, and the number of
    scene recoveries."""
    tracker = Tracker(config)
    try:
        claimed = []
        for k, (image, truth) in enumerate(frames):
            result = tracker.init(image, truth.polygon) if k == 0 else tracker.update(image)
            i = FIRST + k
            if truth.blackout:
                assert result.polygon is None, f"an AC claimed in black frame {i}"
            elif i > 190 and result.polygon is not None:
                claimed.append((i, polygon_jaccard(np.asarray(result.polygon), truth.polygon)))
        return claimed, tracker.scene_recoveries
    finally:
        tracker.close()


def test_tissue_deformed_during_a_blackout_is_claimed_again_at_once(real3_across_blackout):
    claimed, _ = _after_blackout(real3_across_blackout, TrackerConfig())
    assert claimed and claimed[0][0] <= 192, f"first claim after the black-out: {claimed[:1]}"
    assert len(claimed) >= (LAST - 191 + 1) - 1
    # measured: claimed on 191 at J 0.88, every frame after at 0.87-0.88
    assert min(j for _, j in claimed) >= 0.8, claimed


def test_without_aligning_the_scene_does_not_reclaim_it(real3_across_blackout):
    """The scene's one homography alone: the AC it predicts fails the appearance check (the tissue
    has deformed), so the scene re-claims nothing in these ten frames. Shows that the scene above
    tests the new path, not the old one."""
    _, recoveries = _after_blackout(real3_across_blackout, TrackerConfig(scene_deformed_every=0))
    assert recoveries == 0


def test_tissue_that_is_not_the_ac_any_more_is_not_claimed(real3_across_blackout, monkeypatch):
    """After the black-out the tissue around the AC is as before, so the scene is followed, but the
    AC's own tissue is another's (its box holds the frame's texture from elsewhere, flipped): the
    AC the scene predicts there, aligned or not, must not look as before, and nothing may be
    claimed."""
    frames = _ac_tissue_replaced(real3_across_blackout)
    tried = []  # why each of the scene's ACs that were aligned and checked was refused
    original = tracker_module.place_checked

    def place_checked(*args, **kwargs):
        found, why = original(*args, **kwargs)
        tried.append(why)
        return found, why

    monkeypatch.setattr(tracker_module, "place_checked", place_checked)
    claimed, recoveries = _after_blackout(frames, TrackerConfig())
    assert claimed == [] and recoveries == 0, claimed
    assert len(tried) >= 3 and "ok" not in tried, tried  # the path was taken, and refused


def test_the_users_command_claims_it_again_at_once_and_never_claims_other_tissue(real3_across_blackout,
                                                                                  tmp_path):
    """Both, through `softtrack track` on the frames as files, with its defaults."""
    rows = _track_with_the_cli(real3_across_blackout, tmp_path / "same")
    after = [(FIRST + k, polygon_jaccard(np.asarray(row["polygon"]), truth.polygon))
             for k, (row, (_, truth)) in enumerate(zip(rows, real3_across_blackout))
             if FIRST + k > 190 and row["polygon"] is not None]
    assert after and after[0][0] <= 192, f"first claim after the black-out: {after[:1]}"
    assert min(j for _, j in after) >= 0.8, after
    rows = _track_with_the_cli(_ac_tissue_replaced(real3_across_blackout), tmp_path / "replaced")
    claimed = [FIRST + k for k, row in enumerate(rows) if FIRST + k > 190 and row["polygon"] is not None]
    assert claimed == [], f"other tissue claimed as the AC in frames {claimed}"


def test_the_path_is_checked():
    for bad in ({"scene_deformed_every": -1}, {"scene_deformed_max_covered": 1.5},
                {"scene_deformed_min_score": -0.1}):
        with pytest.raises(ValueError, match="scene_deformed"):
            TrackerConfig(**bad)
