"""The realtime mode's background worker: re-initialization, template extraction, re-anchoring.

The tracker's thread hands work over in "latest wins" slots (a stale request is replaced, never
queued) and picks the results up itself: only it mutates the model buffer. A re-initialization
finds the AC in the frame it was given (softtrack.reinit), then catches it up through the frames
the tracker logged meanwhile (Lucas-Kanade, in strides when far behind), so that the tracker can
adopt it in its current frame. A newer request or a cancel (the AC was found otherwise, a cut)
makes a running one's result stale: it is dropped. A re-anchoring (softtrack.reanchor) aligns the
surgeon's template with a tracked frame's AC; the tracker adopts it only in the same track.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from typing import Deque, Optional, Tuple

import cv2
import numpy as np

from softtrack import geometry, motion_model
from softtrack.config import TrackerConfig
from softtrack.features import detect, make_detector
from softtrack.instruments import instrument_mask, instrument_masks, off_instruments, tissue_mask
from softtrack.model_buffer import Template, make_template
from softtrack.preprocess import Processed, feature_image
from softtrack.priority import lower_current_thread
from softtrack.reanchor import reanchor
from softtrack.reinit import ReinitOutcome, reinitialize
from softtrack.track import lk_params, start_track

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


def template_from_frame(detector, p: Processed, polygon: np.ndarray, frame: int,
                        config: TrackerConfig, hops: int = 0) -> Optional[Template]:
    """A tracking frame's template: the features inside the AC (``hops`` re-finds from the drawing)."""
    # an instrument's features would match the instrument wherever it is later
    covering, wide = (instrument_masks(p.color, config, np.sqrt(geometry.polygon_area(polygon)))
                      if config.instrument_masking else (None, None))
    inside = geometry.polygon_mask(polygon, p.gray.shape) & tissue_mask(p.color, config, wide)
    features = detect(detector, feature_image(p, config), inside, config.max_template_features)
    if len(features) < config.min_trackers:
        return None
    return make_template(features, polygon, frame, "tracking", config, hops=hops, gray=p.gray,
                         instruments=covering)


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


class ReinitWorker:
    """The realtime mode's background thread: re-initialization and template extraction.

    Work is handed over as "latest wins" slots (a stale request is replaced, never queued), and
    results are picked up by the tracker's thread, which alone mutates the model buffer.
    """

    def __init__(self, config: TrackerConfig):
        self.config = config
        self._cv = threading.Condition()
        self._reinit_job = None
        self._template_job = None
        self._reanchor_job = None
        self._reanchor_done = None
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

    def submit_reanchor(self, frame, p, template, polygon, motion, lineage, instruments, from_template_frame):
        """Re-anchoring of the AC ``polygon`` of tracked frame ``p`` (track ``lineage``, moved there
        by ``motion``, from ``template``'s frame when ``from_template_frame``) to ``template``;
        ``instruments``: the frame's covering mask (or None)."""
        with self._cv:
            self._reanchor_job = (frame, p, template, polygon, motion, lineage, instruments, from_template_frame)
            self._cv.notify()

    def take_reanchor(self):
        """(frame, lineage, softtrack.reanchor.Reanchored or None, why) of the last re-anchoring
        done since the last call, or None."""
        with self._cv:
            done, self._reanchor_done = self._reanchor_done, None
            return done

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
        if cfg.worker_nice > 0:
            lower_current_thread(cfg.worker_nice)
        detector = make_detector(cfg)
        lk = lk_params(cfg)[0]  # the tracker's forward pass
        while True:
            with self._cv:
                while not self._stopped and self._reinit_job is None and self._template_job is None \
                        and self._reanchor_job is None:
                    self._cv.wait()
                if self._stopped:
                    return
                if self._reinit_job is not None:
                    job, kind = self._reinit_job, "reinit"
                    self._reinit_job = None
                elif self._template_job is not None:
                    job, kind = self._template_job, "template"
                    self._template_job = None
                else:
                    job, kind = self._reanchor_job, "reanchor"
                    self._reanchor_job = None
            try:
                if kind == "reinit":
                    self._do_reinit(job, detector, lk)
                elif kind == "reanchor":
                    frame, p, template, polygon, motion, lineage, instruments, exact = job
                    found, why = reanchor(template, polygon, motion, p, cfg, instruments, exact)
                    with self._cv:
                        self._reanchor_done = (frame, lineage, found, why)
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
                elif kind == "reanchor":
                    with self._cv:
                        self._reanchor_done = (job[0], job[5], None, f"error: {exc!r}")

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
        outcome = reinitialize(p, features, templates, area, cfg)
        covering = wide = None
        if outcome.accepted and cfg.instrument_masking:  # margins capped by the size of the AC found
            covering, wide = instrument_masks(p.color, cfg, np.sqrt(geometry.polygon_area(outcome.polygon)))
        outcome = trackers_off_instruments(outcome, p.color, cfg, wide)
        track, frame_at, gray_at = None, frame, p.gray
        if outcome.accepted:
            outcome.template = make_template(outcome.tracker_features, outcome.polygon, frame,
                                             "reinit", cfg, outcome.reliability, outcome.hops, gray=p.gray,
                                             instruments=covering)
            track = start_track(outcome.tracker_points, outcome.polygon, outcome.reliability,
                                cfg.max_trackers, outcome.hops, p.gray, cfg.lk_window, covering)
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
