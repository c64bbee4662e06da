"""Re-finding the AC after a total occlusion on tissue that deformed and moved meanwhile (issue
#17, item 3), and never claiming it where it is not.

The scene: the real da Vinci frame davinci_stereo/clip/left/0000 under a known smooth non-rigid
warp (Gaussian bumps of displacement, the largest about a third of the AC's radius) plus a pan,
both changing during a 0.5 s blackout. The truth is the drawn polygon, resampled to <= 2 px,
mapped by the exact forward map (the backward field inverted by a fixed-point iteration).

Re-initialization runs synchronously (``mode="thesis"`` with every other parameter the realtime
preset's), so that what is tested is what re-initialization finds in each frame, not how fast the
background worker is on a loaded machine.
"""

import cv2
import numpy as np
import pytest

from softtrack import geometry
from softtrack.config import TrackerConfig
from softtrack.evaluation.metrics import jaccard
from softtrack.features import detect, make_detector
from softtrack.model_buffer import make_template
from softtrack.motion_model import Motion
from softtrack.preprocess import feature_image, preprocess
from softtrack.synthetic import data_dir
from softtrack.tracker import Tracker

#: the issue's GT-free polygon on davinci_stereo/clip frame 0000 (640x512)
POLYGON = np.array([[250, 200], [380, 190], [420, 280], [330, 340], [240, 300]], np.float64)
#: a 0.5 s blackout at 25 fps
BLACKOUT = 13
BEFORE = 8  #: frames tracked before the blackout
AFTER = 10  #: frames after it
#: (centre x, y, sigma, displacement x, y) of the backward displacement's bumps, frame pixels,
#: at full strength: one inside the AC and two on its rim, pulling it out of shape
BUMPS = [(330, 260, 45, 22.0, -14.0), (420, 290, 40, -18.0, 16.0), (250, 210, 40, 16.0, 18.0)]
#: the pan at full strength, px
PAN = (38.0, -22.0)


def source_frame():
    image = cv2.imread(str(data_dir() / "davinci_stereo" / "clip" / "left" / "0000.jpg"), cv2.IMREAD_COLOR)
    assert image is not None
    return image


def displacement(z, strength):
    """The backward field e(z): the tissue seen at z came from z - e(z)."""
    out = np.zeros_like(z, dtype=np.float64)
    for cx, cy, s, dx, dy in BUMPS:
        w = np.exp(-((z[..., 0] - cx) ** 2 + (z[..., 1] - cy) ** 2) / (2.0 * s * s))
        out[..., 0] += strength * dx * w
        out[..., 1] += strength * dy * w
    return out


def render(source, strength, rng):
    """The source deformed (``strength`` 0..1 of BUMPS) and panned (as much of PAN), with noise."""
    h, w = source.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    z = np.stack([xs, ys], axis=-1) - np.array(PAN) * strength  # undo the pan first
    x = z - displacement(z, strength)
    image = cv2.remap(source, x[..., 0].astype(np.float32), x[..., 1].astype(np.float32),
                      cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101).astype(np.float32)
    image += rng.normal(0.0, 1.5, image.shape)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def true_polygon(strength):
    """The drawn polygon, resampled to <= 2 px, under the exact forward map."""
    pts = []
    for a, b in zip(POLYGON, np.roll(POLYGON, -1, axis=0)):
        n = int(np.ceil(np.linalg.norm(b - a) / 2.0))
        pts.append(a + (b - a) * (np.arange(n)[:, None] / n))
    x = np.vstack(pts)
    z = x.copy()
    for _ in range(200):  # z - e(z) = x: a contraction, the field's slope is below 1
        z = x + displacement(z, strength)
    return z + np.array(PAN) * strength


def max_slope(strength):
    """Largest |de/dz| component over the frame: < 1 means the warp does not fold."""
    ys, xs = np.mgrid[0:512:4, 0:640:4].astype(np.float64)
    z = np.stack([xs, ys], axis=-1)
    gx = (displacement(z + [0.5, 0], strength) - displacement(z - [0.5, 0], strength))
    gy = (displacement(z + [0, 0.5], strength) - displacement(z - [0, 0.5], strength))
    return float(max(np.abs(gx).max(), np.abs(gy).max()))


#: a flat instrument-grey box (x0, y0, x1, y1) over about a quarter of the AC after the blackout
INSTRUMENT_BOX = (400, 150, 520, 420)


def make_scene(instrument=None):
    """(frames, truths): BEFORE frames of the source, BLACKOUT black ones while the tissue deforms
    and the camera pans, AFTER frames of the deformed, panned tissue (truth None when black),
    with ``instrument`` (x0, y0, x1, y1) painted over them (the truth is the tissue's AC)."""
    source = source_frame()
    rng = np.random.default_rng(17)
    frames, truths = [], []
    for _ in range(BEFORE):
        frames.append(render(source, 0.0, rng))
        truths.append(true_polygon(0.0))
    for _ in range(BLACKOUT):
        frames.append(np.zeros_like(source))
        truths.append(None)
    for k in range(AFTER):  # still settling: the last tenth of the motion in the frames after
        s = 0.9 + 0.1 * k / (AFTER - 1)
        frame = render(source, s, rng)
        if instrument is not None:
            x0, y0, x1, y1 = instrument
            frame[y0:y1, x0:x1] = (150, 150, 155)
        frames.append(frame)
        truths.append(true_polygon(s))
    return frames, truths


