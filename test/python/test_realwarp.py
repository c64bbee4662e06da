"""Real-texture non-rigid scenes (softtrack.sim.realwarp): exact truth, the best-homography bound,
the scenes' requirements, the instrument cut-out and bad input."""

import json
import shutil
import subprocess
import sys
from dataclasses import replace

import cv2
import numpy as np
import pytest

from softtrack.sim import realwarp as rw
from softtrack.synthetic import data_dir

DATA = data_dir()
TOOLS = DATA / "davinci_stereo" / "tools"
pytestmark = pytest.mark.skipif(not (DATA / "davinci_stereo").is_dir(),
                                reason="shared footage not found")


def _softtrack(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "softtrack", *args], capture_output=True,
                          text=True, cwd=cwd)


def _blob_centroid(diff: np.ndarray, around: np.ndarray, radius: int = 10) -> np.ndarray:
    x0, y0 = np.round(around).astype(int) - radius
    patch = diff[y0:y0 + 2 * radius + 1, x0:x0 + 2 * radius + 1].astype(np.float64)
    ys, xs = np.mgrid[0:patch.shape[0], 0:patch.shape[1]]
    return np.array([(xs * patch).sum(), (ys * patch).sum()]) / patch.sum() + (x0, y0)


def test_a_textured_point_lands_where_the_truth_says():
    # A small bright dot added to the real source frame at the AC's centre: rendered with and
    # without it (same noise), the difference is the dot alone, wherever the warp took it.
    definition = rw.REAL_SCENES["real2"]
    source = rw.load_source(definition.source)
    scene = rw.RealWarpScene(definition, source_image=source)
    x0 = scene.ac_center + (7.3, -4.6)  # frame-0 pixels, not on a grid node
    src_xy = scene.source_from_frame0[:2, :2] @ x0 + scene.source_from_frame0[:2, 2]
    ys, xs = np.mgrid[0:source.shape[0], 0:source.shape[1]]
    dot = 120.0 * np.exp(-((xs - src_xy[0]) ** 2 + (ys - src_xy[1]) ** 2) / (2 * 1.5 ** 2))
    dotted = np.clip(source.astype(np.float64) * 0.5 + dot[..., None], 0, 255).astype(np.uint8)
    dark = np.clip(source.astype(np.float64) * 0.5, 0, 255).astype(np.uint8)
    with_dot = rw.RealWarpScene(definition, source_image=dotted)
    without = rw.RealWarpScene(definition, source_image=dark)
    hold = int(0.3 * scene.frames)  # dragged and bulging
    rolled = int(0.48 * scene.frames)  # camera rolled, panned, zoomed
    after = scene.blackout_frames.stop + 8
    for index in (0, hold, rolled, after):
        a, _ = with_dot.render(index, np.random.default_rng(5), instrument_visible=False)
        b, _ = without.render(index, np.random.default_rng(5), instrument_visible=False)
        diff = a.astype(np.float64).sum(axis=2) - b.astype(np.float64).sum(axis=2)
        truth = with_dot.forward(x0[None], index)[0]
        assert index == 0 or np.linalg.norm(truth - x0) > 3.0  # the tissue moved
        found = _blob_centroid(diff, truth)
        assert np.linalg.norm(found - truth) < 0.15, (index, found, truth)


def test_truth_is_the_resampled_drawn_polygon_mapped():
    scene = rw.RealWarpScene(rw.REAL_SCENES["real3"])
    gaps = np.linalg.norm(np.diff(np.vstack([scene.resampled, scene.resampled[:1]]), axis=0), axis=1)
    assert gaps.max() <= rw.RESAMPLE_SPACING_PX + 1e-9
    assert len(scene.resampled) > 5 * len(scene.drawn)
    np.testing.assert_allclose(scene.forward(scene.resampled, 0), scene.resampled, atol=1e-9)
    # the forward map inverts the backward map used for rendering
    index = int(0.3 * scene.frames)
    moved = scene.forward(scene.resampled, index)
    tau, t = scene.tau(index), index / rw.FPS
    inv = np.linalg.inv(scene.camera.matrix(tau))
    z = moved @ inv[:2, :2].T + inv[:2, 2]
    np.testing.assert_allclose(z - scene.deformation.field(z, tau, t), scene.resampled, atol=1e-5)


def test_a_pure_homography_scene_has_a_bound_of_one():
    rigid = replace(rw.REAL_SCENES["real2"], deformation=0.0)
    scene = rw.RealWarpScene(rigid, with_instrument=False)
    truths = [scene.forward(scene.resampled, i) for i in range(0, scene.frames, 10)]
    truths = [p for p in truths if rw.rasterize(p, scene.size).any()]
    bound = rw.best_homography_bound(scene.drawn, truths, scene.size)
    assert bound > 0.995
    # and the non-rigid scene's is well below it
    scene = rw.RealWarpScene(rw.REAL_SCENES["real2"], with_instrument=False)
    truths = [scene.forward(scene.resampled, i) for i in range(0, scene.frames, 10)]
    truths = [p for p in truths if rw.rasterize(p, scene.size).any()]
    assert rw.best_homography_bound(scene.drawn, truths, scene.size) < 0.95


