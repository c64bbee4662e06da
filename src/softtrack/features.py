"""Feature detection and description (thesis section 4.2): KAZE, or AKAZE in the realtime preset.

Features are detected on the enhanced-edge image, optionally inside a mask.  A :class:`FeatureSet`
keeps the keypoint coordinates, responses and descriptors as arrays (what matching and the model
buffer need) rather than OpenCV keypoint objects.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from softtrack.config import TrackerConfig


@dataclass
class FeatureSet:
    points: np.ndarray  #: (N, 2) float32 keypoint coordinates, processed-frame pixels
    responses: np.ndarray  #: (N,) float32 detector responses
    descriptors: Optional[np.ndarray]  #: (N, D) descriptors (float32 for KAZE, uint8 for AKAZE)

    def __len__(self) -> int:
        return len(self.points)

    def strongest(self, n: int) -> "FeatureSet":
        """The ``n`` features with the largest response."""
        if len(self) <= n:
            return self
        idx = np.argsort(-self.responses, kind="stable")[:n]
        desc = None if self.descriptors is None else self.descriptors[idx]
        return FeatureSet(self.points[idx], self.responses[idx], desc)

    def mean_top_response(self, n: int) -> float:
        """Mean response of the ``n`` strongest features (0 when there are none)."""
        if len(self) == 0:
            return 0.0
        return float(np.mean(np.sort(self.responses)[::-1][:n]))

    @staticmethod
    def empty(descriptor_dtype=np.float32) -> "FeatureSet":
        return FeatureSet(np.zeros((0, 2), np.float32), np.zeros(0, np.float32),
                          np.zeros((0, 64), descriptor_dtype))


def make_detector(config: TrackerConfig):
    """A new OpenCV feature detector for the configured kind (detectors are not thread-safe)."""
    if config.detector == "kaze":
        return cv2.KAZE_create(threshold=config.kaze_threshold, nOctaves=config.kaze_octaves,
                               nOctaveLayers=config.kaze_octave_layers)
    return cv2.AKAZE_create(threshold=config.akaze_threshold, nOctaves=config.kaze_octaves,
                            nOctaveLayers=config.kaze_octave_layers)


def norm_type(config: TrackerConfig) -> int:
    """The descriptor distance: L2 for KAZE's float descriptors, Hamming for AKAZE's binary ones."""
    return cv2.NORM_L2 if config.detector == "kaze" else cv2.NORM_HAMMING


def detect(detector, image: np.ndarray, mask: Optional[np.ndarray] = None,
           max_features: Optional[int] = None, roi_margin: int = 24) -> FeatureSet:
    """Detects and describes features of ``image`` inside ``mask``.

    With a mask, only the mask's bounding box (plus a margin for the descriptor support) is
    processed: KAZE's nonlinear scale space costs in proportion to the pixels it sees.
    """
    x0 = y0 = 0
    sub, sub_mask = image, mask
    if mask is not None:
        ys, xs = np.nonzero(mask)
        if len(xs) == 0:
            return FeatureSet.empty()
        h, w = image.shape[:2]
        x0, y0 = max(0, xs.min() - roi_margin), max(0, ys.min() - roi_margin)
        x1, y1 = min(w, xs.max() + roi_margin + 1), min(h, ys.max() + roi_margin + 1)
        sub, sub_mask = image[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    keypoints, descriptors = detector.detectAndCompute(sub, sub_mask)
    if not keypoints:
        return FeatureSet.empty()
    pts = np.array([k.pt for k in keypoints], np.float32) + np.float32([x0, y0])
    resp = np.array([k.response for k in keypoints], np.float32)
    fs = FeatureSet(pts, resp, descriptors)
    return fs.strongest(max_features) if max_features else fs


def shi_tomasi_corners(gray: np.ndarray, n: int, min_distance: float,
                       mask: Optional[np.ndarray] = None) -> np.ndarray:
    """Up to ``n`` Shi-Tomasi corners (N x 2 float32, ``gray``'s pixels) inside ``mask``.

    OpenCV computes the corner response over the whole image whatever the mask, which made this the
    slowest call of a frame (10-50 ms under load at 640x360): the work is cropped to the mask's
    bounding box (plus a margin, so the response inside is unchanged).
    """
    empty = np.zeros((0, 2), np.float32)
    if n <= 0:
        return empty
    x0 = y0 = 0
    if mask is not None:
        x, y, w, h = cv2.boundingRect(mask)
        if w == 0 or h == 0:
            return empty
        margin = 4
        x0, y0 = max(0, x - margin), max(0, y - margin)
        x1, y1 = min(gray.shape[1], x + w + margin), min(gray.shape[0], y + h + margin)
        gray, mask = gray[y0:y1, x0:x1], mask[y0:y1, x0:x1]
    c = cv2.goodFeaturesToTrack(gray, n, 0.01, min_distance, mask=mask)
    if c is None:
        return empty
    return (c.reshape(-1, 2) + np.array([x0, y0], np.float32)).astype(np.float32)
