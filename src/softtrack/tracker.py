"""The active-constraint tracker, with an API in the spirit of OpenCV's trackers.

    tracker = Tracker(TrackerConfig.preset("realtime"))
    tracker.init(first_frame, polygon)          # polygon: (N, 2) in first_frame's pixels
    for frame in frames:
        result = tracker.update(frame)          # TrackResult: polygon or None, phase, ...
    tracker.close()

Per frame: pre-processing, pyramidal Lucas-Kanade of the trackers (features detected inside the AC),
a RANSAC homography from the trackers' positions in the reference frame (the frame their AC was
defined or re-found in) to their current positions, and the AC polygon moved by it.  Tracking fails
when too few trackers live or when the live ones pile up on one side; then re-initialization looks
for the AC with the model buffer's templates.

Modes.  ``thesis`` re-initializes synchronously in ``update`` (each failed frame waits for it, as in
the thesis).  ``realtime`` hands re-initialization to a background worker: ``update`` returns at
once with phase ``reinit`` and no polygon; the worker, having found the AC in frame k, tracks it
forward through the frames that arrived meanwhile, and the next ``update`` adopts it in the current
frame.  Template extraction for the model buffer also runs in the worker.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import threading
import time
from dataclasses import dataclass
from typing import Deque, List, Optional, Tuple

import cv2
import numpy as np

from softtrack import geometry, motion_model
from softtrack.config import TrackerConfig
from softtrack.features import detect, make_detector, shi_tomasi_corners
from softtrack.instruments import (covered_fraction, covered_trackers, instrument_mask, instrument_masks,
                                  off_instruments, on_mask, tissue_mask)
from softtrack.model_buffer import ModelBuffer, Template, make_template
from softtrack.preprocess import Processed, feature_image, preprocess
from softtrack.priority import lower_current_thread
from softtrack.reinit import ReinitOutcome, reinitialize
from softtrack.scene_motion import SceneMotion
from softtrack.visibility import Visibility, judge_visibility

INIT, TRACKING, REINIT = "init", "tracking", "reinit"

#: frames kept for the realtime catch-up after a background re-initialization (10 s at 25 Hz)
_MAX_LOG = 250
#: the catch-up strides one logged frame further per this many it is behind (catch_up_stride)
_CATCHUP_FRAMES_PER_STRIDE = 8


def catch_up_stride(backlog: int, max_stride: int) -> int:
    """How many logged frames one catch-up step advances when ``backlog`` frames are newer than
    the one the re-found AC has been followed to: 1 while fewer than 8 are (every frame), one more
    per 8 behind, at most ``max_stride`` (``TrackerConfig.catchup_max_stride``) and never past the
    newest. A worker that gets a quarter of the tracking thread's frame rate in steps still
    reaches the newest frame."""
    if backlog < 1:
        return 0
    return max(1, min(max_stride, 1 + backlog // _CATCHUP_FRAMES_PER_STRIDE, backlog))


class FrameError(ValueError):
    """A frame the tracker cannot use; the message says why, in one line."""


@dataclass
class TrackResult:
    polygon: Optional[np.ndarray]  #: the AC in input pixels, None when no AC is claimed
    phase: str  #: "init", "tracking" or "reinit"
    reliability: Optional[float]  #: reliability index of the AC's last (re-)initialization
    tracker_reliability: Optional[float]  #: live trackers / trackers started
    trackers: int  #: live trackers
    ms: float  #: processing time of this frame
    frame: int  #: index of the frame (0 = the init frame)
    reinit_count: int = 0  #: accepted re-initializations so far
    #: re-finds between the surgeon's drawing and the claimed AC (None when none is claimed)
    refind_hops: Optional[int] = None
    #: share (0..1) of the claimed AC that instruments cover, by softtrack's own mask
    #: (softtrack.instruments); None when none is claimed or instrument_masking is off
    occluded_fraction: Optional[float] = None

    def to_json(self) -> dict:
        return {
            "frame": self.frame,
            "phase": self.phase,
            "polygon": None if self.polygon is None else [[round(float(x), 2), round(float(y), 2)]
                                                          for x, y in self.polygon],
            "reliability": None if self.reliability is None else round(float(self.reliability), 4),
            "tracker_reliability": (None if self.tracker_reliability is None
                                    else round(float(self.tracker_reliability), 4)),
            "trackers": int(self.trackers),
            "ms": round(float(self.ms), 3),
            "refind_hops": self.refind_hops,
            "occluded_fraction": (None if self.occluded_fraction is None
                                  else round(float(self.occluded_fraction), 4)),
        }


def check_frame(frame, expected_size: Optional[Tuple[int, int]] = None) -> None:
    """Raises :class:`FrameError` unless ``frame`` is an 8-bit BGR image of the expected size."""
    if not isinstance(frame, np.ndarray):
        raise FrameError("frame is not an image array")
    if frame.size == 0 or frame.ndim < 2 or frame.shape[0] < 16 or frame.shape[1] < 16:
        raise FrameError(f"frame of shape {frame.shape} is empty or smaller than 16x16")
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise FrameError("frame is not a 3-channel colour image (gray frames are not supported: "
                         "re-initialization segments the hue)")
    if frame.dtype != np.uint8:
        raise FrameError(f"frame has dtype {frame.dtype}; 8-bit BGR is required")
    if expected_size is not None and (frame.shape[1], frame.shape[0]) != expected_size:
        raise FrameError(f"frame size changed from {expected_size[0]}x{expected_size[1]} to "
                         f"{frame.shape[1]}x{frame.shape[0]}")


@dataclass
class _Track:
    """The state of one tracking phase: trackers and the reference frame of the homography."""
    ref_points: np.ndarray  #: (N, 2) float32, trackers in the reference frame
    ref_polygon: np.ndarray  #: AC in the reference frame
    points: np.ndarray  #: (N, 2) float32, trackers in the current frame
    n_started: int  #: trackers at the last (re)start; live / n_started = tracker reliability
    ref_anchor: np.ndarray  #: mean of the started trackers in the reference frame
    polygon: np.ndarray  #: AC in the current frame
    reliability: float
    h: Optional[np.ndarray] = None  #: homography reference frame -> current frame
    hops: int = 0  #: re-finds between the surgeon's drawing and this AC
    #: (M, 2) float32, occluded trackers (an instrument covers them) in the reference frame: they
    #: neither vote on the motion nor count as lost, and come back where the motion puts them
    hidden_ref: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 2), np.float32))


class Tracker:
    def __init__(self, config: Optional[TrackerConfig] = None):
        self.config = config or TrackerConfig()
        self.buffer = ModelBuffer(self.config)
        self._size: Optional[Tuple[int, int]] = None
        self._frame = -1
        self._prev: Optional[Processed] = None
        self._track: Optional[_Track] = None
        self._phase = INIT
        self._last_area = 0.0
        self._reinit_count = 0
        self._force = False
        self._detector = make_detector(self.config)
        self._lk = dict(winSize=(self.config.lk_window, self.config.lk_window),
                        maxLevel=self.config.lk_levels - 1,
                        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                                  self.config.lk_max_iterations, 0.01))
        self._lk_back = dict(winSize=(self.config.lk_window, self.config.lk_window),
                             maxLevel=min(1, self.config.lk_levels - 1), flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.03))
        self._worker: Optional[_Worker] = None
        self._scene: Optional[SceneMotion] = None
        self._scene_hops = 1  #: hops of an AC the scene recovery would claim
        #: (frame, its instrument masks) of the last two frames asked for (_instruments)
        self._instrument_masks: Deque[Tuple[Processed, Tuple[np.ndarray, np.ndarray]]] = \
            collections.deque(maxlen=2)
        #: the drawn AC's size (sqrt of its area, processed px): caps the instrument margins
        self._ac_size: Optional[float] = None
        #: recent frames of healthy tracking (gray, H reference->frame, track): the appearance the
        #: scene-motion check compares with, from before an occluder reached the AC
        self._healthy: Deque[Tuple[np.ndarray, np.ndarray, object]] = collections.deque(maxlen=25)
        self.scene_recoveries = 0  #: re-claims by scene motion (realtime), counted in reinit_count
        self.last_reinit: Optional[ReinitOutcome] = None  #: for logs and tests
        #: the last frame's softtrack.visibility judgement (None before one; for logs and tests)
        self.last_visibility: Optional[Visibility] = None
        #: every finished re-initialization attempt, accepted or not (for benchmarks and logs)
        self.reinit_history: List[ReinitOutcome] = []

    # ---------------------------------------------------------------------------- public API
    def init(self, frame: np.ndarray, polygon) -> TrackResult:
        """Starts tracking ``polygon`` (input pixels) from ``frame``; raises on bad input."""
        t0 = time.perf_counter()
        check_frame(frame)
        size = (frame.shape[1], frame.shape[0])
        poly_in = geometry.validate_polygon(polygon, size)
        self.close()
        self.__init__(self.config)
        p = preprocess(frame, self.config)
        poly = poly_in * self.config.scale
        self._ac_size = float(np.sqrt(geometry.polygon_area(poly)))
        if self.config.visibility_check:  # an AC drawn on a frame that shows nothing is no AC
            self.last_visibility = judge_visibility(p.color, poly, self.config)
            if not self.last_visibility.usable:
                raise geometry.PolygonError(f"{self.last_visibility.describe()}: draw the AC on a frame "
                                            f"that shows the tissue")
        # no tracker, and no feature of the surgeon's template, on an instrument
        mask = geometry.polygon_mask(poly, p.gray.shape) & tissue_mask(p.color, self.config,
                                                                       self._instruments(p))
        features = detect(self._detector, feature_image(p, self.config), mask)
        points = features.points
        if len(points) < self.config.min_trackers:
            points = np.vstack([points, corner_points(p.gray, mask, self.config.max_trackers)])
        if len(points) < 3:
            raise geometry.PolygonError(
                f"only {len(points)} trackable points inside the polygon: draw it over textured tissue, "
                f"not over an instrument")
        self.buffer.set_surgeon(make_template(features, poly, 0, "surgeon", self.config, gray=p.gray))
        self._start_track(features.strongest(self.config.max_trackers).points
                          if len(features) >= self.config.min_trackers else points, poly, 1.0)
        self._prev = p
        self._phase = INIT
        self._size, self._frame = size, 0  # only now: a refused init leaves the tracker un-initialized
        if self.config.mode == "realtime":
            self._worker = _Worker(self.config)
        return self._result(t0, claim=True)

    def update(self, frame: np.ndarray) -> TrackResult:
        """Tracks the AC into ``frame``; raises :class:`FrameError` on a bad frame."""
        if self._size is None:
            raise RuntimeError("Tracker.update() called before init()")
        t0 = time.perf_counter()
        check_frame(frame, self._size)
        self._frame += 1
        p = preprocess(frame, self.config)
        if self.config.visibility_check:
            ac = self._track.polygon if self._phase != REINIT and self._track is not None else None
            self.last_visibility = judge_visibility(p.color, ac, self.config)
            if not self.last_visibility.usable:
                return self._unseen(t0)
        if self.config.mode == "realtime":
            return self._update_realtime(p, t0)
        return self._update_thesis(p, t0)

    def force_reinit(self) -> None:
        """The surgeon's manual switch: the next frame starts a re-initialization."""
        self._force = True

    def cut(self) -> None:
        """The next frame does not continue the previous one (time went back, a bag looped, the
        AC was restored on a frame of another time): nothing is tracked, followed or caught up
        across the cut. The AC (if any) is dropped, the scene follower and a running
        re-initialization (whose catch-up would track from a frame before the cut) are ended, and
        the AC is re-found from the model buffer in the frames after it; no polygon is claimed
        on the next frame. The model buffer's templates are kept: they are the tissue's look,
        not its place."""
        if self._size is None:
            return  # nothing to cut before init()
        self._force = False
        self._track = None
        self._prev = None
        self._scene = None
        self._healthy.clear()
        self._instrument_masks.clear()
        self._phase = REINIT
        worker = self._worker
        if worker is not None:
            worker.cancel_reinit()

    def close(self) -> None:
        """Stops the background worker (the tracker can be init()-ed again)."""
        if self._worker is not None:
            self._worker.stop()
            self._worker = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    @property
    def phase(self) -> str:
        return self._phase

    @property
    def reinit_running(self) -> bool:
        """Whether the realtime worker is re-initializing now (always False in thesis mode)."""
        return self._worker is not None and self._worker.reinit_busy()

    @property
    def tracker_points(self) -> np.ndarray:
        """(N, 2) the live trackers in input pixels (occluded ones not among them); empty when
        there is no AC."""
        tr = self._track
        if tr is None:
            return np.zeros((0, 2), np.float32)
        return tr.points / self.config.scale

    @property
    def occluded_trackers(self) -> int:
        """How many of the AC's trackers an instrument covers now (they come back when uncovered)."""
        return 0 if self._track is None else len(self._track.hidden_ref)

    # ------------------------------------------------------------------------------ modes
    def _update_thesis(self, p: Processed, t0: float) -> TrackResult:
        if self._phase != REINIT and self._step(p):
            self._phase = TRACKING
            self._maybe_offer_template(p, synchronous=True)
            self._prev = p
            return self._result(t0, claim=True)
        # failure or re-initialization pending: re-initialize on this very frame (blocking)
        self._phase = REINIT
        self._track = None
        features = detect(self._detector, feature_image(p, self.config), None,
                          self.config.max_frame_features)
        outcome = reinitialize(p, features, self.buffer.templates(), self._last_area, self.config)
        outcome = trackers_off_instruments(outcome, p.color, self.config, self._instruments(p))
        outcome.ms, outcome.frame = (time.perf_counter() - t0) * 1000.0, self._frame
        self._record(outcome)
        self._prev = p
        if outcome.accepted:
            self._adopt(outcome, p)
            return self._result(t0, claim=True)
        return self._result(t0, claim=False)

    def _update_realtime(self, p: Processed, t0: float) -> TrackResult:
        if self._worker is None:  # closed (e.g. at shutdown) and used again
            self._worker = _Worker(self.config)
        w = self._worker
        if self._phase == REINIT:
            w.log_frame(self._frame, p.gray)
            done = w.take_reinit()
            if done is not None:
                outcome, track, frame_at, gray_at = done
                if outcome.accepted and not self._size_consistent(track.polygon):
                    outcome = ReinitOutcome(None, outcome.reliability, self._size_refusal(track.polygon),
                                            cluster_points=outcome.cluster_points, ms=outcome.ms,
                                            frame=outcome.frame)
                self._record(outcome)
                if outcome.accepted:
                    # bring the worker's AC (tracked up to frame_at) forward to this frame
                    self._track = track
                    self._prev = Processed(color=p.color, gray=gray_at)
                    self._reinit_count += 1
                    self.buffer.offer_reinit(outcome.template)
                    w.clear_log()
                    if frame_at == self._frame or self._step(p):
                        return self._resume(p, t0)
                    self._track = None
            if self._recover_from_scene(p):
                return self._resume(p, t0)
            # still re-initializing (or the adopted AC failed at once): newest frame wins
            if not w.reinit_busy():
                self._submit_reinit(p)
            self._prev = p
            return self._result(t0, claim=False)

        for template, live in w.take_templates():
            self.buffer.offer_tracking(template, live)
        track = self._track
        last_good = track.polygon.copy() if track is not None else None
        last_h = track.h.copy() if track is not None and track.h is not None else None
        if self._step(p):
            self._phase = TRACKING
            self._maybe_offer_template(p, synchronous=False)
            if track.h is not None and len(track.points) >= self.config.buffer_features_live * track.n_started:
                self._healthy.append((p.gray, track.h, track))
            self._prev = p
            return self._result(t0, claim=True)
        self._lose_track(track, last_good, last_h)
        self._submit_reinit(p)
        self._prev = p
        return self._result(t0, claim=False)

    def _lose_track(self, track, last_good, last_h) -> None:
        """Realtime: the AC ``track`` (last seen at ``last_good`` in ``self._prev``, by ``last_h``
        from its reference frame) is lost; the scene's motion is followed from that frame on."""
        self._phase = REINIT
        self._track = None
        self._scene_hops = track.hops + 1 if track is not None else 1
        if self.config.scene_recovery and last_good is not None and self.config.refind_allowed(self._scene_hops):
            self._scene = SceneMotion(self._prev.gray, last_good, self.config,
                                      appearance=self._clean_appearance(track, last_h),
                                      mask=tissue_mask(self._prev.color, self.config,
                                                       self._instruments(self._prev)))
        self._healthy.clear()

    def _unseen(self, t0: float) -> TrackResult:
        """A frame without usable tissue texture (softtrack.visibility), taken as a black-out: no AC
        is claimed, nothing is tracked into it, learnt from it or searched in it, and it does not
        become the previous frame. A tracked AC is lost here as on a tracking failure; a running
        re-initialization is dropped (its catch-up cannot cross this frame). When texture returns
        the AC is found again as after any black-out: by the scene's motion from the last good
        frame, whose appearance it must match (realtime), or by re-initialization."""
        if self._phase != REINIT:
            track = self._track
            if self.config.mode == "realtime" and track is not None and self._prev is not None:
                self._lose_track(track, track.polygon.copy(), None if track.h is None else track.h.copy())
            self._phase, self._track = REINIT, None
        elif self._worker is not None:
            self._worker.cancel_reinit()
        return self._result(t0, claim=False)

    def _clean_appearance(self, track, last_h):
        """The oldest healthy frame of the failed track (up to a second back) and the homography
        from it to the last good frame; None when there is none."""
        if last_h is None:
            return None
        for gray, h_ref_to_clean, owner in self._healthy:
            if owner is track:
                try:
                    return gray, last_h @ np.linalg.inv(h_ref_to_clean)
                except np.linalg.LinAlgError:
                    return None
        return None

    def _resume(self, p: Processed, t0: float) -> TrackResult:
        """Back to tracking on this frame after a re-initialization or a scene recovery."""
        worker = self._worker  # close() from another thread (a node shutting down) may clear it
        if worker is not None:
            worker.cancel_reinit()
        self._scene = None
        self._phase = TRACKING
        self._prev = p
        return self._result(t0, claim=True)

    def _recover_from_scene(self, p: Processed) -> bool:
        """Re-claims the AC where the scene's motion puts it, when it looks as it did (realtime)."""
        if self._scene is None:
            return False
        # the instrument mask only in the frames that need it, once
        tissue_of_this_frame = functools.cache(
            lambda: tissue_mask(p.color, self.config, self._instruments(p)))
        pred = self._scene.update(p.gray, tissue_of_this_frame)
        if pred is None:
            if self._scene.lost:
                self._scene = None  # the scene is gone for good: only template matching can help now
            return False
        if not pred.accepted or not self._size_consistent(pred.polygon):
            return False
        mask = geometry.polygon_mask(pred.polygon, p.gray.shape) & tissue_of_this_frame()
        pts = corner_points(p.gray, mask, self.config.max_trackers)
        if len(pts) < max(self.config.min_trackers, self.config.min_homography_points):
            return False
        self._start_track(pts, pred.polygon, pred.score, hops=self._scene_hops)
        self._reinit_count += 1
        self.scene_recoveries += 1
        return True

    def _instruments(self, p: Processed, covering: bool = False) -> Optional[np.ndarray]:
        """The instrument mask of ``p`` (softtrack.instruments.instrument_masks: with the margin no
        tracker starts in, or the narrower one that covers trackers), made once per frame; None
        when instrument_masking is off."""
        if not self.config.instrument_masking:
            return None
        for frame, masks in self._instrument_masks:
            if frame is p:
                return masks[0 if covering else 1]
        masks = instrument_masks(p.color, self.config, self._ac_size)
        self._instrument_masks.append((p, masks))
        return masks[0 if covering else 1]

    def _occluded_fraction(self, tr: _Track) -> Optional[float]:
        """The share of ``tr``'s AC the instruments cover in the current frame (``self._prev`` once
        a frame is done); None when instrument_masking is off."""
        mask = self._instruments(self._prev, covering=True) if self._prev is not None else None
        return None if mask is None else covered_fraction(mask, tr.polygon)

    def _drawn_area(self) -> float:
        """The AC's area as the surgeon drew it (0 before init)."""
        surgeon = self.buffer.surgeon
        return geometry.polygon_area(surgeon.polygon) if surgeon is not None else 0.0

    def _size_consistent(self, polygon: np.ndarray) -> bool:
        """Whether an AC found again has about the size the surgeon drew it
        (``reacquire_max_area_change``).  The drawn size, not the last tracked one: in the
        hour-long soak re-found ACs grew step by step, each within the bound of the one before."""
        bound, drawn = self.config.reacquire_max_area_change, self._drawn_area()
        if bound <= 0 or drawn <= 0:
            return True
        return 1.0 / bound <= geometry.polygon_area(polygon) / drawn <= bound

    def _size_refusal(self, polygon: np.ndarray) -> str:
        return (f"refused: {geometry.polygon_area(polygon) / self._drawn_area():.2f}x the area the AC was "
                f"drawn with (bound {self.config.reacquire_max_area_change}x)")

    # ---------------------------------------------------------------------------- tracking
    def _start_track(self, points: np.ndarray, polygon: np.ndarray, reliability: float,
                     hops: int = 0) -> None:
        pts = np.asarray(points, np.float32).reshape(-1, 2)
        if len(pts) > self.config.max_trackers:
            pts = pts[:self.config.max_trackers]
        self._track = _Track(ref_points=pts.copy(), ref_polygon=polygon.copy(), points=pts.copy(),
                             n_started=len(pts), ref_anchor=pts.mean(axis=0), polygon=polygon.copy(),
                             reliability=reliability, hops=hops)
        self._last_area = geometry.polygon_area(polygon)

    def _step(self, p: Processed) -> bool:
        """One Lucas-Kanade + homography step from the previous frame; False on tracking failure."""
        tr, cfg = self._track, self.config
        if tr is None or self._force:
            self._force = False
            return False
        prev_pts = tr.points.reshape(-1, 1, 2)
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(self._prev.gray, p.gray, prev_pts, None, **self._lk)
        alive = status.reshape(-1) == 1
        if cfg.lk_fb_threshold > 0 and alive.any():
            # the backward pass starts where the point was: it only has to confirm, not to search,
            # so a shallow pyramid does (a third of the forward pass's cost)
            back, st2, _ = cv2.calcOpticalFlowPyrLK(p.gray, self._prev.gray, nxt, prev_pts.copy(),
                                                    **self._lk_back)
            fb = np.linalg.norm(back.reshape(-1, 2) - prev_pts.reshape(-1, 2), axis=1)
            alive &= (st2.reshape(-1) == 1) & (fb < cfg.lk_fb_threshold)
        nxt = nxt.reshape(-1, 2)
        w, hgt = p.size
        instruments = self._instruments(p)
        if instruments is not None:
            # lost near an instrument now or in the frame before: LK lost it to the instrument
            near = cv2.bitwise_or(instruments, self._instruments(self._prev))
            covered = covered_trackers(self._instruments(p, covering=True), near, tr.points, nxt, alive,
                                       cfg.lk_window)
            if covered.any():  # occluded, not lost: kept aside by their reference positions
                tr.hidden_ref = np.vstack([tr.hidden_ref, tr.ref_points[covered]])
                seen = ~covered
                tr.points, tr.ref_points, nxt, alive = tr.points[seen], tr.ref_points[seen], nxt[seen], alive[seen]
                if alive.any():  # the pile-up test restarts from the trackers still seen
                    tr.ref_anchor = tr.ref_points[alive].mean(axis=0)
        if cfg.exits_are_not_losses:
            # a tracker that was near the border and is gone, or has moved outside, left the view
            margin = cfg.lk_window / 2.0
            old = tr.points
            near = (old[:, 0] < margin) | (old[:, 1] < margin) | (old[:, 0] > w - 1 - margin) | (
                old[:, 1] > hgt - 1 - margin)
            outside = (nxt[:, 0] < 0) | (nxt[:, 1] < 0) | (nxt[:, 0] > w - 1) | (nxt[:, 1] > hgt - 1)
            exited = (near & ~alive) | outside
            alive &= ~outside
            if exited.any():
                tr.n_started = max(int(alive.sum()), tr.n_started - int(exited.sum()))
                if alive.any():  # the pile-up test restarts from the trackers still in view
                    tr.ref_anchor = tr.ref_points[alive].mean(axis=0)
        tr.points, tr.ref_points = nxt[alive], tr.ref_points[alive]
        live = len(tr.points)
        if live < max(cfg.min_trackers, cfg.min_homography_points) or \
                live < cfg.min_live_fraction * (tr.n_started - len(tr.hidden_ref)) or \
                live < cfg.min_visible_fraction * tr.n_started:  # most of the AC is covered
            return False
        motion = motion_model.fit(tr.ref_points, tr.points, cfg)
        if motion is None or not geometry.is_plausible_quad_warp(motion.h, tr.ref_polygon, cfg.max_area_change):
            return False
        polygon = motion.move_polygon(tr.ref_polygon)
        if not motion_model.is_fold_free(motion, tr.ref_polygon, polygon):
            return False  # a folded or self-intersecting AC is never claimed
        area = geometry.polygon_area(polygon)
        # trackers piled on one side: their mean has left where the started trackers' mean went
        anchor = motion.apply(tr.ref_anchor[None])[0]
        delta = cfg.delta_area_factor * np.sqrt(area) + cfg.delta_frame_factor * np.hypot(w, hgt)
        if np.linalg.norm(tr.points.mean(axis=0) - anchor) > delta:
            return False
        tr.polygon, tr.h = polygon, motion.h
        self._last_area = area
        if len(tr.hidden_ref):
            # placed by the rigid prior: a deformable field extrapolates badly where no tracker was
            self._uncover(tr, lambda q: geometry.transform_points(motion.h, q), instruments, p.size)
        if cfg.replenish_fraction > 0 and live < cfg.replenish_fraction * tr.n_started:
            self._replenish(p, motion)
        return True

    def _replenish(self, p: Processed, motion: motion_model.Motion) -> None:
        """Adds corner trackers inside the current AC; their reference positions by the inverse
        of the fitted motion."""
        tr, cfg = self._track, self.config
        mask = geometry.polygon_mask(tr.polygon, p.gray.shape) & tissue_mask(p.color, cfg,
                                                                              self._instruments(p))
        for x, y in tr.points.astype(int):  # keep new corners away from existing trackers
            cv2.circle(mask, (int(x), int(y)), 5, 0, -1)
        # occluded trackers keep their places: they come back when the instrument has gone
        want = max(0, min(cfg.max_trackers, tr.n_started) - len(tr.points) - len(tr.hidden_ref))
        if want < 4:
            return
        corners = corner_points(p.gray, mask, want)
        if len(corners) == 0:
            return
        try:
            ref = motion.inverse(corners).astype(np.float32)
        except np.linalg.LinAlgError:
            return
        tr.points = np.vstack([tr.points, corners])
        tr.ref_points = np.vstack([tr.ref_points, ref])
        tr.n_started = len(tr.points) + len(tr.hidden_ref)
        tr.ref_anchor = tr.ref_points.mean(axis=0)

    def _uncover(self, tr: _Track, to_current, instruments: np.ndarray, size: Tuple[int, int]) -> None:
        """Brings back the occluded trackers the instruments no longer cover, where the motion of
        the seen ones (``to_current``: reference frame -> this frame) puts them: as a replenished
        tracker, placed by the fitted motion. Those it puts outside the view have left it (no longer
        started)."""
        pos = to_current(tr.hidden_ref).astype(np.float32)
        w, hgt = size
        margin = self.config.lk_window / 2.0
        inside = (pos[:, 0] >= margin) & (pos[:, 1] >= margin) & (pos[:, 0] <= w - 1 - margin) & (
            pos[:, 1] <= hgt - 1 - margin)
        back = inside & ~on_mask(instruments, pos)
        gone = ~np.isfinite(pos).all(axis=1) | ((pos[:, 0] < 0) | (pos[:, 1] < 0) | (pos[:, 0] > w - 1) | (
            pos[:, 1] > hgt - 1))
        if back.any():
            tr.points = np.vstack([tr.points, pos[back]])
            tr.ref_points = np.vstack([tr.ref_points, tr.hidden_ref[back]])
            tr.ref_anchor = tr.ref_points.mean(axis=0)
        tr.n_started -= int((gone & ~back).sum())
        tr.hidden_ref = tr.hidden_ref[~back & ~gone]

    def _adopt(self, outcome: ReinitOutcome, p: Processed) -> None:
        """Thesis mode: the re-initialized AC becomes the tracked one, and enters the buffer."""
        self._reinit_count += 1
        self._start_track(outcome.tracker_points, outcome.polygon, outcome.reliability, outcome.hops)
        self.buffer.offer_reinit(make_template(outcome.tracker_features, outcome.polygon, self._frame,
                                               "reinit", self.config, outcome.reliability, outcome.hops,
                                               gray=p.gray))
        self._phase = TRACKING

    def _record(self, outcome: ReinitOutcome) -> None:
        self.last_reinit = outcome
        # the history keeps the figures, not the arrays: a full outcome holds its mask, features and
        # template (~0.3 MB at 640x360), and a thousand of them grew a node by 4-5 MB a minute in
        # the soak, where re-initializations come every few seconds
        self.reinit_history.append(dataclasses.replace(
            outcome, tracker_points=None, tracker_features=None, mask=None, cluster_points=None,
            template=None))
        del self.reinit_history[:-1000]  # bounded: a tracker runs for hours

    def _submit_reinit(self, p: Processed) -> None:
        feature_image(p, self.config)  # computed here: the worker only reads the frame
        worker = self._worker
        if worker is not None:
            worker.submit_reinit(self._frame, p, self.buffer.templates(), self._last_area)

    def _maybe_offer_template(self, p: Processed, synchronous: bool) -> None:
        tr, cfg = self._track, self.config
        if self._frame % cfg.buffer_interval != 0:
            return
        live = len(tr.points) / max(1, tr.n_started)
        if live <= cfg.buffer_latest_live:
            return
        if not cfg.refind_allowed(tr.hops + 1):
            return  # the buffer would refuse it (ModelBuffer.admissible): spare the extraction
        if synchronous:
            t = template_from_frame(self._detector, p, tr.polygon, self._frame, cfg, tr.hops)
            if t is not None:
                self.buffer.offer_tracking(t, live)
        else:
            worker = self._worker  # None once closed from another thread
            if worker is not None:
                worker.submit_template(self._frame, p, tr.polygon.copy(), live, tr.hops)

    def _result(self, t0: float, claim: bool) -> TrackResult:
        tr = self._track
        has = claim and tr is not None
        s = self.config.scale
        occluded = self._occluded_fraction(tr) if has else None
        return TrackResult(
            polygon=tr.polygon / s if has else None,
            phase=self._phase,
            reliability=tr.reliability if has else None,
            tracker_reliability=(len(tr.points) / max(1, tr.n_started)) if has else None,
            trackers=len(tr.points) if tr is not None else 0,
            ms=(time.perf_counter() - t0) * 1000.0,
            frame=self._frame,
            reinit_count=self._reinit_count,
            refind_hops=tr.hops if has else None,
            occluded_fraction=occluded,
        )


