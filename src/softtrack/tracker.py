"""The active-constraint tracker, with an API in the spirit of OpenCV's trackers.

    tracker = Tracker(TrackerConfig.preset("realtime"))
    tracker.init(first_frame, polygon)          # polygon: (N, 2) in first_frame's pixels
    for frame in frames:
        result = tracker.update(frame)          # TrackResult: polygon or None, phase, ...
    tracker.close()

Per frame: pre-processing (softtrack.preprocess), then what the phase calls for. The phases and
every change between them are in :meth:`Tracker._transition` (the table ``TRANSITIONS``):

- ``init``: the surgeon's AC, on the frame it was drawn on.
- ``tracking``: the AC is moved into each frame by the step both modes share (softtrack.track:
  Lucas-Kanade of the trackers -> motion fit -> polygon -> checks). A failed step (too few live
  trackers, trackers piled on one side, an implausible or folding motion) loses the AC. In
  realtime the worker also aligns the surgeon's template with the tracked AC every few frames,
  and the track's outline is redrawn where it aligned when that looks more as the drawn tissue
  (softtrack.reanchor): the drift tracking under an instrument leaves is corrected.
- ``reinit`` (re-finding): no AC is claimed; the model buffer's templates look for it
  (softtrack.reinit). ``thesis`` re-initializes synchronously in ``update`` (each failed frame
  waits for it, as in the thesis). ``realtime`` hands it to a background worker
  (softtrack.reinit_worker): ``update`` returns at once; the worker, having found the AC in frame
  k, tracks it forward through the frames that arrived meanwhile, and the next ``update`` adopts
  it in the current frame. Realtime also follows the scene's motion from the last good frame and
  re-claims the AC where that puts it, when it looks as it did (softtrack.scene_motion). An AC
  re-found while instruments cover part of it is tracked but not claimed (the phase still says
  ``reinit``) until the surgeon's template has been aligned with it on an uncovered frame
  (``refind_hold_covered``; :meth:`Tracker._hold_if_covered`).

A frame without usable tissue texture (softtrack.visibility) claims nothing and is not tracked
into; ``cut()`` says the next frame does not continue the previous one (a time jump).
"""

from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import enum
import functools
import time
from dataclasses import dataclass
from typing import Deque, List, Optional, Tuple

import cv2
import numpy as np

from softtrack import geometry
from softtrack.config import TrackerConfig
from softtrack.features import detect, make_detector
from softtrack.instruments import covered_fraction, instrument_masks, tissue_mask
from softtrack.model_buffer import ModelBuffer, make_template
from softtrack.preprocess import Processed, equalized_gray, feature_image, preprocess, resize
from softtrack.reanchor import outline_correspondence
from softtrack.reinit import ReinitOutcome, place_checked, reinitialize
from softtrack.reinit_worker import ReinitWorker, template_from_frame, trackers_off_instruments
from softtrack.scene_motion import SceneMotion
from softtrack.track import Track, advance, corner_points, drift_corrected, lk_params, start_track, surround_points
from softtrack.visibility import Visibility, judge_visibility


class Phase(enum.StrEnum):
    """What the tracker is doing; the value is what TrackResult, the JSONL and ActiveConstraint say."""
    INIT = "init"  #: the surgeon's AC, on the frame it was drawn on
    TRACKING = "tracking"  #: the AC moved into this frame by the step
    REINIT = "reinit"  #: re-finding: no AC claimed


INIT, TRACKING, REINIT = Phase.INIT, Phase.TRACKING, Phase.REINIT

#: (phase, event) -> the next phase: every change of phase the tracker makes, and only these
#: (Tracker._transition carries them out and says what each one starts and ends)
TRANSITIONS = {
    **{(phase, "tracked"): TRACKING for phase in (INIT, TRACKING)},
    (REINIT, "found"): TRACKING,
    **{(phase, "failed"): REINIT for phase in Phase},
    **{(phase, "unseen"): REINIT for phase in Phase},
    **{(phase, "cut"): REINIT for phase in Phase},
}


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


