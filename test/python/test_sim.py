"""Tests of the synthetic scene simulator (softtrack simulate): ground truth against the renderer,
stereo geometry, determinism, scenario effects, the bag, and bad input."""

import glob
import json
import os

import cv2
import numpy as np
import pytest

from softtrack.cli import main
from softtrack.sim.scene import Scene

SMALL = dict(width=320, height=180)
MEDIUM = dict(width=640, height=360)


def polygon_mask(polygon, shape):
    mask = np.zeros(shape, np.uint8)
    pts = np.round(np.asarray(polygon) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def green_region(image):
    """Pixels of the AC painted pure green (tissue is red/yellow/purple: G < R there)."""
    b, g, r = (image[..., k].astype(int) for k in range(3))
    mask = ((g - r > 15) & (g - b > 15)).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(mask)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)  # specular glints leave holes
    return filled.astype(bool)


def jaccard(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


@pytest.mark.parametrize("name", ["exp1", "exp2", "exp4"])
def test_painted_ac_matches_gt_polygon(name):
    scene = Scene(name, seed=3, frames=30, threads=1, **MEDIUM)
    painted = scene.painted_texture()
    checked = 0
    for i in range(0, 30, 4):
        r = scene.render(i, texture=painted, effects=False)
        seen = green_region(r.left)
        if r.visibility == "SAV":
            gt = polygon_mask(r.polygon, seen.shape)
            assert jaccard(seen, gt) >= 0.95, (name, i, jaccard(seen, gt))
            checked += 1
        elif r.visibility == "PO":
            # What is visible of the AC lies inside the GT polygon (which includes hidden parts).
            gt = polygon_mask(r.polygon, seen.shape)
            assert (seen & gt).sum() >= 0.95 * seen.sum()
    assert checked >= 3


def test_gt_polygon_frame0_is_the_drawn_polygon_and_ac_size():
    scene = Scene("exp2", seed=5, frames=10, threads=1, **MEDIUM)
    r = scene.render(0)
    assert r.visibility == "SAV"
    width = np.ptp(r.polygon[:, 0]) / 640
    assert 0.10 <= width <= 0.25
    # The 3D boundary projects to the GT polygon with the calibrated intrinsics.
    f, cx, cy = scene.rig.focal_px, scene.rig.cx, scene.rig.cy
    p = r.ac_boundary_cam_mm
    proj = np.column_stack([f * p[:, 0] / p[:, 2] + cx, f * p[:, 1] / p[:, 2] + cy])
    np.testing.assert_allclose(proj, r.polygon, atol=1e-6)


def test_depth_agrees_with_renderer_correspondence():
    """Left pixel (x, y) at depth Z sees the same tissue as right pixel (x - f B / Z, y)."""
    scene = Scene("exp4", seed=2, frames=40, threads=1, **MEDIUM)
    rig, renderer = scene.rig, scene.renderer
    rng = np.random.default_rng(0)
    for i in (0, 12, 25):
        r = scene.render(i)
        left, right = r.views
        px = np.round(np.column_stack([rng.uniform(60, 580, 300), rng.uniform(40, 320, 300)]))
        node = np.round(renderer.node_index(px)).astype(int)
        px = px[~left.instrument[node[:, 1], node[:, 0]]]  # tissue pixels only
        z = r.depth_mm[px[:, 1].astype(int), px[:, 0].astype(int)]
        disparity = rig.focal_px * rig.baseline_mm / z
        uv_left = renderer.sample_nodes(left.uv, px)
        uv_right = renderer.sample_nodes(right.uv, px - np.column_stack([disparity, 0 * disparity]))
        err_px = np.linalg.norm(uv_left - uv_right, axis=1) / (z / rig.focal_px)
        assert len(err_px) > 200
        assert np.percentile(err_px, 95) < 0.05 and err_px.max() < 0.2, err_px.max()


def test_depth_agrees_with_block_matching():
    """Disparity measured on the rendered images equals f B / Z from the GT depth."""
    scene = Scene("exp1", seed=4, frames=20, threads=1, **MEDIUM)
    rig = scene.rig
    r = scene.render(0)
    left = cv2.cvtColor(r.left, cv2.COLOR_BGR2GRAY).astype(np.float32)
    right = cv2.cvtColor(r.right, cv2.COLOR_BGR2GRAY).astype(np.float32)
    errors = []
    for y in range(60, 300, 40):
        for x in range(120, 560, 40):
            if r.left[y - 8:y + 9, x - 8:x + 9].max() >= 250:
                continue  # specular highlights differ between the views
            expected = rig.focal_px * rig.baseline_mm / r.depth_mm[y, x]
            patch = left[y - 8:y + 9, x - 8:x + 9]
            x0 = int(x - expected) - 6
            strip = right[y - 8:y + 9, x0 - 8:x0 + 13 + 8]
            score = cv2.matchTemplate(strip, patch, cv2.TM_CCOEFF_NORMED)[0]
            k = int(np.argmax(score))
            if score[k] < 0.8 or k == 0 or k == len(score) - 1:
                continue
            offset = 0.5 * (score[k - 1] - score[k + 1]) / (score[k - 1] - 2 * score[k] + score[k + 1])
            errors.append(x - (x0 + k + offset) - expected)
    assert len(errors) >= 40
    errors = np.abs(errors)
    assert np.median(errors) < 0.15 and np.percentile(errors, 90) < 0.4, errors


def test_same_seed_same_frames_different_seed_different(tmp_path):
    outs = []
    for k, seed in enumerate((7, 7, 8)):
        out = tmp_path / f"s{k}"
        assert main(["simulate", "exp5", "--out", str(out), "--seed", str(seed), "--frames", "3",
                     "--size", "320x180", "--quiet"]) == 0
        outs.append(out)
    for sub in ("left", "right", "depth"):
        for name in ("000000.png", "000002.png"):
            a, b, c = ((o / sub / name).read_bytes() for o in outs)
            assert a == b
            assert a != c
    assert (outs[0] / "gt.jsonl").read_text() == (outs[1] / "gt.jsonl").read_text()


def labels(name, frames=80, seed=0):
    scene = Scene(name, seed=seed, frames=frames, threads=1, **SMALL)
    return scene, [scene.render(i, want_depth=False) for i in range(frames)]


def runs(flags):
    """Number of separate runs of True in a boolean sequence."""
    flags = np.asarray(flags, int)
    return int(np.sum(np.diff(np.concatenate([[0], flags])) == 1))


def test_exp1_camera_rotation_and_zoom_keep_ac_in_view():
    scene, res = labels("exp1")
    assert all(r.visibility == "SAV" for r in res)
    p0 = res[0].polygon - res[0].polygon.mean(0)
    angles, scales = [], []
    for r in res:
        p = r.polygon - r.polygon.mean(0)
        angles.append(np.degrees(np.arctan2(np.cross(p0[0], p[0]), p0[0] @ p[0])))
        scales.append(np.sqrt((p ** 2).sum() / (p0 ** 2).sum()))
    assert max(angles) > 30 and min(angles) < -25  # rolled both ways
    assert max(scales) > 1.3 and min(scales) < 0.75  # zoomed in and out


def test_exp2_partial_occlusion_and_indentation():
    scene, res = labels("exp2")
    vis = [r.visibility for r in res]
    assert "PO" in vis and "SAV" in vis and "TO" not in vis and "OFV" not in vis
    assert all(r.tip_cam_mm is not None for r in res)
    # The instrument indents and lifts the tissue: the AC's 3D shape changes non-rigidly.
    assert max(nonrigid_residual(res[0], r) for r in res) > 0.5


def nonrigid_residual(r0, r):
    """RMS distance (mm) of the AC's 3D points from the best rigid motion of frame r0's."""
    a = np.vstack([r0.ac_boundary_cam_mm, r0.ac_interior_cam_mm])
    b = np.vstack([r.ac_boundary_cam_mm, r.ac_interior_cam_mm])
    a0, b0 = a - a.mean(0), b - b.mean(0)
    u, _, vt = np.linalg.svd(a0.T @ b0)
    d = np.sign(np.linalg.det(u @ vt))
    R = u @ np.diag([1, 1, d]) @ vt
    return float(np.sqrt(((a0 @ R - b0) ** 2).sum(1).mean()))


def test_exp3_total_occlusions_have_null_polygons():
    scene, res = labels("exp3")
    to = [r.visibility == "TO" for r in res]
    assert runs(to) >= 3  # instrument at the lens twice, dense smoke once
    assert all(r.polygon is None for r in res if r.visibility == "TO")
    assert all(r.polygon is not None for r in res if r.visibility in ("SAV", "PO"))
    assert res[-1].visibility in ("SAV", "PO")


def test_exp4_severe_deformation():
    scene, res = labels("exp4")
    assert max(nonrigid_residual(res[0], r) for r in res) > 2.0
    assert "TO" not in [r.visibility for r in res]


def test_exp5_out_of_view_periods_and_effects():
    scene, res = labels("exp5", frames=100)
    ofv = [r.visibility == "OFV" for r in res]
    assert runs(ofv) == 2
    assert all(r.polygon is None for r in res if r.visibility == "OFV")
    assert {"SAV", "PO"} <= {r.visibility for r in res}
    fx = [r.state.effects for r in res]
    assert max(f.smoke_density for f in fx) > 0.3
    exposures = [f.exposure for f in fx]
    assert max(exposures) / min(exposures) > 1.5
    assert max(np.hypot(*f.blur_px) for f in fx) > 3.0


def test_cli_output_files(tmp_path):
    out = tmp_path / "scene"
    assert main(["simulate", "exp2", "--out", str(out), "--frames", "4", "--size", "320x180",
                 "--quiet"]) == 0
    assert sorted(os.listdir(out / "left")) == [f"{i:06d}.png" for i in range(4)]
    assert len(glob.glob(str(out / "right" / "*.png"))) == 4
    depth = cv2.imread(str(out / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (180, 320)
    assert 40 < np.median(depth) * 0.01 < 150  # mm
    gt = [json.loads(line) for line in (out / "gt.jsonl").read_text().splitlines()]
    assert [g["frame"] for g in gt] == [0, 1, 2, 3]
    poly = json.loads((out / "polygon.json").read_text())
    np.testing.assert_allclose(poly["polygon"], gt[0]["polygon"], atol=1e-3)
    scene = json.loads((out / "scene.json").read_text())
    assert scene["fps"] == 25 and scene["scenario"] == "exp2" and scene["seed"] == 0
    assert abs(scene["baseline_m"] - 0.0045) < 1e-9
    pts = [json.loads(line) for line in (out / "ac_points.jsonl").read_text().splitlines()]
    assert len(pts) == 4 and len(pts[0]["boundary"]) == len(gt[0]["polygon"])
    assert 0.04 < np.mean(np.array(pts[0]["boundary"])[:, 2]) < 0.15  # metres
    # The files hold what the renderer computed, in the documented units.
    r0 = Scene("exp2", seed=0, frames=4, threads=1, **SMALL).render(0)
    assert np.abs(depth * 0.01 - r0.depth_mm).max() <= 0.0051
    np.testing.assert_allclose(np.array(pts[0]["boundary"]) * 1000.0, r0.ac_boundary_cam_mm, atol=1e-3)
    np.testing.assert_allclose(poly["polygon"], r0.polygon, atol=1e-3)
    np.testing.assert_array_equal(cv2.imread(str(out / "left" / "000000.png")), r0.left)
    right = (out / "right.yaml").read_text()
    assert "distortion_model: plumb_bob" in right
    assert "data: [250.0, 0.0, 159.5, -1.125," in right  # P[0][3] = -fx * B (metres)


def test_bag_has_dvrk_topics(tmp_path):
    rosbag = pytest.importorskip("rosbag")
    out = tmp_path / "bagscene"
    assert main(["simulate", "exp2", "--out", str(out), "--frames", "3", "--size", "320x180",
                 "--bag", "--quiet"]) == 0
    with rosbag.Bag(str(out / "scene.bag")) as bag:
        info = bag.get_type_and_topic_info().topics
        expected = {"/jhu_daVinci/left/image_raw": "sensor_msgs/Image",
                    "/jhu_daVinci/right/image_raw": "sensor_msgs/Image",
                    "/jhu_daVinci/left/camera_info": "sensor_msgs/CameraInfo",
                    "/jhu_daVinci/right/camera_info": "sensor_msgs/CameraInfo",
                    "/softtrack_gt/polygon": "geometry_msgs/PolygonStamped",
                    "/softtrack_gt/visibility": "std_msgs/String",
                    "/tf": "tf2_msgs/TFMessage"}
        for topic, msg_type in expected.items():
            assert info[topic].msg_type == msg_type
            assert info[topic].message_count == 3
        lefts = [m for _, m, _ in bag.read_messages(topics=["/jhu_daVinci/left/image_raw"])]
        rights = [m for _, m, _ in bag.read_messages(topics=["/jhu_daVinci/right/image_raw"])]
        infos = [m for _, m, _ in bag.read_messages(topics=["/jhu_daVinci/right/camera_info"])]
        tfs = [m for _, m, _ in bag.read_messages(topics=["/tf"])]
    assert lefts[0].encoding == "bgr8" and lefts[0].header.frame_id == "/jhu_daVinci_left"
    dt = (rights[0].header.stamp - lefts[0].header.stamp).to_sec()
    assert 0.001 < dt < 0.02
    img = np.frombuffer(lefts[0].data, np.uint8).reshape(180, 320, 3)
    np.testing.assert_array_equal(img, cv2.imread(str(out / "left" / "000000.png")))
    assert abs(infos[0].P[3] + 250.0 * 0.0045) < 1e-9
    tf = tfs[0].transforms[0]
    assert tf.header.frame_id == "jhu_daVinci_left" and tf.child_frame_id == "psm1_tool_tip"


@pytest.mark.parametrize("args, message", [
    (["exp9"], "unknown scenario"),
    (["exp1", "--frames", "0"], "--frames must be >= 1"),
    (["exp1", "--frames", "-4"], "--frames must be >= 1"),
    (["exp1", "--frames", "many"], "--frames must be an integer"),
    (["exp1", "--size", "321x180"], "--size"),
])
def test_bad_input_one_line_exit_2(tmp_path, capsys, args, message):
    rc = main(["simulate", *args, "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("softtrack: error:") and message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_unwritable_out_one_line_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    rc = main(["simulate", "exp1", "--frames", "2", "--out", str(blocker / "out")])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("softtrack: error: cannot write") and err.count("\n") == 1


def test_existing_scene_needs_force(tmp_path, capsys):
    out = tmp_path / "s"
    common = ["simulate", "exp1", "--frames", "2", "--size", "320x180", "--quiet", "--out", str(out)]
    assert main(common) == 0
    assert main(common) == 2
    assert "--force" in capsys.readouterr().err
    assert main(common + ["--force", "--frames", "1"]) == 0
    assert sorted(os.listdir(out / "left")) == ["000000.png"]
