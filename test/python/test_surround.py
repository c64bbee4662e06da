"""Trackers on the tissue around the AC (``surround_width``, softtrack.track.surround_points): they
carry the AC's motion where an instrument covers its own trackers.

On a real da Vinci frame the ring's corners lie outside the AC, within the ring, and off the
instruments; on the real-texture scene real2 (tuning), tracked through `softtrack track` as a user
runs it, the AC stays claimed, and right, under the irrigator that covers 30-61 % of it for 70
frames, where without the ring it is lost there; and it is not claimed once it has left the view.
"""

import cv2
import numpy as np
import pytest

from softtrack import geometry
from softtrack.config import TrackerConfig
from softtrack.instruments import grow, instrument_masks, on_mask
from softtrack.preprocess import preprocess
from softtrack.synthetic import data_dir
from softtrack.track import surround_points
from conftest import track_scene, write_scene

CFG = TrackerConfig()


@pytest.fixture(scope="module")
def real2_under_the_instrument(tmp_path_factory):
    """real2's frames 0-239 as `softtrack simulate real2` renders them (conftest.write_scene). The
    irrigator covers the AC from frame 37 to 111, the blackout is 178-190, and the AC leaves the
    view over frames 228-232."""
    return write_scene("real2", 240, tmp_path_factory.mktemp("real2"))


def test_the_ac_stays_claimed_and_right_under_the_instrument(real2_under_the_instrument):
    """Measured (tools/loss_reasons.py, 24 Dec): without the ring the AC is lost at frame 40
    (41 % covered) and not claimed again until 112; with it, it is claimed there at J >= 0.75.
    Before the AC had to be half in view (min_in_view), the ring kept it claimed as it left the
    view, at J 0.47 with a tenth of it in view and on frame 232, wholly outside."""
    _, truths = real2_under_the_instrument
    covered = [i for i, t in enumerate(truths) if 0.2 <= t.instrument_fraction < 0.5 and not t.blackout]
    assert len(covered) >= 40, "the scene no longer puts the instrument over the AC"
    without = track_scene(real2_under_the_instrument, "surround_width=0", "min_visible_fraction=0.35")
    with_ring = track_scene(real2_under_the_instrument)
    claimed = lambda js: sum(js[i] is not None for i in covered) / len(covered)
    assert claimed(without) < 0.5, f"without the ring the AC is claimed on {claimed(without):.0%}: nothing to show"
    assert claimed(with_ring) >= 0.9, f"claimed on {claimed(with_ring):.0%} of the covered frames"
    # valid means right: every AC claimed is on the tissue, and none is claimed while the tissue
    # is not seen (blacked out, or out of the view: the ring outlasted the AC's own trackers there)
    worst = min(j for j in with_ring if j is not None)
    assert worst >= 0.7, f"an AC claimed at Jaccard {worst:.3f}"
    absent = [i for i, t in enumerate(truths) if t.visibility in ("TO", "OFV")]
    assert len(absent) >= 20
    claimed_absent = [i for i in absent if with_ring[i] is not None]
    assert not claimed_absent, f"claimed while the AC is not seen, frames {claimed_absent}"


def test_the_ring_is_around_the_ac_and_off_the_instruments():
    """On a real da Vinci frame with the irrigator (davinci_stereo/tools 0005), an AC beside the
    instrument: every corner lies outside the AC, within the ring, and twice the seeding margin
    from the instrument mask no tracker may start on."""
    image = cv2.imread(str(data_dir() / "davinci_stereo" / "tools" / "left" / "0005.jpg"))
    assert image is not None
    p = preprocess(image, CFG)
    _, wide = instrument_masks(p.color, CFG)
    # tissue just above the irrigator (its mask starts at row 153 of the 370x270 processed frame)
    polygon = np.array([[150.0, 100.0], [210.0, 100.0], [210.0, 148.0], [150.0, 148.0]])
    width = CFG.surround_width * np.sqrt(geometry.polygon_area(polygon))
    points = surround_points(p, polygon, CFG, wide, 80)
    assert 20 <= len(points) <= 80
    contour = polygon.astype(np.float32).reshape(-1, 1, 2)
    distance = np.array([cv2.pointPolygonTest(contour, (float(x), float(y)), True) for x, y in points])
    assert np.all(distance < 0), "a corner inside the AC"
    # the ring comes from a 3x3 distance transform: its Euclidean distance is a few % off
    assert np.all(-distance <= 1.05 * width + 1.5), "a corner beyond the ring"
    assert not on_mask(wide, points).any(), "a corner on the instrument"
    # and twice the seeding margin from it: the wide mask grown by instrument_margin once more
    clearance = grow(wide, CFG.instrument_margin * float(np.hypot(*p.gray.shape)))
    assert not on_mask(clearance, points).any(), "a corner within the ring's clearance"
    unmasked = surround_points(p, polygon, TrackerConfig(instrument_masking=False), None, 80)
    assert on_mask(wide, unmasked).any(), "the ring does not reach the instrument: the test shows nothing"


def test_the_ring_is_realtime_only_and_checked():
    assert TrackerConfig.preset("thesis").surround_width == 0
    for bad in ({"surround_width": -0.1}, {"surround_trackers": -1}):
        with pytest.raises(ValueError, match="surround"):
            TrackerConfig(**bad)
    with pytest.raises(ValueError, match="min_in_view"):
        TrackerConfig(min_in_view=1.5)


@pytest.fixture(scope="module")
def real4_leaving_the_view(tmp_path_factory):
    """real4's frames 0-239 as `softtrack simulate real4` renders them: the irrigator over the AC
    (frames 38-110), the blackout (178-190) and the fast pan and zoom that takes the AC out of
    view (frames 228-233)."""
    return write_scene("real4", 240, tmp_path_factory.mktemp("real4"))


def test_an_ac_leaving_the_view_fast_is_not_claimed_wrong(real4_leaving_the_view):
    """`softtrack track` as a user types it. Leaving the view, the outline lags the pan, so its own
    in-view share reads high (frame 230: 0.51 against the truth's 0.36). With the margins capped
    and min_in_view 0.5, frame 230 was claimed at J 0.699 in both runs of tools/loss_reasons.py
    --fps 25 and at 0.632 through this command (25 Dec 2026); with min_in_view 0.6 (the default)
    the worst claimed frame was 0.795, and none is claimed once the AC is out of view."""
    _, truths = real4_leaving_the_view
    leaving = [i for i in range(220, 240) if truths[i].in_image_fraction < 0.999]
    assert leaving and min(truths[i].in_image_fraction for i in leaving) < 0.1, "the AC no longer leaves"
    js = track_scene(real4_leaving_the_view)
    worst = min(j for j in js if j is not None)
    assert worst >= 0.7, f"an AC claimed at Jaccard {worst:.3f}"
    assert any(js[i] is not None for i in range(200, 226)), "not tracked up to the pan: nothing tested"
    absent = [i for i, t in enumerate(truths) if t.visibility in ("TO", "OFV")]
    claimed_absent = [i for i in absent if js[i] is not None]
    assert not claimed_absent, f"claimed while the AC is not seen, frames {claimed_absent}"
