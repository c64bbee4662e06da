"""The AC motion model (softtrack.motion_model): real tissue under a known non-rigid warp, folds
refused, the homography model as before."""

import importlib.util
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from softtrack import geometry, motion_model
from softtrack.config import THESIS_OVERRIDES, TrackerConfig
from softtrack.synthetic import tissue_image

TOOL = Path(__file__).resolve().parents[2] / "tools" / "eval_motion_model.py"


def _eval_tool():
    spec = importlib.util.spec_from_file_location("eval_motion_model", TOOL)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def warped_scene():
    """50 frames 1280x720 of a real in-vivo frame under a pan/rotation/zoom plus breathing bumps
    and a grasp-and-drag around the AC; the truth is the drawn polygon under the forward map."""
    tool = _eval_tool()
    scene = tool.make_scene(tissue_image(), n_frames=50, strength=3.0, seed=0)
    return tool, scene


def test_deformable_model_follows_real_tissue_where_a_homography_cannot(warped_scene):
    tool, scene = warped_scene
    bound = tool.best_homography_bound(scene)
    assert bound < 0.96, f"the warp is hardly non-rigid (best-homography bound {bound:.3f})"
    # the models compared on the same trackers: filling tissue without trackers (fill_empty,
    # tested on its own) lifts the homography too, from 0.878 to 0.904 here (tps: 0.974 either way),
    # and so do the trackers around the AC (surround_width: 0.905)
    own = dict(fill_empty_radius=0.0, surround_width=0.0)
    deformable = TrackerConfig(**own)
    assert TrackerConfig().motion_model in motion_model.DEFORMABLE_MODELS
    j_def, claimed_def, _ = tool.track(scene, deformable)
    j_hom, claimed_hom, _ = tool.track(scene, TrackerConfig(motion_model="homography", **own))
    assert claimed_def == 1.0 and claimed_hom == 1.0
    assert j_def >= 0.9, f"deformable mean Jaccard {j_def:.3f}"
    assert j_hom < 0.9, f"homography mean Jaccard {j_hom:.3f}: the scene does not tell them apart"
    assert j_def > bound, f"deformable {j_def:.3f} not past the best homography {bound:.3f}"


def _grid(nx=15, ny=10, step=10.0, origin=(100.0, 80.0)):
    gx, gy = np.meshgrid(np.arange(nx) * step + origin[0], np.arange(ny) * step + origin[1])
    return np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)


def _box(points, margin=5.0):
    lo, hi = points.min(axis=0) - margin, points.max(axis=0) + margin
    return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])


def _ridge(points, amplitude, sigma, centre_x):
    """Displacement along x by a Gaussian ridge across the points: slope ~0.6 amplitude/sigma."""
    d = np.zeros_like(points)
    d[:, 0] = amplitude * np.exp(-((points[:, 0] - centre_x) ** 2) / (2 * sigma ** 2))
    return d


@pytest.mark.parametrize("model", motion_model.DEFORMABLE_MODELS)
def test_a_smooth_deformation_is_followed_and_claimed(model):
    ref = _grid()
    cur = ref + _ridge(ref, 20.0, 40.0, 170.0) + np.float32([3.0, -2.0])
    poly = _box(ref)
    m = motion_model.fit(ref, cur, TrackerConfig(motion_model=model))
    moved = m.move_polygon(poly)
    assert m.deformable and len(moved) > len(poly)  # edges split so that they can bend
    assert m.inliers.all() and motion_model.is_fold_free(m, poly, moved)
    # within LK's precision of every tracker, with the default smoothing
    assert np.abs(m.apply(ref) - cur).max() < 2.5
    # where a homography cannot follow the ridge
    assert np.abs(geometry.transform_points(m.h, ref) - cur).max() > 4.0


@pytest.mark.parametrize("model", motion_model.DEFORMABLE_MODELS)
def test_a_folding_fit_is_refused(model):
    """Trackers that drag one strip of the AC across its neighbour (slope > 1): with thresholds so
    loose that they all vote, the field folds, and the check refuses it."""
    ref = _grid()
    cur = ref + _ridge(ref, 45.0, 12.0, 170.0)
    poly = _box(ref)
    cfg = TrackerConfig(motion_model=model, ransac_threshold=60.0, deform_max_residual=1.0,
                        deform_stiffness=0.01)
    m = motion_model.fit(ref, cur, cfg)
    assert m.deformable and m.inliers.all()
    assert not motion_model.is_fold_free(m, poly, m.move_polygon(poly))


