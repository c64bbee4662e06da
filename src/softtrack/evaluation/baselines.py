"""Two trackers of other designs, for the benchmark suite, writing the same OUT.jsonl format.

* :class:`LKHomographyBaseline`: the textbook pipeline without re-detection.  Shi-Tomasi corners
  (``goodFeaturesToTrack``) inside the polygon on frame 0, pyramidal Lucas-Kanade frame to frame,
  a RANSAC homography from the surviving points' frame-0 positions to their current positions
  moves the frame-0 polygon.  It claims a polygon while at least 4 points survive and never
  detects new points, so once lost it stays lost.
* :class:`CSRTBaseline`: OpenCV's CSRT correlation-filter tracker (the SurgT challenge's strong
  baseline) on the polygon's bounding box; the polygon is the initial polygon translated and
  scaled with the box.  No AC when CSRT reports failure.

Both take BGR frames and report per frame (polygon or None, phase, live trackers); :func:`run`
adds timing and writes OUT.jsonl.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Iterator, Optional, Tuple

import cv2
import numpy as np

from softtrack.cli import UserError

from .records import parse_polygon, write_out_line

class LKHomographyBaseline:
    """Pyramidal LK + RANSAC homography from frame 0, no re-detection (module docstring)."""

    max_corners = 300
    quality_level = 0.01
    min_distance = 5
    lk_window = (21, 21)
    lk_max_level = 3
    ransac_threshold = 3.0  #: px
    min_points = 4

    def init(self, frame_bgr: np.ndarray, polygon: np.ndarray) -> Tuple[np.ndarray, str, int]:
        self.polygon0 = np.asarray(polygon, np.float32).reshape(-1, 1, 2)
        gray = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2GRAY)
        mask = np.zeros(gray.shape, np.uint8)
        cv2.fillPoly(mask, [np.round(self.polygon0).astype(np.int32)], 255)
        corners = cv2.goodFeaturesToTrack(gray, self.max_corners, self.quality_level,
                                          self.min_distance, mask=mask)
        corners = np.zeros((0, 1, 2), np.float32) if corners is None else corners
        self.points0 = corners.astype(np.float32)
        self.points = self.points0.copy()
        self.previous = gray
        return self.polygon0.reshape(-1, 2), "init", len(self.points)

    def update(self, frame_bgr: np.ndarray) -> Tuple[Optional[np.ndarray], str, int]:
        gray = cv2.cvtColor(frame_bgr, cv2.COLOR_BGR2GRAY)
        if len(self.points) >= self.min_points:
            moved, status, _ = cv2.calcOpticalFlowPyrLK(
                self.previous, gray, self.points, None, winSize=self.lk_window,
                maxLevel=self.lk_max_level,
                criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
            height, width = gray.shape
            inside = ((moved[:, 0, 0] >= 0) & (moved[:, 0, 0] < width)
                      & (moved[:, 0, 1] >= 0) & (moved[:, 0, 1] < height))
            keep = (status.ravel() == 1) & inside
            self.points, self.points0 = moved[keep], self.points0[keep]
        self.previous = gray
        if len(self.points) < self.min_points:
            return None, "lost", len(self.points)
        homography, _ = cv2.findHomography(self.points0, self.points, cv2.RANSAC,
                                           self.ransac_threshold)
        if homography is None:
            return None, "lost", len(self.points)
        polygon = cv2.perspectiveTransform(self.polygon0, homography).reshape(-1, 2)
        return polygon, "tracking", len(self.points)


class CSRTBaseline:
    """OpenCV CSRT on the polygon's bounding box (module docstring)."""

    def init(self, frame_bgr: np.ndarray, polygon: np.ndarray) -> Tuple[np.ndarray, str, int]:
        self.polygon0 = np.asarray(polygon, np.float64).reshape(-1, 2)
        x, y, w, h = cv2.boundingRect(np.round(self.polygon0).astype(np.int32))
        self.box0 = (x, y, max(w, 1), max(h, 1))
        self.tracker = cv2.TrackerCSRT_create()
        self.tracker.init(frame_bgr, self.box0)
        return self.polygon0, "init", 1

    def update(self, frame_bgr: np.ndarray) -> Tuple[Optional[np.ndarray], str, int]:
        ok, box = self.tracker.update(frame_bgr)
        if not ok:
            return None, "lost", 0
        return self.polygon_for_box(box), "tracking", 1

    def polygon_for_box(self, box) -> np.ndarray:
        """The initial polygon translated and scaled as the initial box became ``box``."""
        x0, y0, w0, h0 = self.box0
        x1, y1, w1, h1 = (float(v) for v in box)
        centre0 = np.array([x0 + w0 / 2.0, y0 + h0 / 2.0])
        centre1 = np.array([x1 + w1 / 2.0, y1 + h1 / 2.0])
        return centre1 + (self.polygon0 - centre0) * np.array([w1 / w0, h1 / h0])


BASELINES = {"lk": LKHomographyBaseline, "csrt": CSRTBaseline}


def iter_frames(source) -> Iterator[np.ndarray]:
    """BGR frames of a video file or a folder of images (the tracker's own frame reader).

    The source is opened at once (a missing input fails before any output is written)."""
    from softtrack.frames import FrameSource, InputError

    try:
        frames = FrameSource(str(source))
    except InputError as exc:
        raise UserError(str(exc)) from None

    def generate():
        try:
            for _, image in frames:
                yield cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image
        except InputError as exc:
            raise UserError(str(exc)) from None
        finally:
            frames.close()

    return generate()


def load_polygon_file(path) -> np.ndarray:
    """The polygon of a POLY.json file ({"polygon": [[x, y], ...]}), at least 3 points."""
    from softtrack.track_cli import read_polygon_file

    polygon = parse_polygon(read_polygon_file(str(path)), str(path))
    if polygon is None or len(polygon) < 3:
        raise UserError(f"{path}: the polygon needs at least 3 points")
    return polygon


def run(method: str, frames, polygon: np.ndarray, stream) -> int:
    """Track ``polygon`` through ``frames`` with baseline ``method``; one OUT line per frame.

    ``ms`` is the baseline's own time per frame (reading the frame excluded).  Returns the number
    of frames written.
    """
    tracker = BASELINES[method]()
    count = 0
    for index, frame in enumerate(frames):
        start = time.perf_counter()
        if index == 0:
            result, phase, trackers = tracker.init(frame, polygon)
        else:
            result, phase, trackers = tracker.update(frame)
        ms = (time.perf_counter() - start) * 1000.0
        write_out_line(stream, index, phase, result, None, None, trackers, ms)
        count += 1
    return count


def run_baseline_cli(method: str, source, polygon_path, output) -> int:
    polygon = load_polygon_file(polygon_path)
    frames = iter_frames(source)
    output = Path(output)
    try:
        with output.open("w") as stream:
            count = run(method, frames, polygon, stream)
    except OSError as exc:
        raise UserError(f"cannot write {output}: {exc}") from None
    if count == 0:
        raise UserError(f"no frames in {source}")
    return 0