@pytest.fixture(scope="module")
def scene():
    return make_scene()


def synchronous_realtime_config(**changes):
    """The realtime preset's parameters, re-initializing synchronously in each frame."""
    return TrackerConfig.preset("realtime", **changes).replace(mode="thesis")


def best_homography(strength):
    """The resampled drawn polygon moved by the best homography to the truth (least squares,
    point to point), and the truth."""
    drawn, deformed = true_polygon(0.0), true_polygon(strength)
    h, _ = cv2.findHomography(drawn, deformed, 0)
    return geometry.transform_points(h, drawn), deformed


def homography_residual(strength):
    """Largest distance (px) between the truth and its best homography."""
    moved, deformed = best_homography(strength)
    return float(np.linalg.norm(moved - deformed, axis=1).max())


def test_the_ac_is_found_again_after_a_blackout_on_deformed_tissue(scene):
    frames, truths = scene
    # the scene: no homography reaches the truth within the tight re-initialization threshold,
    # and the warp does not fold
    cfg = synchronous_realtime_config()
    assert homography_residual(0.9) > cfg.reinit_ransac_threshold / cfg.scale
    assert max_slope(1.0) < 0.9
    tracker = Tracker(cfg)
    try:
        tracker.init(frames[0], POLYGON)
        results = [tracker.update(f) for f in frames[1:]]
    finally:
        tracker.close()
    results = [None] + results
    size = (frames[0].shape[1], frames[0].shape[0])
    assert all(r.polygon is not None for r in results[1:BEFORE]), "tracking before the blackout"
    assert all(r.polygon is None for r in results[BEFORE:BEFORE + BLACKOUT]), "nothing claimed while black"
    first = BEFORE + BLACKOUT
    claimed = [(i, jaccard(results[i].polygon, truths[i], size)) for i in range(first, len(frames))
               if results[i].polygon is not None]
    assert claimed, "never re-found after the blackout: " + "; ".join(
        o.reason for o in tracker.reinit_history[-3:])
    i, j = claimed[0]
    assert i - first < 5, f"re-found only {i - first} frames after the blackout"
    assert j >= 0.8, f"re-found with Jaccard {j:.3f}"
    # past what any homography of the drawn polygon could reach there (~0.91): the re-found AC
    # follows the deformation, it is not one rigid placement
    bound = jaccard(*best_homography(0.9 + 0.1 * (i - first) / (AFTER - 1)), size)
    assert j > bound, f"re-found with Jaccard {j:.3f}, the best homography reaches {bound:.3f}"
    # and every AC claimed from then on is right, not only the first
    assert min(jj for _, jj in claimed) >= 0.8


def test_the_ac_is_found_again_with_an_instrument_over_a_quarter_of_it():
    frames, truths = make_scene(INSTRUMENT_BOX)
    x0, y0, x1, y1 = INSTRUMENT_BOX
    size = (frames[0].shape[1], frames[0].shape[0])
    ac = geometry.polygon_mask(truths[-1], (size[1], size[0])) > 0
    assert 0.2 < ac[y0:y1, x0:x1].sum() / ac.sum() < 0.3
    tracker = Tracker(synchronous_realtime_config())
    try:
        tracker.init(frames[0], POLYGON)
        results = [None] + [tracker.update(f) for f in frames[1:]]
    finally:
        tracker.close()
    first = BEFORE + BLACKOUT
    claimed = [(i, jaccard(results[i].polygon, truths[i], size)) for i in range(first, len(frames))
               if results[i].polygon is not None]
    assert claimed and claimed[0][0] - first < 5, "not re-found within 5 frames of the blackout"
    assert min(j for _, j in claimed) >= 0.8


def other_tissue_frames(source):
    """Frames that do not show the AC: parts of the same frame away from it (zoomed to the
    frame's size), and frames of other footage."""
    h, w = source.shape[:2]
    x0, y0 = POLYGON.min(axis=0).astype(int)
    x1, y1 = POLYGON.max(axis=0).astype(int)
    parts = [source[:, :x0 - 10], source[:, x1 + 10:], source[y1 + 10:, :], source[:y0 - 10, :]]
    others = [data_dir() / "surgt_stereo" / "left" / "0005.png",
              data_dir() / "davinci_stereo" / "tools" / "left" / "0021.jpg"]
    frames = [cv2.resize(p, (w, h), interpolation=cv2.INTER_CUBIC) for p in parts]
    frames += [cv2.resize(cv2.imread(str(p), cv2.IMREAD_COLOR), (w, h), interpolation=cv2.INTER_AREA)
               for p in others]
    return frames


