"""Following the whole scene while the active constraint (AC) is lost (realtime preset only).

When tracking fails, the AC is usually not gone: it is under an instrument, out of the field of
view, or blurred by a fast camera motion, while the tissue around it is still visible. This module
tracks corners of the whole frame from the last good frame on, so that a homography of the scene
predicts where the AC is now (also off-screen), and checks the prediction by appearance: the last
good frame, warped by that homography, must look like the current frame in at least half of the
predicted AC's blocks (normalized cross-correlation on smoothed images, robust to blur and
exposure). An instrument over the AC fails the check; the AC coming out from under it, or back into
view, passes it once half of it is seen.

Not in the thesis, which could only re-find the AC by matching templates (``reinit``); the thesis
preset switches it off.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Union

import cv2
import numpy as np

from softtrack import geometry
from softtrack.appearance import matched_block_fraction
from softtrack.config import TrackerConfig
from softtrack.features import shi_tomasi_corners
from softtrack.model_buffer import crop_patch


@dataclass
class Prediction:
    polygon: np.ndarray  #: predicted AC in the current (processed) frame
    score: float  #: fraction of the predicted AC's blocks that look as in the last good frame
    visible: float  #: fraction of the predicted AC's area inside the frame
    accepted: bool
    #: at least scene_min_visible of it in the frame and a plausible warp: what the appearance
    #: check was run on (an AC the scene cannot place is not worth aligning)
    plausible: bool = False


#: the blur before the appearance check's correlations
_SMOOTH_SIGMA = 2.0
#: beyond the blur's radius (OpenCV sizes an 8-bit image's Gaussian at 3 sigma: 6 px), so that a crop
#: blurred alone equals the whole image blurred, inside the AC
_BLUR_MARGIN = int(round(3 * _SMOOTH_SIGMA)) + 2


def _smooth(gray: np.ndarray) -> np.ndarray:
    return cv2.GaussianBlur(gray, (0, 0), _SMOOTH_SIGMA).astype(np.float32)


class SceneMotion:
    def __init__(self, gray: np.ndarray, polygon: np.ndarray, config: TrackerConfig,
                 appearance=None, mask: Optional[np.ndarray] = None,
                 instruments: Optional[np.ndarray] = None):
        """Follows the scene from ``gray`` (the last good frame, AC ``polygon``). ``appearance`` =
        (an earlier healthy frame, homography from it to ``gray``) is what the AC is compared with:
        in the last good frame an occluder may already be over the AC. ``mask``: where corners
        may be taken; ``instruments``: the instrument pixels of ``gray``, which a re-claim's
        check (``patch``) leaves out."""
        self.config = config
        if appearance is not None:
            self.ref_smooth, self.h_appearance = _smooth(appearance[0]), appearance[1]
        else:
            self.ref_smooth, self.h_appearance = _smooth(gray), np.eye(3)
        self.ref_polygon = polygon.copy()
        #: the last good frame around the AC, its instruments left out: what a re-claim is checked
        #: and aligned with (softtrack.reinit.place_checked)
        self.patch = crop_patch(gray, np.asarray(polygon, np.float64), config.lk_window, instruments)
        pts = self._corners(gray, mask)
        self.ref_points, self.points = pts.copy(), pts.copy()
        self.prev = gray
        self.h = np.eye(3)
        self.lost = len(pts) < config.scene_min_points
        # the last frame the scene was followed in: when the whole view goes (an instrument at the
        # lens, dense smoke) the scene is looked for again from there, for up to scene_max_gap frames
        self.anchor = (gray, self.points.copy(), self.ref_points.copy())
        self.gap = 0
        #: predictions made (frames the scene was followed in since the AC was lost)
        self.predictions = 0
        #: whether the AC has been out of sight since: the whole view gone (a black-out) or the
        #: predicted AC mostly out of the frame, not only under an instrument
        self.unseen = False
        # its own window, smaller than the AC trackers': see TrackerConfig.scene_lk_window
        self._lk = dict(winSize=(config.scene_lk_window, config.scene_lk_window),
                        maxLevel=config.lk_levels - 1,
                        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.03))

    def _corners(self, gray: np.ndarray, mask: Optional[np.ndarray] = None) -> np.ndarray:
        return shi_tomasi_corners(gray, self.config.scene_points, 8, mask)

    def _follow(self, prev: np.ndarray, gray: np.ndarray, points: np.ndarray, ref_points: np.ndarray):
        """LK with a forward-backward check; (points, ref_points, H) or None when too few agree."""
        cfg = self.config
        if len(points) < cfg.scene_min_points:
            return None
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, gray, points.reshape(-1, 1, 2), None, **self._lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(gray, prev, nxt, None, **self._lk)
        fb = np.linalg.norm(back.reshape(-1, 2) - points, axis=1)
        ok = (st.reshape(-1) == 1) & (st2.reshape(-1) == 1) & (fb < 1.5)
        points, ref_points = nxt.reshape(-1, 2)[ok], ref_points[ok]
        if len(points) < cfg.scene_min_points:
            return None
        h, inl = cv2.findHomography(ref_points, points, cv2.RANSAC, 3.0)
        if h is None or inl.sum() < cfg.scene_min_points:
            return None
        return points, ref_points, h

    def update(self, gray: np.ndarray,
               mask: Union[None, np.ndarray, Callable[[], np.ndarray]] = None) -> Optional[Prediction]:
        """Moves the scene model to ``gray``; returns the AC prediction, or None while the scene
        itself cannot be followed (and for good once it has been gone for scene_max_gap frames).
        ``mask`` (where new corners may be taken) may be a function that computes it: it is needed
        only in the frames that replenish the corners."""
        cfg = self.config
        if self.lost:
            return None
        if self.gap == 0:
            found = self._follow(self.prev, gray, self.points, self.ref_points)
        else:  # the view was gone: look for the scene as it was in the last frame it was seen
            found = self._follow(self.anchor[0], gray, self.anchor[1], self.anchor[2])
        if found is None:
            if self.gap == 0:
                self.anchor = (self.prev, self.points, self.ref_points)
            self.gap += 1
            self.unseen = True
            self.lost = self.gap > cfg.scene_max_gap
            return None
        self.points, self.ref_points, self.h = found
        self.prev, self.gap = gray, 0
        if len(self.points) < 0.5 * cfg.scene_points:  # replenish, reference positions via H^-1
            new = self._corners(gray, mask() if callable(mask) else mask)
            if len(new):
                far = np.min(np.linalg.norm(new[:, None] - self.points[None], axis=2), axis=1) > 6
                new = new[far]
                try:
                    ref = geometry.transform_points(np.linalg.inv(self.h), new).astype(np.float32)
                    self.points = np.vstack([self.points, new])
                    self.ref_points = np.vstack([self.ref_points, ref])
                except np.linalg.LinAlgError:
                    pass
        self.predictions += 1
        return self.predict(gray)

    def predict(self, gray: np.ndarray) -> Prediction:
        """The AC where the scene's motion puts it, and how much of it looks as in the last good
        frame: the fraction of its blocks whose NCC with the warped last good frame is high. Block by
        block, so that an AC half under an instrument still counts as half seen."""
        cfg = self.config
        poly = geometry.transform_points(self.h, self.ref_polygon)
        visible = geometry.in_view_fraction(poly, (gray.shape[1], gray.shape[0]))
        if visible < cfg.scene_min_visible:
            self.unseen = True
        if visible < cfg.scene_min_visible or not geometry.is_plausible_quad_warp(
                self.h, self.ref_polygon, cfg.max_area_change):
            return Prediction(poly, 0.0, visible, False)
        mask = geometry.polygon_mask(poly, gray.shape)
        score = appearance_score(gray, self.ref_smooth, self.h @ self.h_appearance, mask, cfg.scene_block,
                                 cfg.scene_block_ncc)
        return Prediction(poly, score, visible, score >= cfg.scene_min_matched, plausible=True)


def appearance_score(gray: np.ndarray, ref_smooth: np.ndarray, h: np.ndarray, mask: np.ndarray,
                     block: int, ncc_min: float) -> float:
    """matched_block_fraction of ``gray`` and the blurred reference warped by ``h``, over ``mask``
    (pixels the reference does not cover excluded). Computed on the mask's bounding box only: the
    whole frame's blur and warp were two thirds of the check's 4 ms at 640x360, every frame the AC
    is lost."""
    x, y, w, hgt = cv2.boundingRect(mask)
    if w == 0 or hgt == 0:
        return 0.0
    x0, y0 = max(0, x - _BLUR_MARGIN), max(0, y - _BLUR_MARGIN)
    x1, y1 = min(gray.shape[1], x + w + _BLUR_MARGIN), min(gray.shape[0], y + hgt + _BLUR_MARGIN)
    to_crop = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]])
    warped = cv2.warpPerspective(ref_smooth, to_crop @ h, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                                 borderValue=-1.0)
    sub_mask = mask[y0:y1, x0:x1].copy()
    sub_mask[warped < 0] = 0
    return matched_block_fraction(_smooth(gray[y0:y1, x0:x1]), warped, sub_mask, block, ncc_min)
