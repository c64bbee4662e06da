"""Where the surgical instruments are in a frame: pixels that must not seed or hold trackers.

Instruments are metal (steel, chrome), white or black plastic: colours without red.  Tissue,
even the pale peritoneum whose saturation is as low as a grey instrument's, is red.  So the cue is
Lab's a* (green-red) axis: a pixel is an instrument candidate when its a* is below
``instrument_max_redness``.  Specular highlights on tissue are white too, but small: an opening and
a minimum component area (a share of the frame) remove them and the scattered grey pixels of
shadowed tissue.  What is left is grown by ``instrument_margin``: an instrument's rim, its
blurred edges and the tissue its shadow darkens are not colourless, and a tracker there is dragged
by the instrument's edge as much as one on it.

All functions work on the tracker's processing scale (``TrackerConfig.scale``) and return 8-bit
masks, 255 = instrument (or tissue, for :func:`tissue_mask`), as OpenCV's mask arguments take them.

Measured on ``davinci_stereo/tools`` (real da Vinci frames with drawn instrument masks; tuned on
frames 0005-0020, reported on 0021-0036): ``tools/bench_instrument_mask.py``.  What colour cannot
see: chrome reflecting the tissue, a transparent irrigator tip, a shaft blurred out of focus.
"""

from __future__ import annotations

from typing import Optional, Tuple

import cv2
import numpy as np

from softtrack import geometry
from softtrack.config import TrackerConfig
from softtrack.features import FeatureSet

#: OpenCV's 8-bit Lab stores a* + 128
_LAB_A_OFFSET = 128
#: the width the mask is made at (instrument_mask)
_WORK_WIDTH = 160


def neutral_pixels(color: np.ndarray, max_redness: float) -> np.ndarray:
    """255 where a BGR pixel's Lab a* is below ``max_redness`` (grey, white, black, blue-green:
    not tissue-red), else 0."""
    a = cv2.extractChannel(cv2.cvtColor(color, cv2.COLOR_BGR2LAB), 1)
    return cv2.compare(a, _LAB_A_OFFSET + max_redness, cv2.CMP_LT)


def drop_small_regions(mask: np.ndarray, opening: int, min_area: float) -> np.ndarray:
    """``mask`` (255 = set) opened with a disc of diameter ``opening`` px (none when < 2), then
    only its outer contours of at least ``min_area`` px, filled: highlights and speckle are small,
    instruments are not, and what an instrument's outline encloses (the gap between a grasper's
    jaws, a label) is the instrument's too."""
    if opening >= 2:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (opening, opening))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, disc)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = np.zeros_like(mask)
    large = [c for c in contours if cv2.contourArea(c) >= min_area]
    if large:
        cv2.drawContours(out, large, -1, 255, thickness=cv2.FILLED)
    return out


def grow(mask: np.ndarray, radius: float) -> np.ndarray:
    """``mask`` (255 = set) grown by ``radius`` px (Euclidean). A distance transform: ten times
    faster than dilating with a disc of that size."""
    if radius <= 0 or not mask.any():
        return mask
    distance = cv2.distanceTransform(cv2.bitwise_not(mask), cv2.DIST_L2, 3)
    return cv2.compare(distance, float(radius), cv2.CMP_LE)


def margins_px(config: TrackerConfig, diagonal: float, ac_size: Optional[float]) -> Tuple[float, float]:
    """The (cover, seeding) margins in px of a frame whose diagonal is ``diagonal`` px: shares of
    it (``instrument_cover_margin``, ``instrument_margin``), each at most ``instrument_ac_margin``
    times ``ac_size`` (the AC's size, sqrt of its area, in the same px) when both are > 0. A margin
    of the frame can be most of a small AC: an instrument at its edge then leaves it no tracker."""
    margins = (config.instrument_cover_margin * diagonal, config.instrument_margin * diagonal)
    if ac_size is None or not ac_size > 0 or not config.instrument_ac_margin > 0:
        return margins
    cap = config.instrument_ac_margin * float(ac_size)
    return min(margins[0], cap), min(margins[1], cap)


def instrument_masks(color: np.ndarray, config: TrackerConfig,
                     ac_size: Optional[float] = None) -> Tuple[np.ndarray, np.ndarray]:
    """255 where ``color`` (BGR at processing scale) shows an instrument, by the rule of this
    module's docstring and ``config``'s ``instrument_*`` parameters (sizes as shares of the frame,
    so the same at any resolution), grown by ``instrument_cover_margin`` and by
    ``instrument_margin`` (both capped by the AC's size ``ac_size``, px of ``color``: margins_px).
    The second is where no tracker may start; the first, narrower, is what
    covers a tracker LK still follows (near an instrument's edge it is on tissue), and what the
    AC's ``occluded_fraction`` is measured on."""
    h, w = color.shape[:2]
    # the masks are coarse by design (grown by several px): made at most _WORK_WIDTH px wide and
    # scaled back up, they cost a quarter at 640x360 and score the same on the tools frames
    f = min(1.0, _WORK_WIDTH / w)
    small = cv2.resize(color, (max(1, round(w * f)), max(1, round(h * f))),
                       interpolation=cv2.INTER_AREA) if f < 1.0 else color
    sh, sw = small.shape[:2]
    diagonal = float(np.hypot(sw, sh))
    core = neutral_pixels(small, config.instrument_max_redness)
    core = drop_small_regions(core, int(round(config.instrument_opening * diagonal)),
                              config.instrument_min_area * sw * sh)
    masks = [grow(core, margin) for margin in margins_px(config, diagonal,
                                                         None if ac_size is None else ac_size * f)]
    if f < 1.0:
        masks = [cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST) for m in masks]
    return masks[0], masks[1]


