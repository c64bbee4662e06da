"""Procedural tissue albedo: mottled reds, fat, vessels and capillaries.

The texture is the tissue's colour at rest, indexed by surface coordinates (u, v) in millimetres.  It
is generated from the scene's seed only (no data files), so a scene is reproducible anywhere.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class TextureFrame:
    """Where the texture lies on the surface: texel (0, 0) centre is at (u0, v0) mm."""

    u0: float
    v0: float
    texel_mm: float
    width: int
    height: int

    def to_texel(self, u, v):
        """Surface coordinates (mm) -> texel coordinates (float, OpenCV pixel-centre convention)."""
        return (u - self.u0) / self.texel_mm, (v - self.v0) / self.texel_mm


def _smooth_noise(rng: np.random.Generator, shape, cell_px: float) -> np.ndarray:
    """Value noise in [0, 1]: random values on a grid of ``cell_px`` texels, bicubic upsampled."""
    h, w = shape
    gh, gw = max(2, int(h / cell_px) + 2), max(2, int(w / cell_px) + 2)
    coarse = rng.random((gh, gw), dtype=np.float32)
    fine = cv2.resize(coarse, (int(gw * cell_px), int(gh * cell_px)), interpolation=cv2.INTER_CUBIC)
    return np.clip(fine[:h, :w], 0.0, 1.0)


def _vessel_tree(rng, image, start, heading, width_px, length_px, depth, step_px, bgr):
    """Draw one vessel as a random walk with a slowly turning heading, branching as it thins."""
    x, y = start
    points = [(x, y)]
    turn = 0.0
    walked = 0.0
    while walked < length_px:
        turn = 0.7 * turn + rng.normal(0.0, 0.025)
        heading += turn
        x += step_px * np.cos(heading)
        y += step_px * np.sin(heading)
        points.append((x, y))
        walked += step_px
        if depth < 3 and rng.random() < 0.03:
            side = 1 if rng.random() < 0.5 else -1
            _vessel_tree(rng, image, (x, y), heading + side * rng.uniform(0.4, 1.1),
                         width_px * rng.uniform(0.45, 0.75), length_px * rng.uniform(0.3, 0.6),
                         depth + 1, step_px, bgr)
    pts = np.round(np.array(points) * 16).astype(np.int32).reshape(-1, 1, 2)
    shade = rng.uniform(0.8, 1.15)
    colour = tuple(float(min(255, c * shade)) for c in bgr)
    cv2.polylines(image, [pts], False, colour, thickness=max(1, int(round(width_px))),
                  lineType=cv2.LINE_AA, shift=4)


def tissue_texture(seed: int, width_mm: float = 280.0, height_mm: float = 220.0,
                   texel_mm: float = 0.07):
    """Generate a tissue-like BGR uint8 texture and its placement on the surface.

    Parameters
    ----------
    seed : int
        Random seed; the same seed gives the same texture, byte for byte.
    width_mm, height_mm : float
        Extent of the textured surface, centred on (0, 0).
    texel_mm : float
        Size of one texel on the surface.

    Returns
    -------
    texture : (H, W, 3) uint8 array, BGR
    frame : TextureFrame
    """
    rng = np.random.default_rng([seed, 7301])
    w, h = int(round(width_mm / texel_mm)), int(round(height_mm / texel_mm))
    px = 1.0 / texel_mm  # texels per millimetre
    # Organ-scale colour (mottled reds and fat islands) varies slowly: make it at 1/4 resolution.
    lw, lh = w // 4 + 1, h // 4 + 1
    low = (lh, lw)
    large = _smooth_noise(rng, low, 25 * px / 4)
    medium = _smooth_noise(rng, low, 4 * px / 4)
    mottle = 0.6 * large + 0.4 * medium
    dark = np.array([40, 36, 125], np.float32)
    light = np.array([100, 112, 212], np.float32)
    colour = dark + (light - dark) * mottle[..., None]
    fat_field = 0.75 * _smooth_noise(rng, low, 20 * px / 4) + 0.25 * medium
    fat = (np.clip((fat_field - 0.66) / 0.07, 0.0, 1.0) * 0.85)[..., None]
    fat_colour = np.array([110, 180, 225], np.float32)
    colour = colour * (1 - fat) + fat_colour * fat
    colour = cv2.resize(colour, (w, h), interpolation=cv2.INTER_LINEAR)
    # Sub-millimetre mottling and grain give the tracker's features something to hold on to.
    detail = (0.82 + 0.22 * _smooth_noise(rng, (h, w), 1.0 * px)
              + 0.12 * _smooth_noise(rng, (h, w), 0.3 * px))
    texture = np.clip(colour * detail[..., None] - 10.0, 0, 255).astype(np.uint8)
    # Vessels (dark red arteries, bluish veins), then fine capillaries, drawn on top.
    for n, bgr, wmin, wmax, lmin, lmax, depth in [
            (12, (45, 32, 118), 0.25, 0.7, 20, 70, 0),
            (4, (80, 50, 100), 0.4, 1.0, 25, 80, 0),
            (420, (55, 45, 150), 0.06, 0.14, 2, 8, 3)]:
        for _ in range(n):
            start = (rng.uniform(0, w), rng.uniform(0, h))
            _vessel_tree(rng, texture, start, rng.uniform(0, 2 * np.pi),
                         rng.uniform(wmin, wmax) * px, rng.uniform(lmin, lmax) * px, depth,
                         max(2.0, 0.5 * px), bgr)
    frame = TextureFrame(u0=-width_mm / 2 + texel_mm / 2, v0=-height_mm / 2 + texel_mm / 2,
                         texel_mm=texel_mm, width=w, height=h)
    return texture, frame


def paint_polygon(texture: np.ndarray, frame: TextureFrame, polygon_uv: np.ndarray,
                  bgr=(0, 255, 0)) -> np.ndarray:
    """Return a copy of ``texture`` with the polygon (surface coordinates, mm) filled in one colour."""
    out = texture.copy()
    tx, ty = frame.to_texel(polygon_uv[:, 0], polygon_uv[:, 1])
    pts = np.round(np.stack([tx, ty], 1) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(out, [pts], bgr, lineType=cv2.LINE_8, shift=4)
    return out
