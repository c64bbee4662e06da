"""softtrack.scene_motion: the appearance check of an AC predicted from the scene's motion."""
import cv2
import numpy as np

from softtrack import geometry
from softtrack.scene_motion import _smooth, appearance_score, matched_block_fraction


def whole_frame_score(gray, ref_smooth, h, mask, block=16, ncc_min=0.7):
    """The check as first written: the whole frame blurred and warped."""
    warped = cv2.warpPerspective(ref_smooth, h, (gray.shape[1], gray.shape[0]), flags=cv2.INTER_LINEAR,
                                 borderValue=-1.0)
    mask = mask.copy()
    mask[warped < 0] = 0
    return matched_block_fraction(_smooth(gray), warped, mask, block, ncc_min)


def test_the_cropped_check_equals_the_whole_frame_one():
    """On the AC's bounding box only (3x faster at 640x360), with the same score, for ACs inside the
    image, across its borders and partly outside what the reference covers."""
    rng = np.random.default_rng(1)
    scores = []
    for _ in range(60):
        base = cv2.GaussianBlur((rng.random((360, 640)) * 255).astype(np.uint8), (7, 7), 0)
        h = np.array([[1 + rng.normal(0, .03), rng.normal(0, .02), rng.normal(0, 15)],
                      [rng.normal(0, .02), 1 + rng.normal(0, .03), rng.normal(0, 15)],
                      [rng.normal(0, 1e-4), rng.normal(0, 1e-4), 1.0]])
        gray = cv2.warpPerspective(base, h, (640, 360))
        gray = cv2.add(gray, np.clip(rng.random(gray.shape) * rng.uniform(0, 400), 0, 255).astype(np.uint8))
        corner = rng.uniform([-60, -40], [600, 340])
        poly = np.array([[0, 0], [1, 0], [1, 1], [0, 1]]) * rng.uniform(30, 200, 2) + corner
        mask = geometry.polygon_mask(geometry.transform_points(h, poly), gray.shape)
        ref = _smooth(base)
        expected = whole_frame_score(gray, ref, h, mask)
        assert appearance_score(gray, ref, h, mask, 16, 0.7) == expected
        scores.append(expected)
    # the cases span the check's range: a test of 0 == 0 would prove nothing
    assert min(scores) == 0.0 and max(scores) == 1.0
    assert any(0.0 < s < 1.0 for s in scores)


def test_an_empty_mask_scores_zero():
    gray = np.zeros((360, 640), np.uint8)
    assert appearance_score(gray, _smooth(gray), np.eye(3), np.zeros_like(gray), 16, 0.7) == 0.0


def test_a_mask_given_as_a_function_is_computed_only_to_replenish_and_gives_the_same_prediction():
    """The tracker passes the tissue mask as a function: its HSV conversion is then paid only in the
    frames that take new corners, and the predictions are those of the mask itself."""
    from softtrack.config import TrackerConfig
    from softtrack.scene_motion import SceneMotion

    rng = np.random.default_rng(3)
    texture = cv2.GaussianBlur((rng.random((400, 720)) * 255).astype(np.uint8), (0, 0), 2.0)
    frames = [np.ascontiguousarray(texture[20 + k:380 + k, 30 + 2 * k:670 + 2 * k]) for k in range(12)]
    mask = np.zeros((360, 640), np.uint8)
    mask[:, 320:] = 255  # new corners only on the right half
    polygon = np.array([[250, 130], [390, 130], [390, 230], [250, 230]], float)
    cfg = TrackerConfig()
    with_array, with_function = (SceneMotion(frames[0], polygon, cfg) for _ in range(2))
    calls = []

    def mask_function():
        calls.append(1)
        return mask

    for k, f in enumerate(frames[1:], 1):
        if k == 6:  # most corners lost: the next update replenishes
            for s in (with_array, with_function):
                s.points, s.ref_points = s.points[:20], s.ref_points[:20]
        a, b = with_array.update(f, mask), with_function.update(f, mask_function)
        assert a is not None and b is not None
        np.testing.assert_array_equal(a.polygon, b.polygon)
        assert a.score == b.score
        np.testing.assert_array_equal(with_array.points, with_function.points)
    assert len(calls) == 1, "the mask is computed in the replenishing frame only"