def instrument_mask(color: np.ndarray, config: TrackerConfig, ac_size: Optional[float] = None) -> np.ndarray:
    """255 where ``color`` shows an instrument or its margin (``instrument_masks``' wider mask):
    where no tracker may start, and what tools/bench_instrument_mask.py scores."""
    return instrument_masks(color, config, ac_size)[1]


def tissue_mask(color: np.ndarray, config: TrackerConfig,
                instruments: Optional[np.ndarray] = None, ac_size: Optional[float] = None) -> np.ndarray:
    """255 where new trackers may start: everywhere but the instruments (``instruments``, when
    already computed for this frame; else made with the margins capped by ``ac_size``);
    everywhere when ``config.instrument_masking`` is off."""
    if not config.instrument_masking:
        return np.full(color.shape[:2], 255, np.uint8)
    if instruments is None:
        instruments = instrument_mask(color, config, ac_size)
    return cv2.bitwise_not(instruments)


def on_mask(mask: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Whether each of ``points`` ((N, 2) x, y) lies on a set pixel of ``mask``; points outside
    the image are not on it."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    x, y = np.round(pts[:, 0]).astype(np.int64), np.round(pts[:, 1]).astype(np.int64)
    h, w = mask.shape[:2]
    inside = (x >= 0) & (y >= 0) & (x < w) & (y < h)
    hit = np.zeros(len(pts), bool)
    hit[inside] = mask[y[inside], x[inside]] > 0
    return hit


def covered_fraction(mask: np.ndarray, polygon: np.ndarray) -> float:
    """The share (0..1) of ``polygon``'s pixels inside the image that ``mask`` covers; 0 when the
    polygon has no pixel in the image."""
    inside = geometry.polygon_mask(polygon, mask.shape[:2])
    area = cv2.countNonZero(inside)
    if area == 0:
        return 0.0
    return cv2.countNonZero(cv2.bitwise_and(inside, mask)) / area


def saturation_rule_mask(color: np.ndarray, min_saturation: float = 0.15) -> np.ndarray:
    """The rule this module replaced, for comparison (benchmark): 255 (instrument) where HSV
    saturation is below ``min_saturation`` (0..1)."""
    sat = cv2.extractChannel(cv2.cvtColor(color, cv2.COLOR_BGR2HSV), 1)
    return cv2.compare(sat, min_saturation * 255, cv2.CMP_LT)


def off_instruments(features: FeatureSet, instruments: Optional[np.ndarray]) -> FeatureSet:
    """``features`` without those on ``instruments`` (a mask of this module; None: all kept)."""
    if instruments is None or len(features) == 0:
        return features
    keep = ~on_mask(instruments, features.points)
    desc = None if features.descriptors is None else features.descriptors[keep]
    return FeatureSet(features.points[keep], features.responses[keep], desc)


def window_reach(near: np.ndarray, window: int) -> np.ndarray:
    """``near`` (where instruments are in this frame or were in the one before) grown by a
    ``window`` x ``window`` px LK window: a tracker there has an instrument in its window. Made
    once a frame for covered_trackers and dragged_trackers; ``near`` itself when it is empty (most
    tracked frames: nothing to grow)."""
    if not cv2.countNonZero(near):
        return near
    return cv2.dilate(near, np.ones((window, window), np.uint8))


def covered_trackers(instruments: np.ndarray, reach: np.ndarray, before: np.ndarray, after: np.ndarray,
                     alive: np.ndarray) -> np.ndarray:
    """Which trackers an instrument covers: those Lucas-Kanade followed (``alive``) to a point
    ``after`` on ``instruments`` (this frame's mask), and those it lost whose LK window around
    their place ``before`` has an instrument in it (on ``reach``, window_reach's). An instrument
    entering or leaving a window makes LK fail: such a tracker is occluded, not lost, or an
    instrument arriving over the AC, or leaving it, fails the live fraction with trackers that
    are fine."""
    alive = np.asarray(alive, bool)
    covered = on_mask(instruments, after) & alive
    lost = ~alive
    if lost.any():
        covered[lost] = on_mask(reach, np.asarray(before).reshape(-1, 2)[lost])
    return covered


def dragged_trackers(reach: np.ndarray, before: np.ndarray, after: np.ndarray, seen: np.ndarray,
                     threshold: float, min_points: int = 8) -> np.ndarray:
    """Which of the ``seen`` trackers (followed, not covered) an instrument's edge dragged: one
    whose LK window at its place ``before`` has an instrument in it (on ``reach``,
    window_reach's) and whose move to ``after`` departs by more than ``threshold`` px from the
    homography that RANSAC, at that threshold, fits to the moves of all the seen ones. From one
    frame to the next tissue moves almost as one homography; an instrument sliding through a
    window pulls LK along with it, and the tracker then follows the instrument's edge (on real4 up
    to 48 px from its tissue) while its neighbours, dragged the same way, agree with it. None when
    fewer than ``min_points`` are seen or ``threshold`` is 0."""
    seen = np.asarray(seen, bool)
    dragged = np.zeros(len(seen), bool)
    # most tracked frames have no instrument near a tracker: then no RANSAC
    if threshold <= 0 or seen.sum() < max(min_points, 4) or not cv2.countNonZero(reach):
        return dragged
    before = np.asarray(before, np.float32).reshape(-1, 2)
    after = np.asarray(after, np.float32).reshape(-1, 2)
    candidates = seen & on_mask(reach, before)
    if not candidates.any():
        return dragged
    h, _ = cv2.findHomography(before[seen], after[seen], cv2.RANSAC, threshold)
    if h is None:
        return dragged
    with np.errstate(all="ignore"):  # a point sent to infinity departs by more than any threshold
        departs = ~(np.linalg.norm(geometry.transform_points(h, before) - after, axis=1) <= threshold)
    return candidates & departs
