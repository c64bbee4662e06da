"""Does an AC look where a motion puts it as it looked where it was found?

One check, used where the AC is found again (softtrack.reinit's deformed re-find) and while it is
tracked (softtrack.track's appearance stage): the current frame is warped back into the frame the AC
was taken from by the fitted motion (a homography or a deformable field), both are blurred, and the
AC's ``block`` x ``block`` tiles are compared by normalized cross-correlation. The share of tiles
that correlate at ``ncc_min`` or better is the score: 1 for an AC that is where the motion says, near
the 0.2-0.4 of unrelated tissue for one that is not. Pixels an instrument covers now are left out
(``exclude``), so a tool over the AC lowers the number of tiles compared, not the score.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from softtrack import geometry

#: the blur before the block correlations (as the scene recovery's check, scene_motion)
_SIGMA = 2.0
#: the frame is warped back on a grid this coarse (px), interpolated in between: a deformable
#: field is smooth, and evaluating it at every pixel of the patch cost ~4x as much
_STEP = 2
#: a tile is compared when at least this share of it is inside the AC, in view and uncovered
_TILE_INSIDE = 0.6
#: masked_ncc is 0 over fewer pixels than this
_NCC_MIN_PIXELS = 50


@dataclass(frozen=True)
class Agreement:
    score: float  #: share of the compared tiles that correlate at ncc_min or better (0 when none)
    tiles: int  #: tiles compared
    visible: float  #: share of the AC's area inside the current frame
    #: tiles that would be compared if no instrument covered any (inside the AC and in view)
    possible: int = 0
    #: the normalized cross-correlation of all the pixels compared at once (0 when none): finer
    #: than the score, which only counts tiles above ncc_min
    ncc: float = 0.0

    @property
    def compared(self) -> float:
        """The share of the AC's tiles in view that were compared (the others are covered)."""
        return self.tiles / self.possible if self.possible else 0.0