def test_the_scene_window_follows_the_view_and_a_jump_after_a_black_out():
    """The scene's corners have their own, smaller LK window (scene_lk_window): with it the
    prediction still follows a steady pan to a fraction of a pixel, and still finds the view after a
    black frame and a jump of 24 px (the pyramid's coarse levels carry it)."""
    from softtrack.config import TrackerConfig
    from softtrack.scene_motion import SceneMotion

    rng = np.random.default_rng(5)
    texture = cv2.GaussianBlur((rng.random((480, 800)) * 255).astype(np.uint8), (0, 0), 2.0)

    def view(dx, dy):  # the camera moved by (dx, dy): the content moves by (-dx, -dy)
        return np.ascontiguousarray(texture[40 + dy:400 + dy, 40 + dx:680 + dx])

    polygon = np.array([[250, 130], [390, 130], [390, 230], [250, 230]], float)
    cfg = TrackerConfig()
    assert cfg.scene_lk_window < cfg.lk_window
    scene = SceneMotion(view(0, 0), polygon, cfg)
    for k in range(1, 9):
        pred = scene.update(view(2 * k, k))
        assert pred is not None and pred.accepted
        np.testing.assert_allclose(pred.polygon, polygon - [2 * k, k], atol=0.5)
    assert scene.update(np.zeros_like(view(0, 0))) is None  # the view is gone for a frame
    pred = scene.update(view(16 + 24, 8 + 12))
    assert pred is not None and pred.accepted
    np.testing.assert_allclose(pred.polygon, polygon - [40, 20], atol=0.5)


def test_all_tiles_at_once_give_the_verdicts_of_one_tile_at_a_time():
    """appearance.matched_tiles (and count_tiles) take every tile in one array operation; the
    verdicts and counts are those of masked_ncc on each tile of the loop they replaced, for tiles
    cut by the image's edge, masks with holes, every block size the checks use."""
    from softtrack.appearance import count_tiles, masked_ncc, matched_tiles

    def tiles_of(mask, block):  # the loop: each tile over the mask's bounding box, 0.6 inside it
        ys, xs = np.nonzero(mask)
        for y in range(ys.min(), ys.max() + 1, block):
            for x in range(xs.min(), xs.max() + 1, block):
                m = mask[y:y + block, x:x + block]
                if np.count_nonzero(m) >= 0.6 * block * block:
                    yield y, x, m

    rng = np.random.default_rng(0)
    for _ in range(400):
        h, w = rng.integers(20, 120, 2)
        a = cv2.GaussianBlur((rng.random((h, w)) * 255).astype(np.float32), (0, 0), 2)
        b = cv2.GaussianBlur((a * rng.uniform(-1, 1) + rng.normal(0, rng.uniform(1, 200), (h, w))).astype(np.float32),
                             (0, 0), 2)
        mask = np.zeros((h, w), np.uint8)
        cv2.circle(mask, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(3, 80)), 255, -1)
        if rng.random() < 0.3:
            mask[rng.random((h, w)) < 0.2] = 0
        block, ncc_min = int(rng.choice([8, 12, 16])), float(rng.uniform(0.2, 0.9))
        tiles = list(tiles_of(mask, block))
        one_at_a_time = sum(masked_ncc(a[y:y + block, x:x + block], b[y:y + block, x:x + block], m) >= ncc_min
                            for y, x, m in tiles)
        assert matched_tiles(a, b, mask, block, ncc_min) == (one_at_a_time, len(tiles))
        assert count_tiles(mask, block) == len(tiles)
