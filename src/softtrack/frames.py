"""Frame sources for the command line: a video file or a folder of images (file-name order), and
the pacing that feeds them at a video's rate."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Iterator, Tuple

# FFmpeg's own log lines ("moov atom not found") would precede softtrack's one-line error.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

import cv2  # noqa: E402
import numpy as np

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"}


def wait_until_due(start: float, index: int, fps: float) -> None:
    """Sleeps until frame ``index`` is due when frames come at ``fps`` a second from ``start`` (a
    ``time.perf_counter()`` reading); at once when it is late or ``fps`` is not positive. By the
    clock, not by the frame before: a slow frame is not made up by delaying all the later ones."""
    if not fps or fps <= 0:
        return
    wait = start + index / fps - time.perf_counter()
    if wait > 0:
        time.sleep(wait)


class InputError(ValueError):
    """Input that cannot be read; the message says why, in one line."""


class FrameSource:
    """Iterates ``(index, frame)``; ``frame`` is whatever the file holds (gray stays gray, so the
    tracker can refuse it with a clear message).  ``len()`` is known for folders, estimated for
    videos."""

    def __init__(self, path: str):
        self.path = Path(path)
        self._files = None
        self._cap = None
        if not self.path.exists():
            raise InputError(f"input not found: {path}")
        if self.path.is_dir():
            self._files = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._files:
                raise InputError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) in folder {path}")
        else:
            cap = cv2.VideoCapture(str(self.path))
            if not cap.isOpened():
                raise InputError(f"cannot read {path} as a video")
            self._cap = cap
        self.fps = (self._cap.get(cv2.CAP_PROP_FPS) if self._cap is not None else 0.0) or 25.0

    def __len__(self) -> int:
        if self._files is not None:
            return len(self._files)
        return max(0, int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT)))

    def __iter__(self) -> Iterator[Tuple[int, np.ndarray]]:
        if self._files is not None:
            for i, f in enumerate(self._files):
                img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
                if img is None:
                    raise InputError(f"frame {i}: cannot read image {f.name}")
                if img.dtype == np.uint16:  # 16-bit PNGs: keep the tracker's 8-bit contract
                    img = (img >> 8).astype(np.uint8)
                if img.ndim == 3 and img.shape[2] == 4:
                    img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
                yield i, img
        else:
            i = 0
            while True:
                ok, img = self._cap.read()
                if not ok:
                    break
                yield i, img
                i += 1

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