def corner_points(gray: np.ndarray, mask: np.ndarray, n: int) -> np.ndarray:
    """Shi-Tomasi corners inside ``mask``: trackers where edge features are scarce."""
    return shi_tomasi_corners(gray, n, 5, mask)


def template_from_frame(detector, p: Processed, polygon: np.ndarray, frame: int,
                        config: TrackerConfig, hops: int = 0) -> Optional[Template]:
    """A tracking frame's template: the features inside the AC (``hops`` re-finds from the drawing)."""
    # an instrument's features would match the instrument wherever it is later
    inside = geometry.polygon_mask(polygon, p.gray.shape) & tissue_mask(
        p.color, config, ac_size=np.sqrt(geometry.polygon_area(polygon)))
    features = detect(detector, feature_image(p, config), inside, config.max_template_features)
    if len(features) < config.min_trackers:
        return None
    return make_template(features, polygon, frame, "tracking", config, hops=hops, gray=p.gray)


def trackers_off_instruments(outcome: ReinitOutcome, color: np.ndarray, config: TrackerConfig,
                             instruments: Optional[np.ndarray] = None) -> ReinitOutcome:
    """An accepted re-initialization's trackers and template features without those on an
    instrument (``instruments``: the mask of ``color`` when already made); refused when too few
    remain to track. Unchanged when instrument_masking is off."""
    if not outcome.accepted or not config.instrument_masking:
        return outcome
    if instruments is None:  # margins capped by the size of the AC found
        instruments = instrument_mask(color, config, np.sqrt(geometry.polygon_area(outcome.polygon)))
    kept = off_instruments(outcome.tracker_features, instruments)
    if len(kept) < max(config.min_trackers, config.min_homography_points):
        return ReinitOutcome(None, outcome.reliability, f"refused: {len(kept)} trackers off the instruments",
                             cluster_points=outcome.cluster_points, hops=outcome.hops)
    return dataclasses.replace(outcome, tracker_points=kept.points, tracker_features=kept)