def test_outlier_tracks_do_not_vote_on_the_field():
    """A few trackers thrown off (an instrument, a slip) disagree with their neighbours and are
    left out: the AC keeps the tissue's motion."""
    ref = _grid()
    cur = ref + _ridge(ref, 8.0, 40.0, 170.0)
    truth_poly = motion_model.fit(ref, cur, TrackerConfig(motion_model="mls")).move_polygon(_box(ref))
    bad = np.zeros(len(ref), bool)
    bad[[3, 17, 40, 41, 77, 120]] = True
    thrown = cur.copy()
    # 15-17 px: within deform_max_residual, so only their disagreement gives them away
    thrown[bad] += np.float32([[12, -9], [-14, 7], [10, 12], [11, 11], [-12, -12], [15, 0]])
    for model in motion_model.DEFORMABLE_MODELS:
        m = motion_model.fit(ref, thrown, TrackerConfig(motion_model=model))
        assert not m.inliers[bad].any()
        moved = m.move_polygon(_box(ref))
        assert geometry.polygon_jaccard(moved, truth_poly) > 0.97


def test_inverse_map_gives_replenished_trackers_their_reference_positions():
    ref = _grid()
    cur = ref + _ridge(ref, 12.0, 40.0, 170.0)
    for model in motion_model.DEFORMABLE_MODELS:
        m = motion_model.fit(ref, cur, TrackerConfig(motion_model=model))
        x = ref + np.float32([4.0, 3.0])  # points between the trackers
        np.testing.assert_allclose(m.inverse(m.apply(x)), x, atol=0.05)


def test_homography_model_is_the_ransac_homography():
    rng = np.random.default_rng(0)
    ref = _grid()
    h_true = np.array([[1.02, 0.05, 3.0], [-0.04, 0.98, -2.0], [1e-5, 2e-5, 1.0]])
    cur = geometry.transform_points(h_true, ref).astype(np.float32) + rng.normal(0, 0.3, ref.shape).astype(np.float32)
    cur[:10] += 40.0
    cfg = TrackerConfig(motion_model="homography")
    cv2.setRNGSeed(1)
    m = motion_model.fit(ref, cur, cfg)
    cv2.setRNGSeed(1)
    h, _ = cv2.findHomography(ref, cur, cv2.RANSAC, cfg.ransac_threshold)
    np.testing.assert_array_equal(m.h, h)
    poly = _box(ref)
    np.testing.assert_array_equal(m.move_polygon(poly), geometry.transform_points(h, poly))
    assert not m.deformable and not m.inliers[:10].any()


def test_is_simple_agrees_with_the_drawn_polygon_check():
    rng = np.random.default_rng(3)
    bow_tie = np.array([[0, 0], [10, 10], [10, 0], [0, 10]], float)
    assert not motion_model.is_simple(bow_tie)
    assert motion_model.is_simple(bow_tie[[0, 2, 1, 3]])
    for _ in range(200):
        poly = rng.uniform(0, 100, (int(rng.integers(4, 9)), 2))
        assert motion_model.is_simple(poly) == (not geometry.is_self_intersecting(poly))


def test_nearest_others_are_the_brute_force_neighbours_and_never_the_point_itself():
    """The k-d tree neighbours the local-consistency vote uses are those of the full distance
    matrix, also where trackers share a place (a replenished tracker on a live one's pixel)."""
    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 300, (230, 2))
    pts[[10, 11, 12]] = pts[10]  # three at one place
    pts[40] = pts[41]
    idx, dist = motion_model.nearest_others(pts, 8)
    d2 = ((pts[:, None, :] - pts[None, :, :]) ** 2).sum(axis=2)
    np.fill_diagonal(d2, np.inf)
    brute = np.sqrt(np.sort(d2, axis=1)[:, :8])
    np.testing.assert_allclose(dist, brute, atol=1e-9)
    assert not (idx == np.arange(len(pts))[:, None]).any()
    assert np.all(np.diff(dist, axis=1) >= 0)
    assert {11, 12} <= set(idx[10][:2]) and idx[40][0] == 41 and dist[40][0] == 0


def test_densify_keeps_the_drawn_vertices_and_bounds_their_number():
    poly = np.array([[0, 0], [300, 0], [300, 200], [0, 200]], float)
    dense = motion_model.densify(poly)
    assert 4 < len(dense) <= 96
    assert all(any(np.allclose(v, d) for d in dense) for v in poly)
    assert geometry.polygon_jaccard(dense, poly) > 0.999
    many = np.stack([np.cos(np.linspace(0, 6.2, 200)), np.sin(np.linspace(0, 6.2, 200))], 1) * 50
    assert len(motion_model.densify(many)) == 200


