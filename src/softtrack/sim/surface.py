"""The deformable tissue surface: a height field with a lateral displacement, in a world frame (mm).

World frame: X, Y span the tissue's rest plane, Z points from the tissue towards the endoscope.  At
time t the surface is sampled on a regular grid over world (X, Y) with five channels:

* ``H``, ``Hx``, ``Hy``: the height Z = H(X, Y) and its derivatives (for the ray/surface Newton
  iteration and the normals);
* ``Wx``, ``Wy``: the inverse lateral displacement: the tissue seen at world (X, Y) is the material
  whose rest (texture) coordinates are (u, v) = (X, Y) - W(X, Y).

Defining both on the current position makes rendering a single ray/height-field intersection per
pixel; the ground truth goes the other way (material point -> current position) by a fixed-point
iteration on the few AC points, with the same bilinear grid sampling as the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Tuple

import cv2
import numpy as np

# Channels of a surface grid.
H, HX, HY, WX, WY = range(5)


@dataclass(frozen=True)
class GridFrame:
    """Placement of the surface grid: node (0, 0) at world (x0, y0) mm, spacing ``step_mm``."""

    x0: float = -140.0
    y0: float = -110.0
    step_mm: float = 0.5
    width: int = 561
    height: int = 441

    def coords(self) -> Tuple[np.ndarray, np.ndarray]:
        """World X and Y of every node, as two (height, width) float32 arrays."""
        xs = self.x0 + self.step_mm * np.arange(self.width, dtype=np.float32)
        ys = self.y0 + self.step_mm * np.arange(self.height, dtype=np.float32)
        return np.meshgrid(xs, ys)


@dataclass
class Bump:
    """A Gaussian bump of the height (``amp_mm`` > 0 lifts towards the camera, < 0 indents), with an
    optional lateral drag ``drag_mm`` and twist/stretch of the tissue around its centre."""

    x: float
    y: float
    sigma_mm: float
    amp_mm: float = 0.0
    drag_mm: Tuple[float, float] = (0.0, 0.0)
    twist_rad: float = 0.0
    stretch: float = 0.0


@dataclass
class SurfaceState:
    """Everything that shapes the surface at one instant."""

    breathing_mm: float = 0.0  # vertical excursion of the breathing mode
    breathing_slide_mm: Tuple[float, float] = (0.0, 0.0)  # lateral slide with breathing
    heartbeat_mm: Tuple[float, float] = (0.0, 0.0)  # amplitudes of two phase-shifted modes
    bumps: List[Bump] = field(default_factory=list)


class Surface:
    """The tissue of one scene: a static shape plus time-varying modes, sampled on a grid."""

    def __init__(self, seed: int, grid: GridFrame = GridFrame()):
        self.grid = grid
        self.X, self.Y = grid.coords()
        rng = np.random.default_rng([seed, 4411])
        # Static shape: a few broad folds and organ curvature (slopes stay below ~0.35).
        base = np.zeros_like(self.X)
        for _ in range(7):
            cx, cy = rng.uniform(-110, 110), rng.uniform(-90, 90)
            s = rng.uniform(18, 45)
            base += rng.uniform(-6, 6) * np.exp(-((self.X - cx) ** 2 + (self.Y - cy) ** 2) / (2 * s * s))
        base += 2.0 * np.sin(self.X / 23.0 + rng.uniform(0, 6)) * np.sin(self.Y / 31.0 + rng.uniform(0, 6))
        self.base = base.astype(np.float32)
        # Breathing lifts the whole field, more at one side (the diaphragm's).
        tilt = rng.uniform(0, 2 * np.pi)
        self.breath_mode = (1.0 + 0.4 * np.tanh((np.cos(tilt) * self.X + np.sin(tilt) * self.Y) / 60.0)
                            ).astype(np.float32)
        # Heartbeat: two broad phase-shifted modes give a travelling pulse.
        hx, hy = rng.uniform(-60, 60), rng.uniform(-50, 50)
        r2 = (self.X - hx) ** 2 + (self.Y - hy) ** 2
        self.heart_modes = (np.exp(-r2 / (2 * 40.0 ** 2)).astype(np.float32),
                            (np.cos(np.sqrt(r2) / 12.0) * np.exp(-r2 / (2 * 50.0 ** 2))).astype(np.float32))

    def height_at(self, state: SurfaceState, x: float, y: float) -> float:
        """Height H(x, y) (mm) under ``state``, without building the grid (for placing the tool)."""
        g = self.grid
        if not hasattr(self, "_modes"):
            self._modes = np.ascontiguousarray(np.stack(
                [self.base, self.breath_mode, self.heart_modes[0], self.heart_modes[1]], -1))
        m = sample_grid(self._modes, g, np.array([x]), np.array([y]))[0]
        h = (m[0] + state.breathing_mm * m[1] + state.heartbeat_mm[0] * m[2]
             + state.heartbeat_mm[1] * m[3])
        for b in state.bumps:
            h += b.amp_mm * np.exp(-((x - b.x) ** 2 + (y - b.y) ** 2) / (2 * b.sigma_mm ** 2))
        return float(h)

    def grid_at(self, state: SurfaceState) -> np.ndarray:
        """The (height, width, 5) float32 grid [H, Hx, Hy, Wx, Wy] for ``state``."""
        g = self.grid
        height = (self.base + state.breathing_mm * self.breath_mode
                  + state.heartbeat_mm[0] * self.heart_modes[0]
                  + state.heartbeat_mm[1] * self.heart_modes[1])
        wx = np.full_like(height, state.breathing_slide_mm[0])
        wy = np.full_like(height, state.breathing_slide_mm[1])
        for bump in state.bumps:
            _add_bump(bump, g, self.X, self.Y, height, wx, wy)
        out = np.empty((g.height, g.width, 5), np.float32)
        out[..., H] = height
        # Central differences: the derivative of the grid the renderer actually samples.
        out[..., HX] = cv2.Sobel(height, cv2.CV_32F, 1, 0, ksize=1, scale=0.5 / g.step_mm,
                                 borderType=cv2.BORDER_REPLICATE)
        out[..., HY] = cv2.Sobel(height, cv2.CV_32F, 0, 1, ksize=1, scale=0.5 / g.step_mm,
                                 borderType=cv2.BORDER_REPLICATE)
        out[..., WX] = wx
        out[..., WY] = wy
        return out


def _add_bump(bump: Bump, g: GridFrame, X, Y, height, wx, wy) -> None:
    """Add one bump in place, only within 4 sigma of its centre (it is ~0 further out)."""
    reach = 4.0 * bump.sigma_mm
    i0 = max(0, int((bump.x - reach - g.x0) / g.step_mm))
    i1 = min(g.width, int((bump.x + reach - g.x0) / g.step_mm) + 2)
    j0 = max(0, int((bump.y - reach - g.y0) / g.step_mm))
    j1 = min(g.height, int((bump.y + reach - g.y0) / g.step_mm) + 2)
    if i0 >= i1 or j0 >= j1:
        return
    dx = X[j0:j1, i0:i1] - bump.x
    dy = Y[j0:j1, i0:i1] - bump.y
    gauss = np.exp(-(dx * dx + dy * dy) / (2 * bump.sigma_mm ** 2))
    height[j0:j1, i0:i1] += bump.amp_mm * gauss
    # W is the inverse displacement: material seen at X came from X - W, so a drag d shows the
    # material from behind the drag, a positive twist rotates the tissue counter-clockwise and a
    # positive stretch spreads it out from the centre.
    c, s = np.cos(bump.twist_rad), np.sin(bump.twist_rad)
    rot_x = dx - (c * dx + s * dy)
    rot_y = dy - (-s * dx + c * dy)
    wx[j0:j1, i0:i1] += gauss * (bump.drag_mm[0] + rot_x + bump.stretch * dx)
    wy[j0:j1, i0:i1] += gauss * (bump.drag_mm[1] + rot_y + bump.stretch * dy)


def sample_grid(grid: np.ndarray, g: GridFrame, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``grid`` at world points (x, y) mm -> (..., 5), as the renderer samples."""
    mx = ((np.asarray(x, np.float32) - g.x0) / g.step_mm).astype(np.float32)
    my = ((np.asarray(y, np.float32) - g.y0) / g.step_mm).astype(np.float32)
    shape = mx.shape
    out = cv2.remap(grid, mx.reshape(1, -1), my.reshape(1, -1), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(shape + (grid.shape[2],))


def material_to_world(grid: np.ndarray, g: GridFrame, uv: np.ndarray, iterations: int = 40) -> np.ndarray:
    """Current world position (N, 3) mm of material points with rest coordinates ``uv`` (N, 2) mm.

    Solves (X, Y) = uv + W(X, Y) by fixed-point iteration (a contraction while |grad W| < 1, which
    the scenarios respect), then Z = H(X, Y).
    """
    uv = np.asarray(uv, np.float32)
    xy = uv.copy()
    for _ in range(iterations):
        s = sample_grid(grid, g, xy[:, 0], xy[:, 1])
        xy = uv + s[:, [WX, WY]]
    s = sample_grid(grid, g, xy[:, 0], xy[:, 1])
    return np.column_stack([xy, s[:, H]]).astype(np.float64)