def test_bound_of_one_frame_against_a_known_non_homography():
    square = np.array([[0, 0], [100, 0], [100, 100], [0, 100]], np.float64)
    resampled = rw.resample_polygon(square)
    # a bulge of one side: no homography maps a straight edge onto a curve
    bulged = resampled.copy()
    top = bulged[:, 1] == 0
    bulged[top, 1] -= 30 * np.sin(np.pi * bulged[top, 0] / 100)
    value = rw.best_homography_jaccard(resampled, bulged + 200, None)
    assert 0.7 < value < 0.97
    H = np.array([[1.1, 0.05, 30], [-0.02, 0.95, 12], [1e-4, -2e-4, 1]])
    warped = cv2.perspectiveTransform(resampled.reshape(-1, 1, 2), H).reshape(-1, 2)
    assert rw.best_homography_jaccard(resampled, warped, None) > 0.995


@pytest.mark.parametrize("name", sorted(rw.REAL_SCENES))
def test_scenes_meet_the_minimum_set(name):
    scene = rw.RealWarpScene(rw.REAL_SCENES[name])
    assert scene.frames >= 300 and len(scene.blackout_frames) == rw.BLACKOUT_FRAMES
    checks = rw.scene_checks(scene)
    assert checks["frames_instrument_20_60pct"] >= 50
    assert checks["best_homography_bound"] <= 0.93
    assert checks["max_deformation_gradient"] < rw.MAX_DEFORMATION_GRADIENT
    assert checks["visibility_counts"].get("OFV", 0) >= 5  # the AC leaves the view


def test_scene_names_and_splits():
    from softtrack.sim.cli import REAL_SCENE_NAMES
    assert tuple(sorted(rw.REAL_SCENES)) == tuple(sorted(REAL_SCENE_NAMES))
    assert rw.TUNING_SCENES and rw.HELD_OUT_SCENES
    sources = {(s.source.path, s.source.frame) for s in rw.REAL_SCENES.values()}
    assert len(sources) == len(rw.REAL_SCENES)
    # held-out scenes take their instrument from the held-out tools frames (0021-0036)
    assert all(int(rw.REAL_SCENES[n].tools_frame) >= 21 for n in rw.HELD_OUT_SCENES)
    assert all(int(rw.REAL_SCENES[n].tools_frame) <= 20 for n in rw.TUNING_SCENES)


def test_instrument_cutout_drops_the_tissue_band():
    frame = cv2.imread(str(TOOLS / "left" / "0030.jpg"))
    mask = cv2.imread(str(TOOLS / "tool_mask" / "0030.png"), cv2.IMREAD_GRAYSCALE)
    alpha = rw.instrument_cutout(frame, mask)
    kept = alpha >= rw.COVERED_ALPHA
    assert not (kept & (mask == 1)).any()  # never outside the drawn mask
    dropped = (mask == 0) & ~kept
    saturation = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)[..., 1]
    assert 0.15 < dropped.sum() / (mask == 0).sum() < 0.7
    assert np.median(saturation[dropped]) > np.median(saturation[kept]) + 20


def test_simulate_writes_a_scene_the_evaluation_reads(tmp_path):
    out = tmp_path / "scene"
    done = _softtrack("simulate", "real2", "--out", str(out), "--frames", "40", "--quiet")
    assert done.returncode == 0, done.stderr
    assert len(list((out / "left").glob("*.png"))) == 40
    gt = [json.loads(line) for line in (out / "gt.jsonl").read_text().splitlines()]
    assert len(gt) == 40 and gt[0]["visibility"] == "SAV"
    drawn = json.loads((out / "polygon.json").read_text())["polygon"]
    np.testing.assert_allclose(gt[0]["polygon"], rw.resample_polygon(np.array(drawn)), atol=2e-3)
    meta = json.loads((out / "scene.json").read_text())
    assert meta["width"] == 640 and meta["height"] == 512 and meta["split"] == "tuning"
    assert rw.bound_from_scene_dir(out) == pytest.approx(meta["best_homography_bound"], abs=1e-3)
    # a still polygon scored by softtrack evaluate, unchanged
    with open(tmp_path / "still.jsonl", "w") as f:
        for g in gt:
            f.write(json.dumps({"frame": g["frame"], "phase": "tracking", "polygon": drawn,
                                "reliability": None, "tracker_reliability": None, "trackers": 0,
                                "ms": 1.0}) + "\n")
    done = _softtrack("evaluate", str(tmp_path / "still.jsonl"), "--gt", str(out / "gt.jsonl"),
                      "--json")
    assert done.returncode == 0, done.stderr


