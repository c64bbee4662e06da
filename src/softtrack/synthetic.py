"""Image sequences with an exactly known motion, made from one real tissue image.

Each frame is the source image seen through a known homography (smooth pan, rotation and zoom), so
the true AC polygon of every frame is known: used by the tests and by ``softtrack bench``.  It is
2D warping, not a 3D scene: the simulator (``softtrack simulate``) is for accuracy studies.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from softtrack import footage, geometry


def data_dir() -> Path:
    """The real footage's folder (softtrack.footage: $SOFTTRACK_DATA, ../shared/data or the cache)."""
    return footage.data_dir()


def tissue_image() -> np.ndarray:
    """A real in-vivo frame (porcine abdomen, 1280x1024) of the footage (SurgT pair 0000)."""
    path = data_dir() / "surgt_stereo" / "left" / "0000.png"
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"shared tissue image not found: {path}")
    return img


@dataclass
class Motion:
    """Frame-t homography from the source image to the output frame."""
    out_size: Tuple[int, int] = (1280, 720)
    pan: Tuple[float, float] = (1.5, 0.8)  #: px/frame (output pixels)
    pan_period: float = 120.0  #: frames; the pan is a sinusoid so the view stays on the tissue
    rotation_deg: float = 8.0  #: amplitude
    zoom: float = 0.08  #: relative amplitude
    jumps: Sequence[Tuple[int, float, float]] = ()  #: (frame, dx, dy): sudden shifts from then on

    def homography(self, src_size: Tuple[int, int], t: int) -> np.ndarray:
        sw, sh = src_size
        ow, oh = self.out_size
        w = 2 * np.pi * t / self.pan_period
        dx = self.pan[0] * self.pan_period / (2 * np.pi) * np.sin(w)
        dy = self.pan[1] * self.pan_period / (2 * np.pi) * np.sin(0.7 * w)
        for f, jx, jy in self.jumps:
            if t >= f:
                dx, dy = dx + jx, dy + jy
        angle = self.rotation_deg * np.sin(0.5 * w)
        scale = (1.0 + self.zoom * np.sin(0.3 * w)) * min(ow / sw, oh / sh) * 1.15
        m = cv2.getRotationMatrix2D((sw / 2.0, sh / 2.0), angle, scale)
        m[0, 2] += ow / 2.0 - sw / 2.0 + dx
        m[1, 2] += oh / 2.0 - sh / 2.0 + dy
        return np.vstack([m, [0, 0, 1]])


@dataclass
class Sequence_:
    frames: List[np.ndarray]
    truth: List[Optional[np.ndarray]]  #: true polygon per frame (None when blacked out)
    polygon: np.ndarray  #: the AC on frame 0
    blackout: List[bool] = field(default_factory=list)


def default_polygon(out_size: Tuple[int, int]) -> np.ndarray:
    """An irregular pentagon near the frame centre, about 20 % of the width across."""
    w, h = out_size
    c = np.array([w * 0.5, h * 0.52])
    r = 0.11 * w
    angles = np.deg2rad([90, 160, 220, 300, 20])
    radii = np.array([1.0, 0.8, 1.1, 0.9, 1.05]) * r
    return c + np.stack([np.cos(angles) * radii, -np.sin(angles) * radii], axis=1)


def make_sequence(n_frames: int, motion: Optional[Motion] = None,
                  blackouts: Sequence[Tuple[int, int]] = (), source: Optional[np.ndarray] = None,
                  polygon: Optional[np.ndarray] = None, noise: float = 2.0, seed: int = 0,
                  occluders: Sequence[Tuple[int, int, Tuple[int, int, int, int]]] = ()) -> Sequence_:
    """Frames of ``source`` under ``motion``; frames in [start, stop) of ``blackouts`` are black;
    ``occluders`` (start, stop, (x0, y0, x1, y1)) paint a flat, instrument-gray box over frames
    [start, stop) (the truth is still the tissue's polygon underneath)."""
    motion = motion or Motion()
    src = tissue_image() if source is None else source
    sh, sw = src.shape[:2]
    rng = np.random.default_rng(seed)
    h0 = motion.homography((sw, sh), 0)
    poly0 = default_polygon(motion.out_size) if polygon is None else np.asarray(polygon, float)
    src_poly = geometry.transform_points(np.linalg.inv(h0), poly0)
    frames, truth, dark = [], [], []
    for t in range(n_frames):
        is_dark = any(a <= t < b for a, b in blackouts)
        if is_dark:
            img = np.zeros((motion.out_size[1], motion.out_size[0], 3), np.uint8)
        else:
            ht = motion.homography((sw, sh), t)
            img = cv2.warpPerspective(src, ht, motion.out_size, flags=cv2.INTER_LINEAR,
                                      borderMode=cv2.BORDER_REFLECT)
            for a, b, (x0, y0, x1, y1) in occluders:
                if a <= t < b:
                    img[y0:y1, x0:x1] = (150, 150, 155)
            if noise > 0:
                img = cv2.add(img, rng.normal(0, noise, img.shape).astype(np.int16), dtype=cv2.CV_8U)
        frames.append(img)
        truth.append(None if is_dark else geometry.transform_points(motion.homography((sw, sh), t), src_poly))
        dark.append(is_dark)
    return Sequence_(frames, truth, poly0, dark)


def iter_blackout_sequence(n_frames: int, out_size=(1280, 720), every: int = 60, length: int = 3):
    """Generator for benchmarks: a panning sequence with a short black-out every ``every`` frames
    (each forces a re-initialization) and a jump of the view after each black-out."""
    blackouts = [(s, s + length) for s in range(every, n_frames, every)]
    jumps = [(b, 25.0 * ((i % 2) * 2 - 1), 15.0) for i, (_, b) in enumerate(blackouts)]
    return make_sequence(n_frames, Motion(out_size=out_size, jumps=jumps), blackouts)


# --- a real frame made unusable, as a total occlusion, a blown-out exposure or smoke would: the
# cases the visibility check (softtrack.visibility) must and must not fire on; its test and
# tools/visibility_thresholds.py use the same ones

def darken(img, gain, rng):
    """Darkened to ``gain`` of its brightness, with sensor noise."""
    return np.clip(img * gain + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)


def blow_out(img, gain, rng):
    """Over-exposed: ``gain`` times brighter plus 40, with sensor noise."""
    return np.clip(img * gain + 40.0 + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)


def haze(img, opacity, rng):
    """Smoke: a grey-white veil of about ``opacity`` (slowly varying), which also blurs."""
    h, w = img.shape[:2]
    # the veil varies smoothly, over tens of pixels (as the simulator's smoke, render.py)
    coarse = cv2.GaussianBlur(rng.normal(0, 1, (h // 16 + 1, w // 16 + 1)).astype(np.float32), (0, 0), 2.0)
    vary = cv2.resize(coarse / max(float(coarse.std()), 1e-6), (w, h), interpolation=cv2.INTER_CUBIC)
    alpha = np.clip(opacity + 0.08 * vary, 0, 1)[..., None]
    out = img * (1 - alpha) + np.array([215, 215, 220], np.float32) * alpha
    out = cv2.GaussianBlur(out.astype(np.float32), (0, 0), 1.0 + 2.0 * opacity)
    return np.clip(out + rng.normal(0, 1.5, img.shape), 0, 255).astype(np.uint8)