def test_no_ac_is_claimed_in_frames_that_do_not_show_it(scene):
    frames, _ = scene
    source = source_frame()
    tracker = Tracker(synchronous_realtime_config())
    try:
        tracker.init(frames[0], POLYGON)
        for f in frames[1:BEFORE]:
            tracker.update(f)
        claims = []
        for k, other in enumerate(other_tissue_frames(source)):
            tracker.update(np.zeros_like(source))  # the AC is lost: re-initialization runs
            for _ in range(3):
                r = tracker.update(other)
                if r.polygon is not None:
                    claims.append(k)
    finally:
        tracker.close()
    assert not claims, f"an AC was claimed in frames without it: {claims}"


def test_a_wrong_placement_does_not_pass_the_appearance_check(scene):
    """The appearance check is what gates a deformed re-find: the template's matches forced to
    a similarity that puts the AC where it is not (elsewhere in the frame, or on other tissue)
    are refused, whereas the true AC scores high."""
    from softtrack.appearance import agreement
    from softtrack.reinit import refind_deformed

    frames, truths = scene
    cfg = TrackerConfig()
    p0 = preprocess(frames[0], cfg)
    poly = POLYGON * cfg.scale
    features = detect(make_detector(cfg), feature_image(p0, cfg), geometry.polygon_mask(poly, p0.gray.shape))
    template = make_template(features, poly, 0, "surgeon", cfg, gray=p0.gray)
    claim = max(cfg.refind_min_blocks, cfg.reliability_accept)
    # the true place (undeformed frame): the check passes
    assert agreement(template.patch, template.patch.to_patch(poly), Motion(np.eye(3), None), p0.gray,
                     cfg.refind_block, cfg.refind_block_ncc).score >= claim
    rng = np.random.default_rng(3)
    source = source_frame()
    targets = [preprocess(frames[-1], cfg)] + [preprocess(f, cfg) for f in other_tissue_frames(source)]
    centre, size = poly.mean(axis=0), np.sqrt(geometry.polygon_area(poly))
    truth_centre = truths[-1].mean(axis=0) * cfg.scale
    tried = 0
    for trial in range(40):
        target = targets[trial % len(targets)]
        w, h = target.size
        while True:
            where = rng.uniform([0.6 * size, 0.6 * size], [w - 0.6 * size, h - 0.6 * size])
            if trial % len(targets) or np.linalg.norm(where - truth_centre) > 1.2 * size:
                break
        a, s = rng.uniform(-np.pi, np.pi), rng.uniform(0.8, 1.25)
        rot = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        src = template.features.points[:20]
        dst = (src - centre) @ rot.T + where + rng.normal(0.0, 1.0, src.shape)
        found, _ = refind_deformed(template, src, dst, target, cfg)
        assert found is None or found.score < claim, f"trial {trial}: a wrong AC scored {found.score:.2f}"
        h_wrong = np.eye(3)
        h_wrong[:2, :2], h_wrong[:2, 2] = rot, where - rot @ centre
        score = agreement(template.patch, template.patch.to_patch(poly), Motion(h_wrong, None), target.gray,
                          cfg.refind_block, cfg.refind_block_ncc).score
        assert score < claim, f"trial {trial}: a wrong placement scored {score:.2f}"
        tried += 1
    assert tried == 40


def test_a_template_keeps_the_acs_appearance_around_it():
    """A template made with its frame's image keeps a copy of the image around the AC (with room
    for the alignment's windows); one made without it has none."""
    from softtrack.model_buffer import crop_patch

    cfg = TrackerConfig()
    p0 = preprocess(source_frame(), cfg)
    poly = POLYGON * cfg.scale
    features = detect(make_detector(cfg), feature_image(p0, cfg), geometry.polygon_mask(poly, p0.gray.shape))
    template = make_template(features, poly, 0, "surgeon", cfg, gray=p0.gray)
    patch = template.patch
    inside = patch.to_patch(poly)
    ph, pw = patch.gray.shape
    assert inside.min() >= cfg.lk_window and (inside[:, 0].max() <= pw - cfg.lk_window) and (
        inside[:, 1].max() <= ph - cfg.lk_window)
    x0, y0 = patch.origin.astype(int)
    assert np.array_equal(patch.gray, p0.gray[y0:y0 + ph, x0:x0 + pw])
    p0.gray[:] = 0  # a copy: the frame's buffer may be reused
    assert patch.gray.any()
    assert make_template(features, poly, 0, "surgeon", cfg).patch is None
    # an AC at the image's corner: the crop stays inside the image
    corner = crop_patch(p0.gray, np.array([[0.0, 0.0], [30.0, 0.0], [0.0, 30.0]]), cfg.lk_window)
    assert corner is not None and tuple(corner.origin) == (0.0, 0.0)
