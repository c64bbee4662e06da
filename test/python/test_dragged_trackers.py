"""Trackers an instrument's edge drags (softtrack.instruments.dragged_trackers,
``instrument_jump_threshold``): set aside as occluded instead of voting on the AC's motion. On real
tissue (real4: real da Vinci tissue under a known warp, the real irrigator composited over the AC),
scored against the scene's forward map; and the rule itself on a known set of moves."""

import numpy as np

from softtrack.config import TrackerConfig
from softtrack.instruments import dragged_trackers, window_reach
from softtrack.sim import realwarp
from softtrack.tracker import Tracker


def test_only_trackers_that_depart_from_the_frame_to_frame_motion_next_to_an_instrument():
    gx, gy = np.meshgrid(np.arange(20.0, 300.0, 20.0), np.arange(20.0, 200.0, 20.0))
    before = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float32)
    after = before + (3.0, 2.0)  # a pan of the whole view
    near = np.zeros((220, 320), np.uint8)
    near[0:60, 0:60] = 255  # an instrument in the top left corner
    by_tool = (before[:, 0] <= 60) & (before[:, 1] <= 60)
    far = (before[:, 0] >= 240) & (before[:, 1] >= 140)
    after[by_tool | far] += (6.0, 0.0)  # moved with something else
    seen = np.ones(len(before), bool)
    reach = window_reach(near, 21)
    dragged = dragged_trackers(reach, before, after, seen, 2.0)
    assert np.array_equal(dragged, by_tool)  # far ones depart too, but no instrument is near them
    assert not dragged_trackers(reach, before, after, seen, 0.0).any()  # off
    assert not dragged_trackers(reach, before, after, seen & by_tool, 2.0).any()  # too few seen
    assert not dragged_trackers(reach, before, before + (3.0, 2.0), seen, 2.0).any()
    assert TrackerConfig.preset("thesis").instrument_jump_threshold == 0.0


def worst_tracker_error(frames, scene, drawn, **overrides):
    """The largest distance (processing px) of a live tracker from its tissue in frames 40-60,
    while the irrigator comes over real4's AC, as the realtime tracker follows the surgeon's AC."""
    cfg = TrackerConfig.preset("realtime", **overrides)
    tr, worst = Tracker(cfg), 0.0
    try:
        for k, image in enumerate(frames):
            r = tr.init(image, drawn) if k == 0 else tr.update(image)
            if k >= 40:
                assert r.polygon is not None, f"the AC was lost at frame {k}"
                track = tr._track
                true = scene.forward(track.ref_points / cfg.scale, k) * cfg.scale
                worst = max(worst, float(np.linalg.norm(track.points - true, axis=1).max()))
    finally:
        tr.close()
    return worst


def test_on_real_tissue_no_tracker_follows_the_irrigator_s_edge():
    # with the margins uncapped, as the rule was made (instrument_ac_margin 0): capped (the default
    # since 25 Dec, fifth session) trackers start nearer the instrument and the worst one here is
    # 15.5 px off in one run (docs/results.md, "Small ACs keep trackers next to the instrument")
    scene = realwarp.make_scene("real4")
    rng = np.random.default_rng(scene.definition.base_seed * 7919 + scene.seed)  # as `softtrack simulate`
    frames = [scene.render(i, rng)[0] for i in range(61)]
    with_rule = worst_tracker_error(frames, scene, scene.drawn, instrument_ac_margin=0.0)
    without = worst_tracker_error(frames, scene, scene.drawn, instrument_jump_threshold=0.0,
                                  instrument_ac_margin=0.0)
    assert without > 25.0, f"without the rule the worst tracker was {without:.1f} px off: not this failure"
    assert with_rule < 15.0, f"a tracker {with_rule:.1f} px off its tissue"