def agreement(patch, ref_poly: np.ndarray, motion, gray: np.ndarray, block: int, ncc_min: float,
              exclude: Optional[np.ndarray] = None) -> Agreement:
    """How much of the AC ``gray`` warped back by ``motion`` (patch frame -> ``gray``'s frame)
    looks as in ``patch`` (a softtrack.model_buffer.Patch; ``ref_poly``: the AC in its pixels).
    ``exclude``: a uint8 mask of ``gray``'s pixels not to compare (nonzero: an instrument); the
    patch's own ``exclude`` is left out too."""
    ph, pw = patch.gray.shape
    lo = np.floor(ref_poly.min(axis=0)).astype(int)
    hi = np.ceil(ref_poly.max(axis=0)).astype(int)
    x0, y0 = max(0, lo[0]), max(0, lo[1])
    x1, y1 = min(pw, hi[0] + 1), min(ph, hi[1] + 1)
    if x1 - x0 < 4 or y1 - y0 < 4:
        return Agreement(0.0, 0, 0.0)
    gx = np.arange(x0, x1 + _STEP, _STEP, dtype=np.float64)
    gy = np.arange(y0, y1 + _STEP, _STEP, dtype=np.float64)
    grid = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    coarse = motion.apply(grid + patch.origin).reshape(len(gy), len(gx), 2).astype(np.float32)
    # the coarse map's nodes at (gx - x0) / step: resize's pixel-centre convention, undone by hand
    u = (np.arange(x1 - x0, dtype=np.float32) / _STEP)[None, :].repeat(y1 - y0, axis=0)
    v = (np.arange(y1 - y0, dtype=np.float32) / _STEP)[:, None].repeat(x1 - x0, axis=1)
    full = cv2.remap(coarse, u, v, cv2.INTER_LINEAR)
    back = cv2.remap(gray, full[..., 0], full[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=0)
    h, w = gray.shape
    in_view = ((full[..., 0] >= 0) & (full[..., 1] >= 0) & (full[..., 0] <= w - 1) & (full[..., 1] <= h - 1))
    ac = geometry.polygon_mask(ref_poly - np.array([x0, y0]), (y1 - y0, x1 - x0)) > 0
    area = int(ac.sum())
    if area == 0:
        return Agreement(0.0, 0, 0.0)
    seen = ac & in_view
    visible = float(seen.sum()) / area
    possible = count_tiles(seen, block)
    if exclude is not None:
        covered = cv2.remap(exclude, full[..., 0], full[..., 1], cv2.INTER_NEAREST,
                            borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        seen &= covered == 0
    if patch.exclude is not None:
        seen &= patch.exclude[y0:y1, x0:x1] == 0
    a = cv2.GaussianBlur(patch.gray[y0:y1, x0:x1], (0, 0), _SIGMA).astype(np.float32)
    b = cv2.GaussianBlur(back, (0, 0), _SIGMA).astype(np.float32)
    matched, tiles = matched_tiles(a, b, seen.astype(np.uint8), block, ncc_min)
    return Agreement(matched / tiles if tiles else 0.0, tiles, visible, possible, masked_ncc(a, b, seen))


class _TileGrid:
    """The ``block`` x ``block`` tiles over ``mask``'s bounding box (from its top-left set pixel,
    zero-padded past the image, where the mask is unset: a tile cut by the image's edge counts only
    its pixels inside) and which of them are at least _TILE_INSIDE inside the mask: the tiles the
    checks compare. One array of blocks, not a loop over the tiles: the loop took 2-4 ms of Python
    a check, holding the interpreter lock that the tracking thread waits for while the worker
    checks a re-find or a re-anchoring."""

    def __init__(self, mask: np.ndarray, block: int):
        self.block = block
        ys, xs = np.nonzero(mask)
        if len(xs) == 0:
            self.tile = np.zeros((0, 0), bool)
            return
        self.y0, self.x0 = int(ys.min()), int(xs.min())
        self.ny = (int(ys.max()) - self.y0) // block + 1
        self.nx = (int(xs.max()) - self.x0) // block + 1
        self.m = self.blocks(mask != 0, bool)
        self.n = self.m.sum(axis=2)
        self.tile = self.n >= _TILE_INSIDE * block * block

    def blocks(self, img: np.ndarray, dtype) -> np.ndarray:
        """(ny, nx, block * block): ``img``'s pixels tile by tile."""
        b, ny, nx = self.block, self.ny, self.nx
        out = np.zeros((ny * b, nx * b), dtype)
        part = img[self.y0:self.y0 + ny * b, self.x0:self.x0 + nx * b]
        out[:part.shape[0], :part.shape[1]] = part
        return out.reshape(ny, b, nx, b).swapaxes(1, 2).reshape(ny, nx, b * b)

    @property
    def count(self) -> int:
        return int(self.tile.sum())


def count_tiles(mask: np.ndarray, block: int) -> int:
    """How many tiles :func:`matched_tiles` would compare over ``mask``."""
    return _TileGrid(mask, block).count


def matched_tiles(a: np.ndarray, b: np.ndarray, mask: np.ndarray, block: int, ncc_min: float):
    """(tiles where ``a`` and ``b`` correlate at ``ncc_min`` or better, tiles compared) over the
    tiles of ``mask`` (:class:`_TileGrid`), each correlated as :func:`masked_ncc` does, all at
    once."""
    grid = _TileGrid(mask, block)
    if not grid.count:
        return 0, 0
    tile = grid.tile
    m, n = grid.m[tile], grid.n[tile]
    x, y = grid.blocks(a, np.float64)[tile], grid.blocks(b, np.float64)[tile]
    x = np.where(m, x - (x * m).sum(axis=1, keepdims=True) / n[:, None], 0.0)
    y = np.where(m, y - (y * m).sum(axis=1, keepdims=True) / n[:, None], 0.0)
    den = np.sqrt((x * x).sum(axis=1) * (y * y).sum(axis=1))
    with np.errstate(divide="ignore", invalid="ignore"):
        ncc = np.where(den > 1e-9, (x * y).sum(axis=1) / den, 0.0)
    ncc[n < _NCC_MIN_PIXELS] = 0.0
    return int((ncc >= ncc_min).sum()), grid.count


def matched_block_fraction(a: np.ndarray, b: np.ndarray, mask: np.ndarray, block: int,
                           ncc_min: float) -> float:
    """Fraction of the ``block`` x ``block`` tiles (mostly inside ``mask``) where ``a`` and ``b``
    correlate at ``ncc_min`` or better; 0 when no tile is inside."""
    matched, tiles = matched_tiles(a, b, mask, block, ncc_min)
    return matched / tiles if tiles else 0.0


def masked_ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    """Zero-mean normalized cross-correlation of ``a`` and ``b`` over ``mask`` (-1..1; 0 if flat)."""
    m = mask > 0
    if m.sum() < _NCC_MIN_PIXELS:
        return 0.0
    x, y = a[m].astype(np.float64), b[m].astype(np.float64)
    x -= x.mean()
    y -= y.mean()
    den = np.sqrt((x * x).sum() * (y * y).sum())
    return float((x * y).sum() / den) if den > 1e-9 else 0.0
