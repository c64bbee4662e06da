"""Whether a frame shows tissue texture the tracker can use: no AC is claimed on one that does not.

A frame darkened to near black (a total occlusion), blown out to white or filled by dense smoke
shows nothing, yet the tracker's pre-processing equalizes its histogram and Lucas-Kanade goes on
"tracking" the amplified noise: on a bag with 17-18 such frames the AC stayed ``valid=true``.

The test is cheap (it runs on every frame) and coarse on purpose: the processed colour frame is
averaged into ``visibility_blocks_across`` blocks across its width (square; 8 px at 640 wide),
and a block has usable texture when

* its mean luminance is at least ``visibility_dark`` (not black),
* its darkest channel's mean is below ``visibility_saturated`` (not blown out to white),
* its mean colour has an HSV saturation of at least ``visibility_min_saturation`` (tissue:
  dense smoke, a white-out and the grey and white instruments are colourless), and
* the detail of it and its 8 neighbours (block means less the mean of their 5x5 blocks) spans
  at least ``visibility_min_contrast`` grey levels: tissue structure at the scale of a few
  blocks. Sensor noise averages out in a block's mean, so a dark, noisy frame is not "textured";
  smoke flattens the tissue's detail, and its own drift is too smooth to count.

A frame is usable when at least ``visibility_min_fraction`` of its blocks are, and, when an AC is
given, at least that share of the blocks inside it: the tissue part of the frame and of the AC,
since an instrument's blocks do not count (an AC half under the white irrigator still passes).
Hiding the whole AC behind an instrument is the tracker's business, and its instrument mask's.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from softtrack.config import TrackerConfig

_NEIGHBOURS = np.ones((3, 3), np.uint8)
#: an AC over fewer blocks is not judged on its own (one or two blocks say little), only the frame
_MIN_AC_BLOCKS = 4


@dataclass(frozen=True)
class Visibility:
    usable: bool  #: whether an AC may be claimed in this frame
    frame_fraction: float  #: share of the frame's blocks with usable texture
    #: share of the AC's blocks with it (None: no AC given, or fewer than 4 blocks of it in view)
    ac_fraction: Optional[float]
    #: "" when usable, else what most unusable blocks are: "dark", "saturated" (white) or "flat"
    #: (without detail or colour: smoke)
    reason: str

    def describe(self) -> str:
        """One line for logs: why no AC is claimed."""
        ac = "" if self.ac_fraction is None else f", {self.ac_fraction:.0%} of the AC's"
        return f"no usable tissue texture ({self.reason}): {self.frame_fraction:.0%} of the frame's blocks{ac}"


def block_size(width: int, config: TrackerConfig) -> int:
    """The side of a block in pixels of a frame ``width`` wide: ``visibility_blocks_across`` across
    it (the thresholds were chosen at 640 px wide, 8 px blocks), at least 2."""
    return max(2, int(round(width / config.visibility_blocks_across)))


def usable_blocks(color: np.ndarray, config: TrackerConfig) -> tuple:
    """Per block (block_size) of the BGR frame ``color``: (usable, dark,
    saturated) boolean arrays of shape (rows, columns); partial blocks at the edges are left out."""
    b = block_size(color.shape[1], config)
    h, w = color.shape[:2]
    rows, cols = max(1, h // b), max(1, w // b)
    # every second row of each block is averaged (a view, no copy): half the cost, and the mean of
    # half a block's pixels still averages sensor noise out
    means = cv2.resize(color[:rows * b:2, :cols * b], (cols, rows), interpolation=cv2.INTER_AREA)
    lum = cv2.cvtColor(means, cv2.COLOR_BGR2GRAY)
    dark = lum < config.visibility_dark
    # cv2's per-pixel min and max of the channels: numpy's along the channel axis took 80 us each
    blue, green, red = cv2.split(means)
    darkest = cv2.min(cv2.min(blue, green), red)
    brightest = cv2.max(cv2.max(blue, green), red).astype(np.float32)
    # all three channels clipped: white. One clipped channel (yellow fat under strong light) still
    # has texture in the others (simulator exp5 at exposure 1.35)
    saturated = darkest >= config.visibility_saturated
    # tissue has colour; smoke, a white-out, grey and white instruments have next to none. Judged on
    # the block's mean colour, HSV's saturation (max - min) / max
    colourless = brightest - darkest < config.visibility_min_saturation * np.maximum(brightest, 1.0)
    # detail: the block means less their 5x5 neighbourhood's mean. Smoke's own drift is smooth over
    # tens of pixels and cancels out; a haze of 95 % varying by 8 % spanned 6 grey levels over 3x3
    # blocks without this, as much as 70 % haze over tissue
    f = lum.astype(np.float32)
    detail = f - cv2.blur(f, (5, 5), borderType=cv2.BORDER_REFLECT)
    contrast = cv2.dilate(detail, _NEIGHBOURS) - cv2.erode(detail, _NEIGHBOURS)
    usable = ~dark & ~saturated & ~colourless & (contrast >= config.visibility_min_contrast)
    return usable, dark, saturated


def judge_visibility(color: np.ndarray, polygon: Optional[np.ndarray], config: TrackerConfig) -> Visibility:
    """Whether ``color`` (the processed BGR frame) shows usable tissue texture, in the whole frame and
    inside ``polygon`` (the AC in ``color``'s pixels, or None)."""
    usable, dark, saturated = usable_blocks(color, config)
    need = config.visibility_min_fraction
    frame_fraction = float(usable.mean())
    ac_fraction, inside = None, None
    if polygon is not None:
        b = block_size(color.shape[1], config)
        inside = np.zeros(usable.shape, np.uint8)
        # block (r, c) covers pixels [c*b, (c+1)*b): its centre is at (c + 0.5) * b
        cv2.fillPoly(inside, [np.round(np.asarray(polygon, np.float64) / b - 0.5).astype(np.int32)], 1)
        inside = inside.astype(bool)
        if inside.sum() >= _MIN_AC_BLOCKS:
            ac_fraction = float(usable[inside].mean())
        else:
            inside = None
    ok = frame_fraction >= need and (ac_fraction is None or ac_fraction >= need)
    reason = ""
    if not ok:
        where = inside if ac_fraction is not None and ac_fraction < need else np.ones(usable.shape, bool)
        bad = where & ~usable
        counts = {"dark": int((bad & dark).sum()), "saturated": int((bad & saturated & ~dark).sum()),
                  "flat": int((bad & ~dark & ~saturated).sum())}
        reason = max(counts, key=counts.get)
    return Visibility(ok, frame_fraction, ac_fraction, reason)