class Tracker:
    def __init__(self, config: Optional[TrackerConfig] = None):
        self.config = config or TrackerConfig()
        self.buffer = ModelBuffer(self.config)
        self._size: Optional[Tuple[int, int]] = None
        self._frame = -1
        self._prev: Optional[Processed] = None
        #: the AC being tracked (in REINIT: none, or for a moment the worker's candidate)
        self._track: Optional[Track] = None
        self._phase = INIT
        self._last_area = 0.0
        self._reinit_count = 0
        self._force = False
        self._detector = make_detector(self.config)
        self._lk, self._lk_back = lk_params(self.config)
        self._worker: Optional[ReinitWorker] = None
        self._scene: Optional[SceneMotion] = None
        self._scene_hops = 1  #: hops of an AC the scene recovery would claim
        #: the scene follower only guesses where the AC is, and the surgeon's template places it
        #: (scene_surgeon_check: the lost AC was itself re-found, and claiming where its look puts
        #: it would be one re-find too many)
        self._scene_surgeon = False
        self._surgeon_tries = 0  #: plausible predictions since the loss, in that case
        #: (frame, the future of its instrument masks) of the last three frames (_instruments)
        self._instrument_masks: Deque[Tuple[Processed, concurrent.futures.Future]] = \
            collections.deque(maxlen=3)
        #: the thread that judges a frame's visibility and makes its instrument masks while
        #: update() makes its gray image (_preprocess)
        self._frame_thread: Optional[concurrent.futures.ThreadPoolExecutor] = None
        #: the drawn AC's size (sqrt of its area, processed px): caps the instrument margins
        self._ac_size: Optional[float] = None
        #: recent frames of healthy tracking (gray, H reference->frame, track lineage): the
        #: appearance the scene-motion check compares with, from before an occluder reached the AC
        self._healthy: Deque[Tuple[np.ndarray, np.ndarray, int]] = collections.deque(maxlen=25)
        self.scene_recoveries = 0  #: re-claims by scene motion (realtime), counted in reinit_count
        #: tracked ACs whose outline was redrawn where the surgeon's template aligned (realtime;
        #: softtrack.reanchor), and (frame, why) of the last re-anchoring done, adopted or not
        self.reanchors = 0
        self.last_reanchor: Optional[Tuple[int, str]] = None
        self._reanchor_asked: Optional[int] = None  #: the lineage of the last track re-anchoring was asked for
        #: the lineage of a re-found track not claimed until its first re-anchoring has come back
        #: (refind_hold_covered; None: nothing held)
        self._held: Optional[int] = None
        #: the share the instruments covered of the last AC held, on the frame it was found (for logs)
        self.held_covered: Optional[float] = None
        self.last_reinit: Optional[ReinitOutcome] = None  #: for logs and tests
        #: why the last tracking step failed (softtrack.track.advance's reason; for logs and tests)
        self.last_failure: str = ""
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
        self.buffer.set_surgeon(make_template(features, poly, 0, "surgeon", self.config, gray=p.gray,
                                                   instruments=self._instruments(p, covering=True)))
        self._start_track(features.strongest(self.config.max_trackers).points
                          if len(features) >= self.config.min_trackers else points, poly, 1.0, p=p)
        self._prev = p
        self._phase = INIT  # the initial state, not a transition
        self._size, self._frame = size, 0  # only now: a refused init leaves the tracker un-initialized
        if self.config.mode == "realtime":
            self._worker = ReinitWorker(self.config)
        return self._result(t0, claim=True)

    def update(self, frame: np.ndarray) -> TrackResult:
        """Tracks the AC into ``frame``; raises :class:`FrameError` on a bad frame."""
        if self._size is None:
            raise RuntimeError("Tracker.update() called before init()")
        t0 = time.perf_counter()
        check_frame(frame, self._size)
        self._frame += 1
        ac = self._track.polygon if self._phase != REINIT and self._track is not None else None
        p, visibility = self._preprocess(frame, ac)
        if visibility is not None:
            self.last_visibility = visibility
            if not visibility.usable:
                return self._unseen(t0)
        realtime = self.config.mode == "realtime"
        if self._phase == REINIT:
            return self._refinding_realtime(p, t0) if realtime else self._refinding_thesis(p, t0)
        return self._tracking_realtime(p, t0) if realtime else self._tracking_thesis(p, t0)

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
        self._transition("cut")

    def close(self) -> None:
        """Stops the background worker and the frame thread (the tracker can be init()-ed again)."""
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
        pool, self._frame_thread = self._frame_thread, None
        if pool is not None:
            pool.shutdown(wait=True)  # the last jobs finish: a later step may still read their masks

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    @property
    def phase(self) -> str:
        """The phase as TrackResult says it: a held AC (``held``) is still being re-found."""
        return REINIT.value if self.held else self._phase.value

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
    def held(self) -> bool:
        """Whether the AC is tracked but not claimed: re-found while instruments covered more than
        refind_hold_covered of it, it waits for its first re-anchoring (for logs and tests)."""
        return self._track is not None and self._held == self._track.lineage

    @property
    def occluded_trackers(self) -> int:
        """How many of the AC's trackers an instrument covers now (they come back when uncovered)."""
        return 0 if self._track is None else len(self._track.hidden_ref)

    # ------------------------------------------------------------------------ the phases
    def _transition(self, event: str, lost: Optional[Tuple[Track, np.ndarray, Optional[np.ndarray]]] = None) -> None:
        """The one place the phase changes (TRANSITIONS says which changes there are), and what
        each event starts and ends:

        - ``tracked`` (INIT/TRACKING -> TRACKING): the step moved the AC into this frame.
        - ``found`` (REINIT -> TRACKING): ``self._track``, re-found by a re-initialization or by
          the scene's motion, is the AC from this frame on; the worker's re-initialization and the
          scene follower end.
        - ``failed``: the AC is lost (a failed step, or the worker's AC failed at once in the
          frame it was adopted in). Out of INIT/TRACKING in realtime, the scene follower starts
          from the last good place (``lost``: the failed track, its last good polygon and
          homography, in ``self._prev``) and the frames of healthy tracking are forgotten.
        - ``unseen``: a frame without tissue texture. Out of INIT/TRACKING as ``failed``; in
          REINIT the running re-initialization is dropped (its catch-up cannot cross the frame).
        - ``cut``: the next frame does not continue this one: the AC, the previous frame, the
          scene follower, the frames of healthy tracking and the worker's re-initialization end.
        """
        before = self._phase
        after = TRANSITIONS.get((before, event))
        if after is None:
            raise RuntimeError(f"tracker: no transition from {before} on {event!r}")
        realtime = self.config.mode == "realtime"
        if event == "found":
            self._cancel_reinit()
            self._scene = None
        elif event in ("failed", "unseen"):
            if before != REINIT and realtime and lost is not None:
                track, last_good, last_h = lost
                self._scene_hops = track.hops + 1
                self._scene_surgeon = not self.config.refind_allowed(self._scene_hops) and \
                    self.config.scene_surgeon_check and self._reanchor_template() is not None
                if self._scene_surgeon:
                    self._scene_hops = 1  # placed from the drawing's own template
                    self._surgeon_tries = 0
                if self.config.scene_recovery and last_good is not None and \
                        self.config.refind_allowed(self._scene_hops):
                    self._scene = SceneMotion(self._prev.gray, last_good, self.config,
                                              appearance=self._clean_appearance(track, last_h),
                                              mask=tissue_mask(self._prev.color, self.config,
                                                               self._instruments(self._prev)),
                                              instruments=self._instruments(self._prev, covering=True))
                self._healthy.clear()
            elif before == REINIT and event == "unseen":
                self._cancel_reinit()
            self._track = None
        elif event == "cut":
            self._force = False
            self._track = None
            self._prev = None
            self._scene = None
            self._healthy.clear()
            self._instrument_masks.clear()
            self._cancel_reinit()
        self._phase = after

    def _cancel_reinit(self) -> None:
        worker = self._worker  # close() from another thread (a node shutting down) may clear it
        if worker is not None:
            worker.cancel_reinit()

    @staticmethod
    def _lost(track: Optional[Track]):
        """What the ``failed``/``unseen`` transitions need of the track being lost, taken before the
        frame's step: the track, its last good polygon and homography."""
        if track is None:
            return None
        return track, track.polygon.copy(), None if track.h is None else track.h.copy()

    # ---------------------------------------------------------------------- thesis mode
    def _tracking_thesis(self, p: Processed, t0: float) -> TrackResult:
        if self._step(p):
            self._transition("tracked")
            self._maybe_offer_template(p, synchronous=True)
            self._prev = p
            return self._result(t0, claim=True)
        self._transition("failed")
        return self._refinding_thesis(p, t0)

    def _refinding_thesis(self, p: Processed, t0: float) -> TrackResult:
        """Re-initializes on this very frame (blocking)."""
        features = detect(self._detector, feature_image(p, self.config), None,
                          self.config.max_frame_features)
        outcome = reinitialize(p, features, self.buffer.templates(), self._last_area, self.config)
        outcome = trackers_off_instruments(outcome, p.color, self.config, self._instruments(p))
        outcome.ms, outcome.frame = (time.perf_counter() - t0) * 1000.0, self._frame
        self._record(outcome)
        self._prev = p
        if outcome.accepted:
            self._reinit_count += 1
            self._start_track(outcome.tracker_points, outcome.polygon, outcome.reliability, outcome.hops, p=p)
            self.buffer.offer_reinit(make_template(outcome.tracker_features, outcome.polygon, self._frame,
                                                   "reinit", self.config, outcome.reliability, outcome.hops,
                                                   gray=p.gray, instruments=self._instruments(p, covering=True)))
            self._transition("found")
            return self._result(t0, claim=True)
        return self._result(t0, claim=False)

    # -------------------------------------------------------------------- realtime mode
    def _tracking_realtime(self, p: Processed, t0: float) -> TrackResult:
        w = self._ensure_worker()
        for template, live in w.take_templates():
            self.buffer.offer_tracking(template, live)
        self._adopt_reanchor(w.take_reanchor())
        lost = self._lost(self._track)
        if self._step(p):
            self._transition("tracked")
            held = self.held  # a held AC may be wrong: neither a template nor a look to return to
            if not held:
                self._maybe_offer_template(p, synchronous=False)
            self._maybe_reanchor(p)
            track = self._track
            if not held and track.h is not None and \
                    len(track.points) >= self.config.buffer_features_live * track.n_started:
                self._healthy.append((p.gray, track.h, track.lineage))
            self._prev = p
            return self._result(t0, claim=True)
        self._transition("failed", lost)
        self._submit_reinit(p)
        self._prev = p
        return self._result(t0, claim=False)

    def _refinding_realtime(self, p: Processed, t0: float) -> TrackResult:
        """Adopts the worker's AC when it has one (brought forward to this frame), else re-claims
        it by the scene's motion, else keeps the worker busy on the newest frame."""
        w = self._ensure_worker()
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
                # the worker's AC (tracked up to frame_at) is brought forward to this frame
                self._track = track
                self._prev = Processed(color=p.color, gray=gray_at)
                self._reinit_count += 1
                self.buffer.offer_reinit(outcome.template)
                w.clear_log()
                if frame_at == self._frame or self._step(p):
                    return self._found(p, t0)
                self._transition("failed")  # the adopted AC failed at once
        if self._recover_from_scene(p):
            return self._found(p, t0)
        # still re-initializing (or the adopted AC failed at once): newest frame wins
        if not w.reinit_busy():
            self._submit_reinit(p)
        self._prev = p
        return self._result(t0, claim=False)

    def _maybe_reanchor(self, p: Processed) -> None:
        """Every reanchor_interval frames of a track, and on the first frame of a re-found track
        (a re-initialization or a scene recovery) that the instruments leave uncovered, when the
        instruments cover at most reanchor_max_covered of the AC, hands the worker a re-anchoring
        of this frame's AC to the surgeon's template (softtrack.reanchor). An AC re-found while an
        instrument covered part of it was placed from its visible part alone: on exp3 (frame
        333, a third covered) 1.46x too large, claimed at J 0.68 until the re-anchoring of the
        track's tenth frame redrew it."""
        cfg, tr, worker = self.config, self._track, self._worker
        surgeon = self._reanchor_template()
        if surgeon is None or worker is None or tr.motion is None:
            return
        if drift_corrected(tr, cfg):
            # the surgeon's own track carries the drawn outline, and drift correction keeps its
            # trackers on the tissue they started on: a redraw could only add the error its
            # alignment frame's motion had (real1: J 0.93 -> 0.89 after the instrument left)
            return
        first_of_refound = tr.hops > 0 and self._reanchor_asked != tr.lineage
        if tr.frames % cfg.reanchor_interval and not first_of_refound:
            return
        if self._covered(p, tr.polygon) > cfg.reanchor_max_covered:
            return
        covering = self._instruments(p, covering=True)
        self._reanchor_asked = tr.lineage
        # a track 0 re-finds from the drawing is the surgeon's own: its motion is from the drawing's frame
        worker.submit_reanchor(self._frame, p, surgeon, tr.polygon.copy(), tr.motion, tr.lineage, covering,
                               tr.hops == 0)

    def _reanchor_template(self):
        """The surgeon's template re-anchoring aligns with the tracked AC; None when re-anchoring
        is off (reanchor_interval 0) or the template has no patch to align."""
        surgeon = self.buffer.surgeon
        if self.config.reanchor_interval <= 0 or surgeon is None or surgeon.patch is None:
            return None
        return surgeon

    def _adopt_reanchor(self, done) -> None:
        """Redraws the tracked AC's reference outline as the worker's re-anchoring found it
        (``done``: ReinitWorker.take_reanchor's), when it was made in a frame of this same track
        and has about the size the surgeon drew; the step of this frame then moves it."""
        if done is None:
            return
        frame, lineage, found, why = done
        tr = self._track
        if lineage == self._held:
            self._held = None  # checked on an uncovered frame: redrawn, or as good as the template's
        if found is not None:
            if tr is None or tr.lineage != lineage:
                why = "its track has ended"
            elif not self._size_consistent(found.polygon):
                why = self._size_refusal(found.polygon)
            else:
                self._track = dataclasses.replace(tr, ref_polygon=found.ref_polygon)
                self.reanchors += 1
        self.last_reanchor = (frame, why)

    def _found(self, p: Processed, t0: float) -> TrackResult:
        """Back to tracking on this frame after a re-initialization or a scene recovery; held
        unclaimed when instruments cover more than refind_hold_covered of the AC (_hold_if_covered)."""
        self._transition("found")
        self._prev = p
        self._hold_if_covered(p)
        return self._result(t0, claim=True)

    def _hold_if_covered(self, p: Processed) -> None:
        """Holds the claim of the AC just re-found when instruments cover more than
        refind_hold_covered of it, until its first re-anchoring (asked on the first frame they
        leave it uncovered, _maybe_reanchor) comes back (_adopt_reanchor). Placed from its
        visible part alone, such an AC can be much too large: on exp3, re-found a third covered,
        1.46x the true area, claimed at J 0.68 until the re-anchoring redrew it. Nothing is held
        when nothing would check it (re-anchoring off, or no surgeon's template to align)."""
        cfg, tr = self.config, self._track
        if cfg.refind_hold_covered >= 1 or tr is None or tr.hops == 0 or self._reanchor_template() is None:
            return
        covered = self._covered(p, tr.polygon)
        if covered > cfg.refind_hold_covered:
            self._held, self.held_covered = tr.lineage, covered

    def _ensure_worker(self) -> ReinitWorker:
        if self._worker is None:  # closed (e.g. at shutdown) and used again
            self._worker = ReinitWorker(self.config)
        return self._worker

    def _unseen(self, t0: float) -> TrackResult:
        """A frame without usable tissue texture (softtrack.visibility), taken as a black-out: no AC
        is claimed, nothing is tracked into it, learnt from it or searched in it, and it does not
        become the previous frame. A tracked AC is lost here as on a tracking failure; a running
        re-initialization is dropped (its catch-up cannot cross this frame). When texture returns
        the AC is found again as after any black-out: by the scene's motion from the last good
        frame, whose appearance it must match (realtime), or by re-initialization."""
        lost = self._lost(self._track) if self._prev is not None else None
        self._transition("unseen", lost)
        if self._scene is not None:  # the tissue may deform meanwhile (_worth_aligning)
            self._scene.unseen = True
        return self._result(t0, claim=False)

    def _clean_appearance(self, track: Track, last_h):
        """The oldest healthy frame of the failed track (up to a second back) and the homography
        from it to the last good frame; None when there is none."""
        if last_h is None:
            return None
        for gray, h_ref_to_clean, lineage in self._healthy:
            if lineage == track.lineage:
                try:
                    return gray, last_h @ np.linalg.inv(h_ref_to_clean)
                except np.linalg.LinAlgError:
                    return None
        return None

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
        if not self._size_consistent(pred.polygon):
            return False
        if self._scene_surgeon:
            found = self._placed_by_surgeon(pred, p)
        elif not pred.accepted and not self._worth_aligning(pred, p):
            return False
        elif self.config.scene_align or not pred.accepted:
            # claimed only if it looks as in the last good frame block by block (as a deformed
            # re-find must; this frame's instruments left out), where the scene's one homography
            # puts it or, when the tissue has deformed meanwhile, where aligning puts it
            found, _ = place_checked(self._scene.patch, self._scene.ref_polygon, self._scene.h, p, self.config,
                                     self._instruments(p, covering=True))
            if found is not None and not pred.accepted and found.score < self.config.scene_deformed_min_score:
                found = None
        else:
            found = pred
        if found is None or not self._size_consistent(found.polygon):
            return False
        polygon, score = found.polygon, found.score
        mask = geometry.polygon_mask(polygon, p.gray.shape) & tissue_of_this_frame()
        pts = corner_points(p.gray, mask, self.config.max_trackers)
        if len(pts) < max(self.config.min_trackers, self.config.min_homography_points):
            return False
        self._start_track(pts, polygon, score, hops=self._scene_hops, p=p)
        self._reinit_count += 1
        self.scene_recoveries += 1
        return True

    def _placed_by_surgeon(self, pred, p: Processed):
        """The surgeon's template aligned where the scene's motion puts the AC (``pred``), when at
        least scene_deformed_min_score of its blocks match there (instruments left out); None
        otherwise, and on the frames it skips (it aligns on the first plausible guess and every
        scene_deformed_every-th after, if instruments cover at most scene_deformed_max_covered of
        it). For an AC lost after it had been re-found: its own look carries that re-find's
        error, the drawing's does not, so the AC claimed is one re-find from the drawing, as a
        template re-initialization's, but found as soon as it is back in view instead of when a
        whole-frame re-initialization next completes."""
        cfg, surgeon = self.config, self._reanchor_template()
        if surgeon is None or cfg.scene_deformed_every <= 0 or not pred.plausible:
            return None
        # the first frame the AC is back (half in view, a plausible warp) and every
        # scene_deformed_every-th after: an alignment costs 7-24 ms of the tracking thread
        self._surgeon_tries += 1
        if (self._surgeon_tries - 1) % cfg.scene_deformed_every:
            return None
        if self._covered(p, pred.polygon) > cfg.scene_deformed_max_covered:
            return None
        guess = outline_correspondence(surgeon.polygon, pred.polygon)
        if guess is None:
            return None
        found, _ = place_checked(surgeon.patch, surgeon.polygon, guess[2], p, cfg,
                                 self._instruments(p, covering=True))
        if found is None or found.score < cfg.scene_deformed_min_score:
            return None
        return found

    def _worth_aligning(self, pred, p: Processed) -> bool:
        """Whether to align the AC where the scene's homography puts it although it failed the
        scene's appearance check (``pred``): after the AC was out of sight (a black-out, out of
        view) the tissue may have deformed, which one homography cannot follow. On the scene's
        first prediction since the loss and every scene_deformed_every-th after (a loss at a
        black-out: its first frame after it), and only when instruments cover at
        most scene_deformed_max_covered of it (see config.py for the figures that chose this)."""
        cfg = self.config
        if cfg.scene_deformed_every <= 0 or not pred.plausible or not self._scene.unseen or \
                (self._scene.predictions - 1) % cfg.scene_deformed_every:
            return False
        return self._covered(p, pred.polygon) <= cfg.scene_deformed_max_covered

    # ------------------------------------------------------------------------ shared parts
    def _instruments(self, p: Processed, covering: bool = False) -> Optional[np.ndarray]:
        """The instrument mask of ``p`` (softtrack.instruments.instrument_masks: with the margin no
        tracker starts in, or the narrower one that covers trackers), made once per frame; None
        when instrument_masking is off."""
        if not self.config.instrument_masking:
            return None
        # three frames, not two: a tracking step asks for this frame, then for the previous one.
        # With two, one miss on the previous frame queued it after this frame, and from then on
        # every step evicted its previous frame and made its masks again: 1.3 ms at 640x360, on a
        # third of softtrack bench's frames. Looked up by the colour image, which is all the masks
        # are made from: a re-find's AC is adopted with a Processed of its own around this frame's
        # colour image (_refinding_realtime), whose masks are this frame's
        for frame, pending in self._instrument_masks:
            if frame.color is p.color:
                return pending.result()[0 if covering else 1]
        masks = instrument_masks(p.color, self.config, self._ac_size)
        done = concurrent.futures.Future()
        done.set_result(masks)
        self._instrument_masks.append((p, done))
        return masks[0 if covering else 1]

    def _preprocess(self, frame: np.ndarray, ac: Optional[np.ndarray]) -> Tuple[Processed, Optional[Visibility]]:
        """(preprocess(frame), the visibility judgement of the frame and ``ac``, None when
        visibility_check is off). The judgement and the frame's instrument masks (which almost
        every frame asks for) are made on a second thread meanwhile: they read only the resized
        colour frame, and OpenCV releases the GIL. The masks are often still being made while LK
        runs. On the 2-core VM this took 1.1 ms off the 8 that resize, gray image, judgement and masks
        took a frame at 640x360 (24 Dec 2026, a throwaway timing of 38 bench frames)."""
        cfg = self.config
        if not (cfg.instrument_masking or cfg.visibility_check):
            return preprocess(frame, cfg), None
        if self._frame_thread is None:
            self._frame_thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="softtrack-frame")
        color = resize(frame, cfg.scale)
        seen = self._frame_thread.submit(judge_visibility, color, ac, cfg) if cfg.visibility_check else None
        masks = self._frame_thread.submit(instrument_masks, color, cfg, self._ac_size) \
            if cfg.instrument_masking else None
        p = Processed(color=color, gray=equalized_gray(color, cfg))
        if masks is not None:
            self._instrument_masks.append((p, masks))
        return p, None if seen is None else seen.result()

    def _covered(self, p: Processed, polygon: np.ndarray) -> float:
        """The share of ``polygon`` the instruments cover in ``p`` (the mask that covers trackers);
        0 when instrument_masking is off."""
        covering = self._instruments(p, covering=True)
        return 0.0 if covering is None else covered_fraction(covering, polygon)

    def _occluded_fraction(self, tr: Track) -> Optional[float]:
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

    def _start_track(self, points: np.ndarray, polygon: np.ndarray, reliability: float,
                     hops: int = 0, p: Optional[Processed] = None) -> None:
        """A new track of ``points`` around ``polygon``, its reference frame ``p`` (the current one)."""
        points = np.asarray(points, np.float32).reshape(-1, 2)[:self.config.max_trackers]
        if p is not None and self.config.surround_width > 0:  # the tissue around it moves with it
            points = np.vstack([points, surround_points(p, polygon, self.config, self._instruments(p),
                                                        self.config.surround_trackers)])
        self._track = start_track(points, polygon, reliability, len(points), hops,
                                  None if p is None else p.gray, self.config.lk_window,
                                  None if p is None else self._instruments(p, covering=True))
        self._last_area = geometry.polygon_area(polygon)

    def _step(self, p: Processed) -> bool:
        """The AC one frame on (softtrack.track.advance, from the previous frame); False on a
        tracking failure or when a re-initialization was asked for (force_reinit)."""
        if self._track is None or self._force:
            self._force = False
            return False
        instruments = self._instruments if self.config.instrument_masking else None
        moved, why = advance(self._track, self._prev, p, self.config, self._lk, self._lk_back, instruments)
        if moved is None:
            self.last_failure = why
            return False
        self._track = moved
        self._last_area = geometry.polygon_area(moved.polygon)
        return True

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
        has = claim and tr is not None and not self.held
        s = self.config.scale
        occluded = self._occluded_fraction(tr) if has else None
        return TrackResult(
            polygon=tr.polygon / s if has else None,
            phase=self.phase,
            reliability=tr.reliability if has else None,
            tracker_reliability=(len(tr.points) / max(1, tr.n_started)) if has else None,
            trackers=len(tr.points) if tr is not None else 0,
            ms=(time.perf_counter() - t0) * 1000.0,
            frame=self._frame,
            reinit_count=self._reinit_count,
            refind_hops=tr.hops if has else None,
            occluded_fraction=occluded,
        )


def warm_up(config: TrackerConfig, size: Tuple[int, int] = (640, 360), timeout: float = 10.0) -> float:
    """Runs a throwaway tracker through a short synthetic clip, re-initialization included, and
    returns the seconds it took.

    A long-running process (the ROS node) calls this before its first real frame: the first
    frames of a fresh tracker otherwise pay for OpenCV's and the detector's first-call set-ups.
    (It was written when the worker imported scikit-learn, which held the GIL for about a second
    while the tracking thread waited on it: 30-140 ms stalls on the first second of a stream. DBSCAN
    is now softtrack.reinit.dbscan, and nothing imports scikit-learn.)  ``size`` is the input frame size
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