class _Worker:
    """The realtime mode's background thread: re-initialization and template extraction.

    Work is handed over as "latest wins" slots (a stale request is replaced, never queued), and
    results are picked up by the tracker's thread, which alone mutates the model buffer.
    """

    def __init__(self, config: TrackerConfig):
        self.config = config
        self._cv = threading.Condition()
        self._reinit_job = None
        self._template_job = None
        self._reinit_running = False
        self._reinit_done = None
        self._generation = 0  # results of an older generation are stale
        self._templates_done = []
        self._log: Deque[Tuple[int, np.ndarray]] = collections.deque(maxlen=_MAX_LOG)
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="softtrack-reinit", daemon=True)
        self._thread.start()

    # -- called from the tracker's thread
    def submit_reinit(self, frame, p, templates, area):
        with self._cv:
            self._log.clear()
            self._log.append((frame, p.gray))
            self._generation += 1
            self._reinit_job = (frame, p, list(templates), area, self._generation)
            self._reinit_running = True
            self._cv.notify()

    def cancel_reinit(self):
        """Drops the pending and the running re-initialization (the AC was found otherwise)."""
        with self._cv:
            self._generation += 1
            self._reinit_job = None
            self._reinit_done = None
            self._reinit_running = False
            self._log.clear()

    def submit_template(self, frame, p, polygon, live, hops):
        with self._cv:
            self._template_job = (frame, p, polygon, live, hops)
            self._cv.notify()

    def log_frame(self, frame, gray):
        with self._cv:
            self._log.append((frame, gray))

    def clear_log(self):
        with self._cv:
            self._log.clear()

    def reinit_busy(self) -> bool:
        with self._cv:
            return self._reinit_running

    def take_reinit(self):
        with self._cv:
            done, self._reinit_done = self._reinit_done, None
            return done

    def take_templates(self):
        with self._cv:
            done, self._templates_done = self._templates_done, []
            return done

    def stop(self):
        with self._cv:
            self._stopped = True
            self._cv.notify()
        self._thread.join(timeout=5.0)

    # -- the worker thread
    def _run(self):
        cfg = self.config
        # scikit-learn (DBSCAN) is imported here, in the background, rather than by whoever imports
        # softtrack (a node would start ~2 s later) or by the first re-initialization (late by as much)
        import sklearn.cluster  # noqa: F401
        if cfg.worker_nice > 0:
            lower_current_thread(cfg.worker_nice)
        detector = make_detector(cfg)
        lk = dict(winSize=(cfg.lk_window, cfg.lk_window), maxLevel=cfg.lk_levels - 1,
                  criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.lk_max_iterations, 0.01))
        while True:
            with self._cv:
                while not self._stopped and self._reinit_job is None and self._template_job is None:
                    self._cv.wait()
                if self._stopped:
                    return
                if self._reinit_job is not None:
                    job, kind = self._reinit_job, "reinit"
                    self._reinit_job = None
                else:
                    job, kind = self._template_job, "template"
                    self._template_job = None
            try:
                if kind == "reinit":
                    self._do_reinit(job, detector, lk)
                else:
                    frame, p, polygon, live, hops = job
                    t = template_from_frame(detector, p, polygon, frame, cfg, hops)
                    if t is not None:
                        with self._cv:
                            self._templates_done.append((t, live))
            except Exception as exc:  # a worker must never die silently: report as a failed reinit
                if kind == "reinit" and job[-1] == self._generation:
                    with self._cv:
                        self._reinit_done = (ReinitOutcome(None, 0.0, f"error: {exc!r}"), None, None, None)
                        self._reinit_running = self._reinit_job is not None

    def _catch_up(self, track, frame_at, gray_at, generation, lk):
        """Follows ``track``'s points from logged frame ``frame_at`` (image ``gray_at``) to the
        newest logged frame, in strides of catch_up_stride; stops early when a newer job or a cancel
        supersedes it. Returns (track, or None when it could not be followed; the frame and image
        it reached; the LK steps taken; why it could not be followed, or "")."""
        cfg = self.config
        steps = 0
        while True:
            with self._cv:
                newer = [(i, g) for i, g in self._log if i > frame_at]
                if not newer or self._reinit_job is not None or generation != self._generation:
                    return track, frame_at, gray_at, steps, ""
            if newer[0][0] > frame_at + 1:  # the log is bounded: the frames in between are gone
                return None, frame_at, gray_at, steps, "fell behind the frame log while catching up"
            i, g = newer[catch_up_stride(len(newer), cfg.catchup_max_stride) - 1]
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(gray_at, g, track.points.reshape(-1, 1, 2), None, **lk)
            steps += 1
            ok = st.reshape(-1) == 1
            track.points, track.ref_points = nxt.reshape(-1, 2)[ok], track.ref_points[ok]
            frame_at, gray_at = i, g
            if len(track.points) < cfg.min_homography_points:
                return None, frame_at, gray_at, steps, "lost while catching up"

    def _do_reinit(self, job, detector, lk):
        t0 = time.perf_counter()
        frame, p, templates, area, generation = job
        cfg = self.config
        features = detect(detector, feature_image(p, cfg), None, cfg.max_frame_features)
        outcome = trackers_off_instruments(reinitialize(p, features, templates, area, cfg), p.color, cfg)
        track, frame_at, gray_at = None, frame, p.gray
        if outcome.accepted:
            outcome.template = make_template(outcome.tracker_features, outcome.polygon, frame,
                                             "reinit", cfg, outcome.reliability, outcome.hops, gray=p.gray)
            pts = outcome.tracker_points.astype(np.float32)[:cfg.max_trackers]
            track = _Track(ref_points=pts.copy(), ref_polygon=outcome.polygon.copy(), points=pts.copy(),
                           n_started=len(pts), ref_anchor=pts.mean(axis=0),
                           polygon=outcome.polygon.copy(), reliability=outcome.reliability,
                           hops=outcome.hops)
            track, frame_at, gray_at, _, why = self._catch_up(track, frame_at, gray_at, generation, lk)
            if track is None:
                outcome = ReinitOutcome(None, outcome.reliability, why)
            else:
                motion = motion_model.fit(track.ref_points, track.points, cfg)
                polygon = None if motion is None else motion.move_polygon(track.ref_polygon)
                if motion is None:
                    outcome, track = ReinitOutcome(None, outcome.reliability, "catch-up homography failed"), None
                elif not motion_model.is_fold_free(motion, track.ref_polygon, polygon):
                    outcome, track = ReinitOutcome(None, outcome.reliability, "catch-up motion folds the AC"), None
                else:
                    track.polygon = polygon
        outcome.ms, outcome.frame = (time.perf_counter() - t0) * 1000.0, frame
        with self._cv:
            # a newer request, or a cancel, supersedes this result
            if self._reinit_job is None and generation == self._generation:
                self._reinit_done = (outcome, track, frame_at, gray_at)
                self._reinit_running = False


