"""No AC is claimed on a frame without usable tissue texture (softtrack.visibility): real frames of
../shared/data as they are (claimed, the white irrigator of davinci_stereo/tools included) and
darkened to near black, blown out to white or behind dense smoke (not claimed); the simulator's
light smoke (claimed) and dense smoke (not); the tracker in both modes."""

import json
import time

import cv2
import numpy as np
import pytest

from softtrack.config import TrackerConfig
from softtrack.geometry import PolygonError, polygon_centroid, polygon_jaccard
from softtrack.synthetic import Motion, blow_out, darken, data_dir, haze, make_sequence
from softtrack.tracker import REINIT, Tracker
from softtrack.visibility import judge_visibility

CONFIG = TrackerConfig()
#: the AC of the tools frames (740x540): tissue that the white irrigator covers 38-53 % of
TOOLS_AC = np.array([[380, 250], [600, 250], [600, 450], [380, 450]], float)


def at_640(img):
    """A frame at the tracker's processing scale of a 1280-wide camera, and that scale."""
    s = 640.0 / img.shape[1]
    return cv2.resize(img, (640, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA), s


def central_ac(w, h):
    return np.array([[0.35 * w, 0.35 * h], [0.65 * w, 0.35 * h], [0.65 * w, 0.65 * h], [0.35 * w, 0.65 * h]])


@pytest.fixture(scope="module")
def real_frames():
    """(name, frame at 640 px wide, AC in its pixels): surgt, every 16th clip frame, every 4th tools
    frame (the irrigator over the AC), every 16th cholec frame."""
    d = data_dir()
    out = []
    paths = [("surgt", p, None) for p in sorted((d / "surgt_stereo" / "left").glob("*.png"))[::3]]
    paths += [("clip", p, None) for p in sorted((d / "davinci_stereo" / "clip" / "left").glob("*.jpg"))[::16]]
    paths += [("tools", p, TOOLS_AC) for p in sorted((d / "davinci_stereo" / "tools" / "left").glob("*.jpg"))[::4]]
    for name, path, ac in paths:
        img = cv2.imread(str(path))
        small, s = at_640(img)
        out.append((f"{name} {path.name}", small, (central_ac(*img.shape[1::-1]) if ac is None else ac) * s))
    cap = cv2.VideoCapture(str(d / "cholec_clip" / "video3.mp4"))
    for i in range(81):
        ok, img = cap.read()
        if ok and i % 16 == 0:
            small, s = at_640(img)
            out.append((f"cholec {i}", small, central_ac(*img.shape[1::-1]) * s))
    return out


@pytest.mark.parametrize("width", [640, 320])
def test_real_frames_and_the_white_irrigator_show_texture(real_frames, width):
    for name, img, ac in real_frames:
        v = judged(img, ac, width)
        assert v.usable, f"{name}: {v.describe()}"
        # well above the bound (visibility_min_fraction 0.3): the irrigator's blocks, colourless, do
        # not count (84-100 % of the tools AC's blocks are usable)
        assert v.ac_fraction is not None and v.ac_fraction >= 0.6, f"{name}: {v}"


def judged(img, ac, width):
    """judge_visibility at ``width`` (640: a 1280-wide camera through the CLI; 320: the ROS pipeline,
    whose rectified image is downsampled by 2 before the tracker halves it)."""
    if width != img.shape[1]:
        s = width / img.shape[1]
        img = cv2.resize(img, (width, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
        ac = ac * s
    return judge_visibility(img, ac, CONFIG)


@pytest.mark.parametrize("width", [640, 320])
@pytest.mark.parametrize("kind, degrade, reason", [
    ("darkened to 5 %", lambda im, rng: darken(im, 0.05, rng), "dark"),
    ("darkened to 10 %", lambda im, rng: darken(im, 0.10, rng), None),
    ("blown out to white", lambda im, rng: blow_out(im, 8.0, rng), "saturated"),
    ("behind dense smoke", lambda im, rng: haze(im, 0.95, rng), "flat"),
])
def test_frames_that_show_nothing_are_refused(real_frames, kind, degrade, reason, width):
    rng = np.random.default_rng(0)
    for name, img, ac in real_frames:
        v = judged(degrade(img, rng), ac, width)
        assert not v.usable, f"{name} {kind}: judged usable ({v})"
        if reason:
            assert v.reason == reason, f"{name} {kind}: {v.describe()}"
        assert "no usable tissue texture" in v.describe()


@pytest.mark.parametrize("width", [640, 320])
@pytest.mark.parametrize("opacity", [0.5, 0.7])
def test_light_smoke_keeps_the_texture(real_frames, opacity, width):
    rng = np.random.default_rng(0)
    for name, img, ac in real_frames:
        v = judged(haze(img, opacity, rng), ac, width)
        assert v.usable, f"{name} behind {opacity:.0%} haze: {v.describe()}"


def test_simulator_light_smoke_is_seen_and_dense_smoke_is_not():
    """exp5's smoke (up to 0.7, with the exposure at 1.35) and the ramps of exp3's are light: the AC
    is visible (truth) and the frames are usable; at exp3's peak (1.9) the AC is totally hidden."""
    from softtrack.sim.scene import Scene
    for name, light, dense in (("exp5", [270, 280, 290, 298, 300, 305], []),
                               ("exp3", [204, 208, 254, 258], [220, 230, 240])):
        scene = Scene(name, seed=0, width=640, height=360)
        try:
            for i in light + dense:
                r = scene.render(i, want_depth=False)
                v = judge_visibility(r.left, r.polygon, CONFIG)
                if i in light:
                    assert r.state.effects.smoke_density > 0.1 and r.visible_fraction == 1.0
                    assert v.usable, f"{name} frame {i} (smoke {r.state.effects.smoke_density:.2f}): {v.describe()}"
                else:
                    assert r.visibility == "TO"
                    assert not v.usable, f"{name} frame {i}: dense smoke judged usable ({v})"
        finally:
            scene.close()


def test_an_ac_of_a_few_blocks_is_judged_by_the_frame_alone(real_frames):
    _, img, _ = real_frames[0]
    dark_corner = img.copy()
    dark_corner[:40, :40] = 0  # a black patch, the AC inside it
    v = judge_visibility(dark_corner, np.array([[10, 10], [20, 10], [20, 20]], float), CONFIG)
    assert v.usable and v.ac_fraction is None
    v = judge_visibility(dark_corner, np.array([[0, 0], [39, 0], [39, 39], [0, 39]], float), CONFIG)
    assert not v.usable and v.reason == "dark" and v.ac_fraction == 0.0


# ---- the tracker ------------------------------------------------------------------------------
#: frames 25-42 (18, as the bag of the issue) show nothing
HIDDEN = range(25, 43)


@pytest.fixture(scope="module")
def pan():
    return make_sequence(60, Motion(pan=(1.5, 0.8)))


def run(frames, polygon, mode, **overrides):
    tracker = Tracker(TrackerConfig.preset(mode, **overrides))
    results, usable = [tracker.init(frames[0], polygon)], [True]
    for f in frames[1:]:
        if mode == "realtime":
            time.sleep(0.02)  # a camera's pace: the worker runs meanwhile
        results.append(tracker.update(f))
        usable.append(tracker.last_visibility.usable)
    tracker.close()
    return results, usable


@pytest.mark.parametrize("mode", ["realtime", "thesis"])
@pytest.mark.parametrize("kind", ["dark", "white", "smoke"])
def test_the_tracker_claims_no_ac_on_frames_that_show_nothing(pan, mode, kind):
    """18 frames darkened to 4 % (the issue's total occlusion), blown out or behind dense smoke: no AC
    in any of them (the thesis preset tracked through all 18 dark ones), and it is found again
    once the tissue shows again."""
    rng = np.random.default_rng(1)
    degrade = {"dark": lambda f: (f * 0.04).astype(np.uint8), "white": lambda f: blow_out(f, 8.0, rng),
               "smoke": lambda f: haze(f, 0.95, rng)}[kind]
    frames = [degrade(f) if i in HIDDEN else f for i, f in enumerate(pan.frames)]
    results, usable = run(frames, pan.polygon, mode)
    assert results[HIDDEN[0] - 1].polygon is not None
    claimed = [i for i in HIDDEN if results[i].polygon is not None]
    assert not claimed, f"{mode}: an AC claimed in hidden frames {claimed}"
    assert all(results[i].phase == REINIT and results[i].reliability is None for i in HIDDEN)
    assert not any(usable[i] for i in HIDDEN) and all(usable[i] for i in range(60) if i not in HIDDEN)
    back = [i for i in range(HIDDEN[-1] + 1, 60) if results[i].polygon is not None]
    assert back, f"{mode}: not found again after the hidden frames"
    if mode == "realtime":  # the drawn shape, brought to where the tissue is
        jaccard = [polygon_jaccard(results[i].polygon, pan.truth[i]) for i in back]
        assert min(jaccard) >= 0.85, f"found again at Jaccard {min(jaccard):.2f}"
    else:  # the thesis's Chan-Vese contour is not the drawn shape, but it sits on the region
        dist = max(np.linalg.norm(polygon_centroid(results[i].polygon) - polygon_centroid(pan.truth[i]))
                   for i in back)
        assert dist < 60, f"found again {dist:.0f} px away"


@pytest.mark.parametrize("mode", ["realtime", "thesis"])
def test_light_smoke_does_not_stop_the_tracker_claiming(pan, mode):
    rng = np.random.default_rng(2)
    frames = [haze(f, 0.5, rng) if i in HIDDEN else f for i, f in enumerate(pan.frames)]
    results, usable = run(frames, pan.polygon, mode)
    assert all(usable), f"fired on frames {[i for i, u in enumerate(usable) if not u]}"
    if mode == "thesis":  # (the realtime preset loses the AC at the sudden haze, by tracking)
        claimed = sum(results[i].polygon is not None for i in HIDDEN)
        assert claimed >= len(HIDDEN) - 2, f"claimed in {claimed} of the {len(HIDDEN)} hazy frames"


def test_an_ac_drawn_on_a_frame_that_shows_nothing_is_refused(pan):
    tracker = Tracker(TrackerConfig.preset("realtime"))
    dark = (pan.frames[0] * 0.04).astype(np.uint8)
    with pytest.raises(PolygonError, match="no usable tissue texture"):
        tracker.init(dark, pan.polygon)
    with pytest.raises(RuntimeError, match="before init"):
        tracker.update(pan.frames[1])
    tracker.close()


def test_the_check_can_be_turned_off_and_is_in_both_presets():
    for mode in ("realtime", "thesis"):
        assert TrackerConfig.preset(mode).visibility_check
    with pytest.raises(ValueError, match="visibility"):
        TrackerConfig(visibility_min_fraction=1.5)
    with pytest.raises(ValueError, match="visibility"):
        TrackerConfig(visibility_blocks_across=4)
    assert json.dumps(TrackerConfig.preset("thesis", visibility_check=False).to_dict())