def _one_error_line(done):
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("softtrack: error: "), done.stderr
    return lines[0]


def test_a_missing_instrument_folder_is_one_line(tmp_path):
    line = _one_error_line(_softtrack("simulate", "real1", "--out", str(tmp_path / "o"),
                                      "--tools", str(tmp_path / "nothing"), "--quiet"))
    assert "instrument folder not found" in line
    assert not (tmp_path / "o").exists()


def test_a_mask_of_the_wrong_size_is_one_line(tmp_path):
    tools = tmp_path / "tools"
    (tools / "left").mkdir(parents=True)
    (tools / "tool_mask").mkdir()
    frame = rw.REAL_SCENES["real2"].tools_frame
    shutil.copy(TOOLS / "left" / f"{frame}.jpg", tools / "left" / f"{frame}.jpg")
    mask = cv2.imread(str(TOOLS / "tool_mask" / f"{frame}.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(tools / "tool_mask" / f"{frame}.png"), cv2.resize(mask, (370, 270)))
    line = _one_error_line(_softtrack("simulate", "real2", "--out", str(tmp_path / "o"),
                                      "--tools", str(tools), "--quiet"))
    assert "370x270" in line and "740x540" in line


def test_options_of_the_other_kind_of_scene_are_refused(tmp_path):
    assert "--bag" in _one_error_line(_softtrack("simulate", "real1", "--out", str(tmp_path / "a"),
                                                 "--bag"))
    assert "--tools" in _one_error_line(_softtrack("simulate", "exp1", "--out", str(tmp_path / "b"),
                                                   "--tools", str(TOOLS)))


def test_texture_score_follows_the_tissue_and_the_still_polygon_does_not():
    from softtrack.evaluation import pingpong
    first = cv2.imread(str(DATA / "davinci_stereo" / "clip" / "left" / "0000.jpg"))
    shift = np.float64([[1, 0, 14.0], [0, 1, -9.0]])
    moved = cv2.warpAffine(first, shift, (first.shape[1], first.shape[0]),
                           borderMode=cv2.BORDER_REFLECT)
    drawn = np.asarray(pingpong.POLYGON, np.float64)
    scores = pingpong.texture_scores(first, moved, drawn, drawn + (14.0, -9.0))
    assert scores["tracked"] > 0.98
    assert scores["still"] < pingpong.MOVED_NCC < scores["tracked"]
    # the default (deformable) motion model claims the drawn outline with its edges split: scored
    # along the outline, as well as the polygon of the drawn vertices
    from softtrack.motion_model import densify
    dense = densify(drawn) + (14.0, -9.0)
    assert len(dense) > len(drawn)
    assert pingpong.texture_scores(first, moved, drawn, dense)["tracked"] > 0.98
    # and a polygon in the wrong place scores as what it covers, below the still polygon
    wrong = pingpong.texture_scores(first, moved, drawn, densify(drawn) + (-40.0, 30.0))["tracked"]
    assert wrong < scores["still"]
    assert pingpong.texture_scores(first, moved, drawn, None)["tracked"] is None
    assert pingpong.pingpong_sequence([1, 2, 3]) == [1, 2, 3, 2, 1]


def test_pingpong_without_the_clip_is_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "softtrack.evaluation.pingpong", "--out",
                           str(tmp_path / "o"), "--clip", str(tmp_path / "none")],
                          capture_output=True, text=True)
    assert "clip folder not found" in _one_error_line(done)


def test_claimed_share_where_the_instrument_covers_less_than_half():
    from softtrack.evaluation.realwarp_suite import low_cover_claimed_pct
    square = [[0, 0], [10, 0], [10, 10]]
    gt = [{"frame": 0, "polygon": square, "instrument_fraction": 0.0, "in_image_fraction": 1.0},
          {"frame": 1, "polygon": square, "instrument_fraction": 0.7, "in_image_fraction": 1.0},
          {"frame": 2, "polygon": square, "instrument_fraction": 0.2, "in_image_fraction": 1.0},
          {"frame": 3, "polygon": None, "instrument_fraction": 0.0, "blackout": True},
          {"frame": 4, "polygon": square, "instrument_fraction": 0.0, "in_image_fraction": 0.3},
          {"frame": 5, "polygon": square, "instrument_fraction": 0.1, "in_image_fraction": 1.0}]
    out = {0: {"polygon": square}, 1: {"polygon": None}, 2: {"polygon": None},
           5: {"polygon": square}}
    assert low_cover_claimed_pct(gt, out) == pytest.approx(100 * 2 / 3)


def test_a_deformation_that_could_fold_is_refused_before_writing():
    steep = replace(rw.REAL_SCENES["real2"], deformation=3.0)
    with pytest.raises(rw.RealWarpError, match="too steep"):
        rw.make_scene("real2", definition=steep)