def test_motion_model_parameter_is_checked_and_thesis_keeps_the_homography():
    with pytest.raises(ValueError, match="motion_model"):
        TrackerConfig(motion_model="spline")
    with pytest.raises(ValueError, match="deform_max_residual"):
        TrackerConfig(deform_max_residual=0.0)
    assert THESIS_OVERRIDES["motion_model"] == "homography"
    assert TrackerConfig.preset("thesis").motion_model == "homography"


REAL1_FRAME210 = Path(__file__).resolve().parent / "data" / "real1_frame210_trackers.json"


def test_the_frame_befores_homography_keeps_ransac_from_jumping_to_another_subset():
    """Real trackers (real1 frame 210, data/real1_frame210_trackers.json): they moved 0.2 px from
    the frame before, yet RANSAC's homography fits a smaller, projective subset, and the
    deformable fit on it claimed the AC at 1.3x its area (J 0.90 -> 0.67). With the frame
    before's homography as a competing prior the AC keeps its size."""
    import json
    d = json.loads(REAL1_FRAME210.read_text())
    ref, before, cur = (np.array(d[k], np.float32) for k in ("ref_points", "points_before", "points"))
    poly, previous = np.array(d["ref_polygon"]), np.array(d["previous_h"])
    assert np.median(np.linalg.norm(cur - before, axis=1)) < 0.5  # the tissue hardly moved
    cfg = TrackerConfig()
    assert cfg.ransac_keep_previous
    area_before = geometry.polygon_area(motion_model.fit(ref, before, cfg).move_polygon(poly))

    def area_ratio(config, prior):
        m = motion_model.fit(ref, cur, config, previous=prior)
        return geometry.polygon_area(m.move_polygon(poly)) / area_before

    without = area_ratio(cfg.replace(ransac_keep_previous=False), previous)
    assert without > 1.2, f"RANSAC alone gives {without:.2f}x here: the fixture no longer shows the jump"
    assert area_ratio(cfg, None) == pytest.approx(without)  # no previous homography: RANSAC's
    assert area_ratio(cfg, previous) == pytest.approx(1.0, abs=0.03)


def test_the_better_prior_is_the_one_more_trackers_agree_with():
    ref = _grid()
    h_true = np.array([[1.02, 0.05, 3.0], [-0.04, 0.98, -2.0], [1e-5, 2e-5, 1.0]])
    cur = geometry.transform_points(h_true, ref).astype(np.float32)
    cur[:40] += 30.0  # a locally rigid part of 40 trackers that moved elsewhere
    h_part = np.array([[1.02, 0.05, 33.0], [-0.04, 0.98, 28.0], [1e-5, 2e-5, 1.0]])
    part = np.zeros(len(ref), bool)
    part[:40] = True
    # RANSAC settled on the smaller part: the previous frame's motion, which more agree with, wins
    h, inliers = motion_model.better_prior(ref, cur, h_part, part, h_true, 6.0)
    np.testing.assert_array_equal(h, h_true)
    assert inliers.sum() == len(ref) - 40 and not inliers[:40].any()
    # RANSAC's has more: it stays; so it does when the previous one is not a homography
    h, inliers = motion_model.better_prior(ref, cur, h_true, ~part, h_part, 6.0)
    np.testing.assert_array_equal(h, h_true)
    for bad in (np.full((3, 3), np.nan), np.eye(2)):
        h, inliers = motion_model.better_prior(ref, cur, h_part, part, bad, 6.0)
        np.testing.assert_array_equal(h, h_part)
        np.testing.assert_array_equal(inliers, part)


def test_thesis_mode_keeps_ransacs_homography_alone():
    assert THESIS_OVERRIDES["ransac_keep_previous"] is False
    ref = _grid()
    cur = ref + np.float32([2.0, -1.0])
    cfg = TrackerConfig.preset("thesis")
    cv2.setRNGSeed(1)
    m = motion_model.fit(ref, cur, cfg, previous=np.diag([1.5, 1.5, 1.0]))
    cv2.setRNGSeed(1)
    h, _ = cv2.findHomography(ref, cur, cv2.RANSAC, cfg.ransac_threshold)
    np.testing.assert_array_equal(m.h, h)