def warm_up(config: TrackerConfig, size: Tuple[int, int] = (640, 360), timeout: float = 10.0) -> float:
    """Runs a throwaway tracker through a short synthetic clip, re-initialization included, and
    returns the seconds it took.

    A long-running process (the ROS node) calls this before its first real frame: the first
    frames of a fresh tracker otherwise pay for the worker's import of scikit-learn (which holds
    the GIL for about a second while the tracking thread waits on it) and for OpenCV's first-call
    set-ups, 30-140 ms stalls on the first second of a stream.  ``size`` is the input frame size
    (width, height; ValueError unless two whole numbers >= 32); the clip is random colour texture,
    so no data file is needed."""
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"warm-up size must be [width, height], not {size!r}") from None
    if w < 32 or h < 32:
        raise ValueError(f"warm-up size must be at least 32x32, not {w}x{h}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    texture = rng.integers(0, 256, (max(8, h // 4), max(8, (w + 40) // 4), 3), dtype=np.uint8)
    texture = cv2.GaussianBlur(cv2.resize(texture, (w + 40, h), interpolation=cv2.INTER_CUBIC), (0, 0), 1.5)
    frames = [np.ascontiguousarray(texture[:, k:k + w]) for k in range(0, 40, 4)]
    polygon = np.array([[0.3 * w, 0.3 * h], [0.7 * w, 0.3 * h], [0.7 * w, 0.7 * h], [0.3 * w, 0.7 * h]])
    tracker = Tracker(config)
    try:
        tracker.init(frames[0], polygon)
        for frame in frames[1:]:
            tracker.update(frame)
        tracker.force_reinit()
        k = 0
        while not tracker.reinit_history and tracker.scene_recoveries == 0 and \
                time.perf_counter() - t0 < timeout:
            tracker.update(frames[k % len(frames)])
            k += 1
            if config.mode == "realtime":
                time.sleep(0.01)  # the worker runs meanwhile
    except (geometry.PolygonError, FrameError):
        pass  # a clip this tracker cannot use still warmed up most of it
    finally:
        tracker.close()
    return time.perf_counter() - t0
