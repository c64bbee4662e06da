"""Frame pre-processing of the thesis (section 4.1), as small pure functions.

``preprocess(frame, config)`` returns a :class:`Processed` frame: the resized colour frame, the
equalized gray image (what Lucas-Kanade tracks) and, on request, the "enhanced edges" (Canny mask x
equalized gray, what features are detected on).  Edges are computed only when needed because most
frames are only tracked.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Optional

import cv2
import numpy as np

from softtrack.config import TrackerConfig


@dataclass
class Processed:
    color: np.ndarray  #: resized BGR frame (processing resolution)
    gray: np.ndarray  #: CLAHE + gamma + Gaussian + gray + histogram equalization, uint8
    edges: Optional[np.ndarray] = None  #: enhanced edges, uint8 (None until computed)

    @property
    def size(self):
        """(width, height) of the processed frame."""
        return self.gray.shape[1], self.gray.shape[0]


@lru_cache(maxsize=8)
def _gamma_lut(gamma: float) -> np.ndarray:
    return np.clip(((np.arange(256) / 255.0) ** gamma) * 255.0 + 0.5, 0, 255).astype(np.uint8)


@lru_cache(maxsize=8)
def _clahe(clip: float, tiles: int):
    return cv2.createCLAHE(clipLimit=clip, tileGridSize=(tiles, tiles))


def resize(frame: np.ndarray, scale: float) -> np.ndarray:
    """Area-averaged downscale (no aliasing of vessel texture)."""
    if scale == 1.0:
        return frame
    h, w = frame.shape[:2]
    size = (max(1, int(round(w * scale))), max(1, int(round(h * scale))))
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA)


def clahe_lab(bgr: np.ndarray, clip: float, tiles: int) -> np.ndarray:
    """CLAHE on the L channel of Lab: local contrast without shifting the tissue's colours."""
    lab = cv2.cvtColor(bgr, cv2.COLOR_BGR2LAB)
    # the channel copied out and back, not the strided view lab[:, :, 0] (CLAHE alone took 0.99 ms
    # on the view, 0.43 on a copy): the same pixels; equalized_gray 3.57 -> 3.19 ms at 640x360
    # (medians of 30 interleaved rounds, 2-core VM, 25 Dec 2026)
    cv2.insertChannel(_clahe(clip, tiles).apply(cv2.extractChannel(lab, 0)), lab, 0)
    return cv2.cvtColor(lab, cv2.COLOR_LAB2BGR)


def equalized_gray(bgr: np.ndarray, config: TrackerConfig) -> np.ndarray:
    """CLAHE -> gamma -> Gaussian -> histogram equalization, ending in gray: on the colour image
    (CLAHE on Lab L; ``config.enhance_on == "color"``, the thesis), on Lab's L alone ("lightness")
    or on its gray image ("gray")."""
    k = config.gaussian_ksize
    if config.enhance_on in ("gray", "lightness"):
        if bgr.ndim == 2:
            img = bgr
        elif config.enhance_on == "lightness":  # Lab's L, as the thesis's CLAHE sees it
            img = cv2.extractChannel(cv2.cvtColor(bgr, cv2.COLOR_BGR2LAB), 0)
        else:
            img = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        img = _clahe(config.clahe_clip_limit, config.clahe_tiles).apply(img)
        img = cv2.GaussianBlur(cv2.LUT(img, _gamma_lut(config.gamma)), (k, k), 0)
        return cv2.equalizeHist(img)
    img = clahe_lab(bgr, config.clahe_clip_limit, config.clahe_tiles)
    img = cv2.LUT(img, _gamma_lut(config.gamma), dst=img)  # in place: clahe_lab's own copy
    img = cv2.GaussianBlur(img, (k, k), 0)
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return cv2.equalizeHist(gray)


def enhanced_edges(gray: np.ndarray, low: float, high: float) -> np.ndarray:
    """Canny edges (thresholds relative to the largest gradient, as MATLAB's) times the gray image."""
    dx = cv2.Sobel(gray, cv2.CV_16S, 1, 0, ksize=3)
    dy = cv2.Sobel(gray, cv2.CV_16S, 0, 1, ksize=3)
    mag = cv2.magnitude(dx.astype(np.float32), dy.astype(np.float32))
    peak = float(mag.max())
    if peak <= 0:
        return np.zeros_like(gray)
    edges = cv2.Canny(dx, dy, low * peak, high * peak, L2gradient=True)
    return cv2.bitwise_and(gray, gray, mask=edges)


def preprocess(frame: np.ndarray, config: TrackerConfig, with_edges: bool = False) -> Processed:
    """The thesis pre-processing of one BGR frame at ``config.scale``."""
    color = resize(frame, config.scale)
    gray = equalized_gray(color, config)
    out = Processed(color=color, gray=gray)
    if with_edges:
        ensure_edges(out, config)
    return out


def ensure_edges(p: Processed, config: TrackerConfig) -> np.ndarray:
    """Computes the enhanced edges of ``p`` once."""
    if p.edges is None:
        p.edges = enhanced_edges(p.gray, config.canny_low, config.canny_high)
    return p.edges


def feature_image(p: Processed, config: TrackerConfig) -> np.ndarray:
    """The image features are detected and described on: the enhanced edges (the thesis) or the
    equalized gray image (``config.feature_image``)."""
    return ensure_edges(p, config) if config.feature_image == "edges" else p.gray
