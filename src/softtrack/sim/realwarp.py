"""Real-texture non-rigid scenes: a real endoscope frame under a known, smooth, time-varying warp,
with a real instrument (cut out of ``davinci_stereo/tools`` with its mask) moving over the AC.

Why: the 3D simulator's procedural texture is not tissue, and a homography fits most of its
motion; on real footage softtrack does much worse (issue #17).  These scenes keep real texture and
a real instrument while the motion stays exactly known.

The map from frame 0 to frame t (pixels of the written frames) is ``F_t = A_t o D_t``:

* ``D_t(x) = z`` is the tissue's non-rigid motion, defined by its *backward* displacement field
  ``e_t``: the tissue seen at ``z`` in frame t is the tissue that was at ``x = z - e_t(z)`` in
  frame 0.  ``e_t`` is a sum of smooth components (breathing swell, a pulsing bump inside the AC, a
  travelling wave, a grasp-and-drag at the instrument's tip, see :class:`Deformation`), all zero
  at t = 0, with ``|grad e_t| < 1`` (checked), so ``D_t`` is a diffeomorphism: nothing folds.
* ``A_t`` is the camera's global motion: pan, roll and zoom about the frame centre.

Rendering uses the backward map exactly (every output pixel's source position is evaluated, then
``cv2.remap``); the ground truth applies the forward map to the drawn polygon resampled to <= 2 px
spacing, by solving ``z - e_t(z) = x`` with a fixed-point iteration (a contraction because
``|grad e_t| < 1``) to 1e-6 px.  Frame 0 is the source seen with a 1.12x zoom, so that pans and
rolls see real tissue around it (beyond the source, the frame is mirrored at its border).

The story (keyed on the scene's progress tau, so ``--frames`` makes it faster or slower):
the instrument is inserted along its own axis until its tip covers part of the AC, holds there
(its depth oscillating) while it grasps the tissue under the tip and drags it back, releases it
(recoil) and withdraws; the camera pans, rolls and zooms; one 0.5 s blackout (13 black frames at
25 fps) while the tissue and camera keep moving; the camera zooms in and pans until the AC leaves
the view, then comes back; breathing and the wave run throughout.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from .scenarios import keyed, recoil

FPS = 25
#: 13 frames at 25 fps: the issue's 0.5 s blackout
BLACKOUT_FRAMES = 13
#: the drawn polygon is resampled to at most this spacing (frame-0 pixels) before it is mapped
RESAMPLE_SPACING_PX = 2.0
#: frame 0 is the source seen with this zoom (margin of real tissue for pans and rolls)
FRAME0_ZOOM = 1.12
#: the fixed-point inversion of the tissue motion stops below this change (pixels)
INVERSION_TOLERANCE_PX = 1e-6
#: a deformation whose gradient norm reaches this anywhere would be too close to folding
MAX_DEFORMATION_GRADIENT = 0.9
#: the backward map is evaluated every MAP_STEP pixels and interpolated bilinearly in between
MAP_STEP = 2
#: sensor noise added to every frame (grey levels): the source's own noise is frozen to it
NOISE_SIGMA = 1.5
#: an instrument covers a pixel when its alpha is at least this
COVERED_ALPHA = 0.5
#: the coverage the instrument's tip aims at, at mid-depth of its hold
TARGET_COVERAGE = 0.40


class RealWarpError(ValueError):
    """Bad input for a real-texture scene (a missing file or folder, a mask of the wrong size)."""


# ---------------------------------------------------------------------------------------------
# Scene definitions

@dataclass(frozen=True)
class Source:
    """A real frame: an image file, or frame ``frame`` of a video, relative to the data folder;
    optionally cropped (x0, y0, x1, y1) and scaled."""

    path: str
    frame: int = 0
    crop: Optional[Tuple[int, int, int, int]] = None
    upscale: float = 1.0


@dataclass(frozen=True)
class RealScene:
    name: str
    split: str  # "tuning" or "held-out"
    description: str
    source: Source
    tools_frame: str  # NNNN of davinci_stereo/tools/left/NNNN.jpg and tool_mask/NNNN.png
    tool_flip: Tuple[bool, bool] = (False, False)  # mirror the instrument frame (x, y)
    base_seed: int = 0
    default_frames: int = 300
    ac_radius: float = 0.11  # of the frame's smaller side
    deformation: float = 1.0  # scale of every non-rigid component (0: a pure homography scene)
    blackout: bool = True
    leave_view: bool = True


#: The benchmark's scenes.  Tuning scenes use instrument frames 0005-0020 (the instrument mask's
#: tuning frames too), held-out scenes 0021-0036 and other source frames.
REAL_SCENES: Dict[str, RealScene] = {s.name: s for s in [
    RealScene("real1", "tuning", "SurgT porcine abdomen, vessels; white irrigator from the lower right",
              Source("surgt_stereo/left/0000.png"), "0010", (False, False), base_seed=101),
    RealScene("real2", "tuning", "da Vinci clip frame 0000, peritoneum and fat; irrigator from the"
              " lower left", Source("davinci_stereo/clip/left/0000.jpg"), "0015", (True, False),
              base_seed=202),
    RealScene("real3", "held-out", "da Vinci clip frame 0150, bowel and fat; irrigator from the"
              " lower right", Source("davinci_stereo/clip/left/0150.jpg"), "0030", (False, False),
              base_seed=303),
    RealScene("real4", "held-out", "Cholec80 clip frame 40 (crop inside the scope's circle, 1.5x),"
              " liver and gallbladder; irrigator from the upper right",
              Source("cholec_clip/video3.mp4", frame=40, crop=(240, 70, 688, 414), upscale=1.5),
              "0025", (False, True), base_seed=404),
]}
TUNING_SCENES = tuple(n for n, s in REAL_SCENES.items() if s.split == "tuning")
HELD_OUT_SCENES = tuple(n for n, s in REAL_SCENES.items() if s.split == "held-out")


def data_dir() -> Path:
    from softtrack.synthetic import data_dir as shared
    return shared()


def load_source(source: Source, root: Optional[Path] = None) -> np.ndarray:
    """The source frame (BGR uint8), cropped and scaled as the definition says."""
    path = Path(source.path)
    if not path.is_absolute():
        path = (root or data_dir()) / path
    if not path.is_file():
        raise RealWarpError(f"source frame not found: {path}")
    if path.suffix.lower() in (".mp4", ".avi", ".mov", ".mkv"):
        cap = cv2.VideoCapture(str(path))
        image = None
        for _ in range(source.frame + 1):
            ok, image = cap.read()
            if not ok:
                image = None
                break
        cap.release()
        if image is None:
            raise RealWarpError(f"{path} has no frame {source.frame}")
    else:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise RealWarpError(f"cannot read source frame {path}")
    if source.crop is not None:
        x0, y0, x1, y1 = source.crop
        image = image[y0:y1, x0:x1]
    if source.upscale != 1.0:
        image = cv2.resize(image, None, fx=source.upscale, fy=source.upscale,
                           interpolation=cv2.INTER_CUBIC)
    h, w = image.shape[:2]
    # even sizes: the tracker halves the frame
    return np.ascontiguousarray(image[:h - h % 4, :w - w % 4])


# ---------------------------------------------------------------------------------------------
# Polygons

def resample_polygon(polygon: np.ndarray, spacing: float = RESAMPLE_SPACING_PX) -> np.ndarray:
    """The closed polygon with points added on every edge so that no two consecutive points are
    more than ``spacing`` apart; the original vertices are kept (they come first on their edge)."""
    polygon = np.asarray(polygon, np.float64).reshape(-1, 2)
    points = []
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0)):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing)))
        steps = np.arange(n)[:, None] / n
        points.append(a + (b - a) * steps)
    return np.vstack(points)


def polygon_area(polygon: np.ndarray) -> float:
    """Unsigned area (shoelace)."""
    x, y = np.asarray(polygon, np.float64).reshape(-1, 2).T
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def drawn_polygon(center, radius: float, rng: np.random.Generator, vertices: int = 9) -> np.ndarray:
    """A smooth irregular polygon like a surgeon's clicks: ``vertices`` points at jittered angles
    and radii around ``center``."""
    angles = np.sort((np.arange(vertices) + rng.uniform(-0.25, 0.25, vertices)) * 2 * np.pi / vertices)
    radii = radius * (1.0 + rng.uniform(-0.18, 0.18, vertices))
    return np.asarray(center, np.float64) + np.stack([radii * np.cos(angles),
                                                      radii * np.sin(angles)], axis=1)


def rasterize(polygon: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """Boolean mask (height, width) of the pixels whose centre the polygon covers."""
    mask = np.zeros((size[1], size[0]), np.uint8)
    pts = np.round(np.asarray(polygon, np.float64) * 16).astype(np.int64)
    pts = np.clip(pts, -(1 << 24), 1 << 24).astype(np.int32)
    cv2.fillPoly(mask, [pts.reshape(-1, 1, 2)], 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


# ---------------------------------------------------------------------------------------------
# Instruments

def instrument_cutout(frame: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Alpha (float32, 0..1) of the instrument pixels of a ``davinci_stereo/tools`` frame.

    The masks (1 = tissue, 0 = instrument) are drawn loosely: a band of tissue 10-25 px wide
    surrounds each instrument (its saturation, median 75, is the tissue's, against 38-48 on the
    instruments).  Kept: pixels of the 0-region that look like an instrument (saturation < 50:
    metal and white plastic; value > 215: specular; value < 45: black parts), plus the region's
    deep core (>= 25 px inside, where the band cannot be), closed (9 px) and opened (5 px), then
    eroded by 1 px and feathered (3x3 blur) so the cut-out has no tissue fringe or hard edge.
    """
    instrument = (mask == 0).astype(np.uint8)
    hsv = cv2.cvtColor(cv2.GaussianBlur(frame, (5, 5), 0), cv2.COLOR_BGR2HSV)
    looks_like = (hsv[..., 1] < 50) | (hsv[..., 2] > 215) | (hsv[..., 2] < 45)
    depth = cv2.distanceTransform(instrument, cv2.DIST_L2, 5)
    keep = ((looks_like & (instrument > 0)) | (depth >= 25)).astype(np.uint8)
    keep = cv2.morphologyEx(keep, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9)))
    keep = cv2.morphologyEx(keep, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    keep &= instrument
    keep = cv2.erode(keep, np.ones((3, 3), np.uint8))
    return cv2.blur(keep.astype(np.float32), (3, 3))


@dataclass
class Instrument:
    """One instrument cut out of a tools frame, in that frame's pixels: colour, alpha, the
    shaft's axis (unit vector pointing out of the image, towards where the shaft enters) and its
    tip (the point farthest inside along that axis)."""

    color: np.ndarray  # (h, w, 3) float32
    alpha: np.ndarray  # (h, w) float32
    axis_out: np.ndarray
    tip: np.ndarray
    source: str


def load_instrument(tools_dir: Path, frame_name: str,
                    flip: Tuple[bool, bool] = (False, False)) -> Instrument:
    """The irrigator of tools frame ``frame_name`` (left view): the largest cut-out piece
    touching the border in the frame's right half; mirrored as ``flip`` says."""
    tools_dir = Path(tools_dir)
    if not (tools_dir / "left").is_dir() or not (tools_dir / "tool_mask").is_dir():
        raise RealWarpError(f"instrument folder not found: {tools_dir} (needs left/ and tool_mask/)")
    image_path = tools_dir / "left" / f"{frame_name}.jpg"
    mask_path = tools_dir / "tool_mask" / f"{frame_name}.png"
    frame = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    if frame is None:
        raise RealWarpError(f"cannot read instrument frame {image_path}")
    mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
    if mask is None:
        raise RealWarpError(f"cannot read instrument mask {mask_path}")
    if mask.shape != frame.shape[:2]:
        raise RealWarpError(f"instrument mask {mask_path} is {mask.shape[1]}x{mask.shape[0]},"
                            f" its frame {image_path.name} {frame.shape[1]}x{frame.shape[0]}")
    if mask.max() > 1:  # 0/255 masks as well as 0/1
        mask = (mask > 127).astype(np.uint8)
    alpha = instrument_cutout(frame, mask)
    count, labels, stats, centroids = cv2.connectedComponentsWithStats(
        (alpha > COVERED_ALPHA).astype(np.uint8))
    h, w = alpha.shape
    best, best_area = 0, 0
    for k in range(1, count):
        x, y, bw, bh, area = stats[k]
        touches = x == 0 or y == 0 or x + bw >= w or y + bh >= h
        # the irrigator, on the right in every tools frame; the needle driver on the left comes
        # with the monitor's black caption box, which is not an instrument
        if touches and centroids[k][0] > w / 2 and area > best_area:
            best, best_area = k, area
    if best == 0:
        raise RealWarpError(f"no instrument touching the border in the right half of {mask_path}")
    component = labels == best
    # the component's own alpha, its feathered rim included
    alpha = alpha * (cv2.dilate(component.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0)
    if flip[0]:
        frame, alpha, component = frame[:, ::-1], alpha[:, ::-1], component[:, ::-1]
    if flip[1]:
        frame, alpha, component = frame[::-1], alpha[::-1], component[::-1]
    frame, alpha = np.ascontiguousarray(frame), np.ascontiguousarray(alpha)
    ys, xs = np.nonzero(component)
    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    centre = pts.mean(axis=0)
    _, vectors = np.linalg.eigh(np.cov((pts - centre).T))
    axis = vectors[:, -1]
    border = (xs <= 1) | (ys <= 1) | (xs >= w - 2) | (ys >= h - 2)
    if np.dot(pts[border].mean(axis=0) - centre, axis) < 0:
        axis = -axis
    tip = pts[np.argmin((pts - centre) @ axis)]
    return Instrument(frame.astype(np.float32), alpha.astype(np.float32), axis, tip,
                      f"{image_path.name} (flip x {flip[0]}, y {flip[1]})")


# ---------------------------------------------------------------------------------------------
# Motion

@dataclass
class Radial:
    """A local swell (alpha > 0: the tissue there looks magnified), Gaussian of width sigma."""
    center: Tuple[float, float]
    sigma: float
    amplitude: float  # peak relative magnification
    freq_hz: float
    phase: float

    def field(self, z: np.ndarray, t: float) -> np.ndarray:
        alpha = self.amplitude * math.sin(2 * math.pi * self.freq_hz * t + self.phase) \
            - self.amplitude * math.sin(self.phase)
        d = z - np.asarray(self.center, z.dtype)
        g = np.exp(-(d[..., 0] ** 2 + d[..., 1] ** 2) / (2 * self.sigma ** 2))
        return (alpha * g)[..., None] * d


@dataclass
class Pulse:
    """A local bulge: the tissue around ``center`` pushed along ``direction`` and back
    (Gaussian of width sigma), oscillating at ``freq_hz``."""
    center: Tuple[float, float]
    sigma: float
    direction: Tuple[float, float]
    amplitude: float  # pixels
    freq_hz: float
    phase: float

    def field(self, z: np.ndarray, t: float) -> np.ndarray:
        # faded in over the first second: zero at t = 0 without a constant offset afterwards
        a = min(1.0, t) * self.amplitude * math.sin(2 * math.pi * self.freq_hz * t + self.phase)
        d = z - np.asarray(self.center, z.dtype)
        g = np.exp(-(d[..., 0] ** 2 + d[..., 1] ** 2) / (2 * self.sigma ** 2))
        return (a * g)[..., None] * np.asarray(self.direction, z.dtype)


@dataclass
class Wave:
    """A travelling wave: displacement ``amplitude * sin(k . z - w t)`` along ``direction``."""
    amplitude: float
    wavelength: float
    heading: float  # wave vector angle
    direction: float  # displacement angle
    freq_hz: float

    def field(self, z: np.ndarray, t: float) -> np.ndarray:
        k = 2 * math.pi / self.wavelength * np.array([math.cos(self.heading), math.sin(self.heading)])
        ramp = min(1.0, t / 1.0)  # zero at t = 0, full after a second
        s = ramp * self.amplitude * (np.sin(z @ k.astype(z.dtype) - 2 * math.pi * self.freq_hz * t)
                                     - math.sin(0.0))
        return s[..., None] * np.array([math.cos(self.direction), math.sin(self.direction)], z.dtype)


@dataclass
class Drag:
    """Grasp-and-drag: the tissue at ``point`` (frame 0) is carried by ``offset(tau)``."""
    point: Tuple[float, float]
    sigma: float
    keys: Sequence[Tuple[float, Tuple[float, float]]]
    release_tau: float
    duration_s: float

    def offset(self, tau: float, t: float) -> np.ndarray:
        held = np.asarray(keyed(tau, self.keys), np.float64)
        if tau <= self.release_tau:
            return held
        peak = np.asarray(keyed(self.release_tau, self.keys), np.float64)
        return peak * recoil(t, self.release_tau * self.duration_s, 1.0)

    def field(self, z: np.ndarray, tau: float, t: float) -> np.ndarray:
        d = self.offset(tau, t)
        # backward field: e(point + d) = d exactly, so that point lands on point + d
        r = z - (np.asarray(self.point) + d).astype(z.dtype)
        g = np.exp(-(r[..., 0] ** 2 + r[..., 1] ** 2) / (2 * self.sigma ** 2))
        return g[..., None] * d.astype(z.dtype)


@dataclass
class Deformation:
    """The tissue's backward displacement field e_t (see the module docstring)."""
    radials: List[Radial] = field(default_factory=list)
    pulses: List[Pulse] = field(default_factory=list)
    waves: List[Wave] = field(default_factory=list)
    drags: List[Drag] = field(default_factory=list)

    def field(self, z: np.ndarray, tau: float, t: float) -> np.ndarray:
        e = np.zeros_like(z)
        for r in self.radials:
            e += r.field(z, t)
        for p in self.pulses:
            e += p.field(z, t)
        for w in self.waves:
            e += w.field(z, t)
        for d in self.drags:
            e += d.field(z, tau, t)
        return e


@dataclass
class Camera:
    """The global motion A_t: zoom ``s``, roll ``theta`` about the frame centre, then pan ``p``."""
    center: Tuple[float, float]
    keys_pan: Sequence
    keys_roll: Sequence
    keys_zoom: Sequence

    def matrix(self, tau: float) -> np.ndarray:
        """3x3 similarity from frame-0 (tissue) pixels to frame-t pixels."""
        s = keyed(tau, self.keys_zoom)
        theta = math.radians(keyed(tau, self.keys_roll))
        p = keyed(tau, self.keys_pan)
        c = np.asarray(self.center, np.float64)
        R = s * np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
        m = np.eye(3)
        m[:2, :2] = R
        m[:2, 2] = c - R @ c + np.asarray(p)
        return m


# ---------------------------------------------------------------------------------------------
# The scene

@dataclass
class FrameTruth:
    index: int
    polygon: np.ndarray  # the true AC (resampled drawn polygon mapped), frame-t pixels
    visibility: str
    visible_fraction: float
    instrument_fraction: float
    in_image_fraction: float
    blackout: bool


class RealWarpScene:
    """A real-texture non-rigid scene: :meth:`forward` (the truth) and :meth:`render`."""

    def __init__(self, definition: RealScene, seed: int = 0, frames: Optional[int] = None,
                 tools_dir: Optional[Path] = None, source_image: Optional[np.ndarray] = None,
                 instrument: Optional[Instrument] = None, with_instrument: bool = True):
        self.definition = definition
        self.seed = int(seed)
        self.frames = int(frames or definition.default_frames)
        self.duration_s = self.frames / FPS
        rng = np.random.default_rng(definition.base_seed * 1000 + self.seed)
        self.source = load_source(definition.source) if source_image is None else source_image
        sh, sw = self.source.shape[:2]
        self.width, self.height = sw, sh
        self.size = (sw, sh)
        centre = np.array([(sw - 1) / 2.0, (sh - 1) / 2.0])
        self.centre = centre
        # frame-0 pixel u <- source pixel centre + (u - centre) / FRAME0_ZOOM
        self.source_from_frame0 = np.array([[1 / FRAME0_ZOOM, 0, centre[0] * (1 - 1 / FRAME0_ZOOM)],
                                            [0, 1 / FRAME0_ZOOM, centre[1] * (1 - 1 / FRAME0_ZOOM)],
                                            [0, 0, 1]])
        radius = definition.ac_radius * min(sw, sh)
        self.radius = radius
        self.instrument = None
        self.tool_matrix = None
        if with_instrument:
            if instrument is None:
                tools = (Path(tools_dir) if tools_dir is not None
                         else data_dir() / "davinci_stereo" / "tools")
                instrument = load_instrument(tools, definition.tools_frame, definition.tool_flip)
            self.instrument = instrument
            self._place_instrument(instrument)
        self._schedule(rng)
        shape = drawn_polygon((0.0, 0.0), radius, rng)
        self.ac_center = self._place_ac(shape, rng)
        # rounded as polygon.json has it: the truth is the drawn polygon the tracker is given
        self.drawn = np.round(shape + self.ac_center, 3)
        self.resampled = resample_polygon(self.drawn)
        self._build_motion(rng)

    # -- the story ---------------------------------------------------------------------------
    def _schedule(self, rng) -> None:
        j = lambda: float(rng.uniform(-0.01, 0.01))  # noqa: E731 - per-seed timing jitter
        self.tau_insert = (0.06 + j(), 0.14 + j())
        self.tau_hold = (self.tau_insert[1], 0.36 + j())
        self.tau_withdraw = (self.tau_hold[1], 0.44 + j())
        start = int(round((0.60 + j()) * self.frames))
        self.blackout_frames = (range(start, start + BLACKOUT_FRAMES) if self.definition.blackout
                                else range(0))
        self.tau_leave = (0.74 + j(), 0.79, 0.85, 0.90)

    def _insertion(self, tau: float) -> float:
        """How far the instrument is withdrawn along its axis (frame pixels; 0 = fully in)."""
        out = 2.2 * max(self.width, self.height)
        hold_depth = 0.35 * self.radius
        a, b = self.tau_insert
        h0, h1 = self.tau_hold
        w0, w1 = self.tau_withdraw
        if tau <= a or tau >= w1:
            return out
        if tau < b:
            return keyed(tau, [(a, out), (b, 0.0)])
        if tau < h1:  # oscillates in depth: the coverage varies while it holds
            phase = (tau - h0) * self.duration_s * 2 * math.pi * 0.5
            return hold_depth * 0.5 * (1 - math.cos(phase))
        last = hold_depth * 0.5 * (1 - math.cos((h1 - h0) * self.duration_s * math.pi))
        return keyed(tau, [(w0, last),
                           (w1, out)])

    def _place_instrument(self, instrument: Instrument) -> None:
        h, w = instrument.alpha.shape
        k = max(self.width / w, self.height / h)
        # anchored at the corner the instrument enters from, so its cut end stays outside
        tx = self.width - k * w if instrument.axis_out[0] > 0 else 0.0
        ty = self.height - k * h if instrument.axis_out[1] > 0 else 0.0
        self.tool_matrix = np.array([[k, 0, tx], [0, k, ty]], np.float64)
        self.tool_axis_out = instrument.axis_out.copy()
        self.tool_tip = np.array([k * instrument.tip[0] + tx, k * instrument.tip[1] + ty])

    def tool_layer(self, tau: float,
                   alpha_only: bool = False) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """(colour, alpha) of the instrument in frame pixels at ``tau``, None when out
        (colour None with ``alpha_only``)."""
        if self.instrument is None:
            return None
        back = self._insertion(tau)
        if back >= 2.0 * max(self.width, self.height):
            return None
        m = self.tool_matrix.copy()
        m[:, 2] += back * self.tool_axis_out
        alpha = cv2.warpAffine(self.instrument.alpha, m, self.size, flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if not alpha.any():
            return None
        if alpha_only:
            return None, alpha
        color = cv2.warpAffine(self.instrument.color, m, self.size, flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REPLICATE)
        return color, alpha

    def _coverage(self, polygon: np.ndarray, alpha: Optional[np.ndarray]) -> float:
        if alpha is None:
            return 0.0
        inside = rasterize(polygon, self.size)
        covered = np.count_nonzero(inside & (alpha >= COVERED_ALPHA))
        return float(covered / max(1.0, polygon_area(polygon)))

    def _place_ac(self, shape: np.ndarray, rng) -> np.ndarray:
        """The AC's centre: on the instrument's axis beyond its tip, where the tip at mid-depth
        of its hold covers TARGET_COVERAGE of it (bisection); the frame centre without one."""
        if self.instrument is None:
            return self.centre + rng.uniform(-0.05, 0.05, 2) * self.size
        axis_in = -self.tool_axis_out
        normal = np.array([-axis_in[1], axis_in[0]]) * rng.uniform(-0.25, 0.25) * self.radius
        m = self.tool_matrix.copy()  # the tip at mid-depth of its oscillation
        m[:, 2] += 0.175 * self.radius * self.tool_axis_out
        alpha = cv2.warpAffine(self.instrument.alpha, m, self.size)
        lo, hi = -1.0 * self.radius, 2.5 * self.radius
        for _ in range(30):
            delta = 0.5 * (lo + hi)
            cover = self._coverage(shape + self.tool_tip + delta * axis_in + normal, alpha)
            if cover > TARGET_COVERAGE:
                lo = delta
            else:
                hi = delta
        centre = self.tool_tip + 0.5 * (lo + hi) * axis_in + normal
        margin = 1.3 * self.radius
        return np.clip(centre, margin, np.array(self.size) - margin)

    def _build_motion(self, rng) -> None:
        r = self.radius
        scale = self.definition.deformation
        c = self.ac_center

        def near(spread):
            return tuple(c + rng.uniform(-spread, spread, 2) * r)

        a0 = float(rng.uniform(0, 2 * math.pi))

        radials = [
            # breathing: a broad swell beside the AC at 0.25-0.3 Hz
            Radial(near(1.2), 1.6 * r, 0.10 * scale, float(rng.uniform(0.25, 0.30)), 0.0),
            # a pulsing bump inside the AC (a vessel, a bowel loop)
            Radial(tuple(c + 0.3 * r * np.array([math.cos(a0), math.sin(a0)])), 0.55 * r, 0.08 * scale,
                   float(rng.uniform(0.8, 1.1)), float(rng.uniform(0, 2 * math.pi))),
        ]
        # local bulges on the AC's rim, each at its own rate: what no homography follows
        pulses = []
        for k in range(5):
            angle = a0 + k * 2 * math.pi / 5 + float(rng.uniform(-0.25, 0.25))
            normal = np.array([math.cos(angle), math.sin(angle)])
            turn = float(rng.uniform(-0.5, 0.5))
            direction = normal * math.cos(turn) + np.array([-normal[1], normal[0]]) * math.sin(turn)
            pulses.append(Pulse(tuple(c + r * normal), 0.33 * r, tuple(direction), 0.25 * r * scale,
                                float(rng.uniform(0.35, 0.9)), float(rng.uniform(0, 2 * math.pi))))
        # peristalsis-like travelling waves, about the AC's size
        headings = float(rng.uniform(0, 2 * math.pi)) + np.arange(2) * math.pi / 2
        waves = [Wave(0.035 * r * scale, float(rng.uniform(1.5, 1.8)) * r, float(h),
                      float(h + rng.uniform(-0.6, 0.6)), float(rng.uniform(0.3, 0.5)))
                 for h in headings]
        drags = []
        if scale > 0:
            # grasp at the instrument's tip (or beside the AC without one), drag back along its axis
            if self.instrument is not None:
                point = tuple(self.tool_tip)
                pull = self.tool_axis_out
            else:
                point = near(0.6)
                pull = np.array([1.0, 0.0])
            amount = 0.30 * r * scale
            side = rng.uniform(-0.3, 0.3)
            vec = amount * (pull + side * np.array([-pull[1], pull[0]]))
            h0, h1 = self.tau_hold
            keys = [(h0 + 0.02, (0.0, 0.0)), (h0 + 0.10, tuple(vec)), (h1 - 0.02, tuple(vec))]
            drags.append(Drag(point, 0.75 * r, keys, h1 - 0.02, self.duration_s))
            # the same after the blackout: the AC is found again on tissue pulled out of shape
            b = self.blackout_frames.start / self.frames if self.blackout_frames else 0.62
            # a drag of up to 0.5 radii in a random direction (two draws: the scenes as published)
            vec2 = 0.35 * r * scale * np.array([math.cos(rng.uniform(0, 6.3)),
                                                math.sin(rng.uniform(0, 6.3))])
            keys2 = [(b - 0.01, (0.0, 0.0)), (b + 0.04, tuple(vec2)), (b + 0.10, tuple(vec2))]
            drags.append(Drag(near(0.7), 0.8 * r, keys2, b + 0.10, self.duration_s))
        self.deformation = Deformation(radials, pulses, waves, drags)

        # the camera: pan/roll/zoom, then the AC leaves the view and comes back
        W, H = self.size
        pan1 = tuple(rng.uniform(-0.06, 0.06, 2) * self.size)
        roll1 = float(rng.choice([-1, 1]) * rng.uniform(8, 14))
        leave = self._leave_pan(1.6)
        l0, l1, l2, l3 = self.tau_leave
        b0 = self.blackout_frames.start / self.frames if self.blackout_frames else 0.60
        pan2 = tuple(rng.uniform(-0.04, 0.04, 2) * self.size)
        pan_keys = [(0.0, (0.0, 0.0)), (0.40, (0.0, 0.0)), (0.50, pan1), (0.56, (0.0, 0.0)),
                    (b0, (0.0, 0.0)), (b0 + 0.05, pan2), (l0, pan2)]
        roll_keys = [(0.0, 0.0), (0.40, 0.0), (0.48, roll1), (0.56, 0.0), (b0, 0.0),
                     (b0 + 0.05, -0.5 * roll1),
                     (l0, -0.5 * roll1), (l3, 0.0)]
        zoom_keys = [(0.0, 1.0), (0.44, 1.0), (0.52, 1.15), (0.58, 1.0), (b0 + 0.05, 0.92)]
        if self.definition.leave_view:
            pan_keys += [(l1, leave), (l2, leave), (l3, (0.0, 0.0)), (0.96, (0.0, 0.0)),
                         (1.0, tuple(0.03 * np.array(self.size)))]
            zoom_keys += [(l0, 0.92), (l1, 1.6), (l2, 1.6), (l3, 1.0), (1.0, 1.05)]
        else:
            pan_keys += [(1.0, pan2)]
        self.camera = Camera(tuple(self.centre), pan_keys, roll_keys, zoom_keys)

    def _leave_pan(self, zoom: float) -> Tuple[float, float]:
        """A pan that, at ``zoom``, puts the AC past the nearest image side with a margin."""
        c, W, H = self.ac_center, self.width, self.height
        z = self.centre + zoom * (c - self.centre)  # AC centre after the zoom, before the pan
        gap = 1.6 * zoom * self.radius
        options = [(-(z[0] + gap), 0.0), (W + gap - z[0], 0.0),
                   (0.0, -(z[1] + gap)), (0.0, H + gap - z[1])]
        # the nearest side of the un-zoomed AC leaves first: the smallest pan
        return min(options, key=lambda p: abs(p[0]) + abs(p[1]))

    # -- maps --------------------------------------------------------------------------------
    def tau(self, index: int) -> float:
        return index / max(1, self.frames - 1)

    def forward(self, points: np.ndarray, index: int) -> np.ndarray:
        """Frame-0 pixels -> frame-``index`` pixels (exact: the truth)."""
        tau, t = self.tau(index), index / FPS
        x = np.asarray(points, np.float64).reshape(-1, 2)
        z = x.copy()
        for _ in range(200):
            z_next = x + self.deformation.field(z, tau, t)
            change = float(np.abs(z_next - z).max()) if len(z) else 0.0
            z = z_next
            if change < INVERSION_TOLERANCE_PX:
                break
        else:
            raise RuntimeError("the tissue motion could not be inverted (it folds)")
        m = self.camera.matrix(tau)
        return z @ m[:2, :2].T + m[:2, 2]

    def backward_map(self, index: int) -> np.ndarray:
        """(h, w, 2) float32: for every frame-``index`` pixel, its source-image position.

        Evaluated exactly every MAP_STEP pixels and interpolated bilinearly in between (the field
        is smooth: < 0.02 px off on these scenes, against ~4x the time at every pixel)."""
        tau, t = self.tau(index), index / FPS
        step = MAP_STEP
        gw, gh = (self.width - 1) // step + 2, (self.height - 1) // step + 2
        ys, xs = np.mgrid[0:gh, 0:gw].astype(np.float32) * step
        y = np.stack([xs, ys], axis=-1)
        inv = np.linalg.inv(self.camera.matrix(tau)).astype(np.float32)
        z = y @ inv[:2, :2].T + inv[:2, 2]
        x = z - self.deformation.field(z, tau, t)
        s = self.source_from_frame0.astype(np.float32)
        coarse = np.ascontiguousarray(x @ s[:2, :2].T + s[:2, 2], dtype=np.float32)
        u = np.tile(np.arange(self.width, dtype=np.float32) / step, (self.height, 1))
        v = np.tile((np.arange(self.height, dtype=np.float32) / step)[:, None], (1, self.width))
        return cv2.remap(coarse, u, v, cv2.INTER_LINEAR)

    def max_gradient(self, index: int, step: int = 8) -> float:
        """Largest spectral norm of grad e_t over a grid covering the frame (finite differences)."""
        tau, t = self.tau(index), index / FPS
        ys, xs = np.mgrid[0:self.height:step, 0:self.width:step].astype(np.float64)
        z = np.stack([xs, ys], axis=-1)
        h = 0.5
        field = self.deformation.field
        ex = (field(z + [h, 0], tau, t) - field(z - [h, 0], tau, t)) / (2 * h)
        ey = (field(z + [0, h], tau, t) - field(z - [0, h], tau, t)) / (2 * h)
        jac = np.stack([ex, ey], axis=-1)  # (..., 2 components, 2 derivatives)
        return float(np.linalg.norm(jac.reshape(-1, 2, 2), ord=2, axis=(1, 2)).max())

    # -- frames ------------------------------------------------------------------------------
    def truth(self, index: int, alpha: Optional[np.ndarray]) -> FrameTruth:
        polygon = self.forward(self.resampled, index)
        area = max(1e-9, polygon_area(polygon))
        inside = rasterize(polygon, self.size)
        in_image = min(1.0, np.count_nonzero(inside) / area)
        covered = 0.0 if alpha is None else np.count_nonzero(inside & (alpha >= COVERED_ALPHA)) / area
        covered = min(covered, in_image)
        blackout = index in self.blackout_frames
        visible = 0.0 if blackout else max(0.0, in_image - covered)
        if not inside.any():
            visibility = "OFV"
        elif visible <= 0.0:
            visibility = "TO"
        elif covered == 0.0 and in_image >= 0.999:
            visibility = "SAV"
        else:
            visibility = "PO"
        return FrameTruth(index, polygon, visibility, float(visible), float(covered),
                          float(in_image), blackout)

    def render(self, index: int, rng: np.random.Generator,
               instrument_visible: bool = True) -> Tuple[np.ndarray, FrameTruth]:
        """Frame ``index`` (BGR uint8) and its truth; the tests leave the instrument out."""
        tau = self.tau(index)
        layer = self.tool_layer(tau)
        alpha = None if layer is None else layer[1]
        truth = self.truth(index, alpha)
        if truth.blackout:
            image = np.zeros((self.height, self.width, 3), np.float32)
        else:
            m = self.backward_map(index)
            image = cv2.remap(self.source, m[..., 0], m[..., 1], cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REFLECT_101).astype(np.float32)
            if layer is not None and instrument_visible:
                color, a = layer
                image = image * (1.0 - a[..., None]) + color * a[..., None]
        image += rng.normal(0.0, NOISE_SIGMA, image.shape).astype(np.float32)
        return np.clip(np.round(image), 0, 255).astype(np.uint8), truth


# ---------------------------------------------------------------------------------------------
# The best-homography bound

def best_homography_jaccard(drawn_resampled: np.ndarray, truth: np.ndarray,
                            image_size: Optional[Tuple[int, int]]) -> float:
    """Jaccard against ``truth`` of the resampled drawn polygon moved by the least-squares
    homography from it to ``truth`` (point i to point i): what any homography tracker could at
    best reach in that frame."""
    from softtrack.evaluation.metrics import jaccard

    src = np.asarray(drawn_resampled, np.float64).reshape(-1, 1, 2)
    dst = np.asarray(truth, np.float64).reshape(-1, 1, 2)
    H, _ = cv2.findHomography(src, dst, 0)
    if H is None:
        return 0.0
    moved = cv2.perspectiveTransform(src, H).reshape(-1, 2)
    return jaccard(moved, truth, image_size)


def best_homography_bound(drawn: np.ndarray, gt_polygons: Sequence[Optional[np.ndarray]],
                          image_size: Optional[Tuple[int, int]]) -> Optional[float]:
    """Mean over the frames with a true polygon (visible, SAV/PO) of :func:`best_homography_jaccard`,
    the drawn polygon resampled as the truth was; None without such frames."""
    resampled = resample_polygon(drawn)
    values = []
    for truth in gt_polygons:
        if truth is None:
            continue
        truth = np.asarray(truth, np.float64).reshape(-1, 2)
        if len(truth) != len(resampled):
            raise RealWarpError(f"a true polygon has {len(truth)} points, the drawn polygon resampled"
                                f" {len(resampled)}: not a real-texture scene's truth")
        values.append(best_homography_jaccard(resampled, truth, image_size))
    return float(np.mean(values)) if values else None


def bound_from_scene_dir(scene_dir: Path) -> Optional[float]:
    """The best-homography bound of a written scene (polygon.json and gt.jsonl)."""
    scene_dir = Path(scene_dir)
    drawn = np.asarray(json.loads((scene_dir / "polygon.json").read_text())["polygon"], np.float64)
    lines = (scene_dir / "gt.jsonl").read_text().splitlines()
    polygons = [json.loads(line)["polygon"] for line in lines]
    meta = json.loads((scene_dir / "scene.json").read_text())
    return best_homography_bound(drawn, polygons, (meta["width"], meta["height"]))


def scene_checks(scene: RealWarpScene) -> dict:
    """The scene's figures without rendering it: best-homography bound, frames with the
    instrument over 20-60 % of the AC, the deformation's largest gradient, visibility counts."""
    bounds, coverage, counts = [], [], {}
    resampled = resample_polygon(scene.drawn)
    for i in range(scene.frames):
        layer = scene.tool_layer(scene.tau(i), alpha_only=True)
        truth = scene.truth(i, None if layer is None else layer[1])
        if truth.visibility in ("SAV", "PO"):
            bounds.append(best_homography_jaccard(resampled, truth.polygon, scene.size))
        coverage.append(truth.instrument_fraction)
        counts[truth.visibility] = counts.get(truth.visibility, 0) + 1
    coverage = np.asarray(coverage)
    return {"best_homography_bound": float(np.mean(bounds)) if bounds else None,
            "frames_instrument_20_60pct": int(np.count_nonzero((coverage >= 0.2) & (coverage <= 0.6))),
            "max_deformation_gradient": max(scene.max_gradient(i) for i in range(0, scene.frames, 10)),
            "visibility_counts": counts}


# ---------------------------------------------------------------------------------------------
# Writing a scene

def _round(a, digits=3):
    return np.round(np.asarray(a, np.float64), digits).tolist()


def make_scene(name: str, seed: int = 0, frames: Optional[int] = None,
               tools_dir: Optional[str] = None, source: Optional[str] = None,
               definition: Optional[RealScene] = None) -> RealWarpScene:
    """Scene ``name`` with its inputs read and checked (raises :class:`RealWarpError`)."""
    definition = definition or REAL_SCENES[name]
    source_image = None
    if source is not None:
        source_image = load_source(Source(os.path.abspath(source)))
    scene = RealWarpScene(definition, seed=seed, frames=frames,
                          tools_dir=Path(tools_dir) if tools_dir else None, source_image=source_image)
    # checked before anything is written: a seed whose bumps pile up could fold the tissue
    scene.max_deformation_gradient = max(scene.max_gradient(i) for i in range(0, scene.frames, 10))
    if scene.max_deformation_gradient >= MAX_DEFORMATION_GRADIENT:
        raise RealWarpError(f"seed {seed} makes {name}'s deformation too steep"
                            f" ({scene.max_deformation_gradient:.2f} >= {MAX_DEFORMATION_GRADIENT}:"
                            " close to folding); choose another --seed")
    return scene


def write_scene(scene: RealWarpScene, out_dir: str, progress=None, source: Optional[str] = None) -> dict:
    """Render ``scene`` into ``out_dir`` (left/NNNNNN.png, polygon.json, gt.jsonl, scene.json);
    returns scene.json's content."""
    definition, name = scene.definition, scene.definition.name
    out = Path(out_dir)
    (out / "left").mkdir(parents=True, exist_ok=True)
    (out / "polygon.json").write_text(json.dumps({"polygon": _round(scene.drawn)}) + "\n")
    rng = np.random.default_rng(definition.base_seed * 7919 + scene.seed)
    drawn_rounded = np.round(scene.drawn, 3)
    resampled = resample_polygon(drawn_rounded)
    bounds, coverage = [], []
    max_grad = getattr(scene, "max_deformation_gradient", None)
    if max_grad is None:
        max_grad = max(scene.max_gradient(i) for i in range(0, scene.frames, 10))
    counts: Dict[str, int] = {}
    from concurrent.futures import ThreadPoolExecutor
    pool = ThreadPoolExecutor(max_workers=2)
    pending = []
    with open(out / "gt.jsonl", "w") as gt:
        for i in range(scene.frames):
            image, truth = scene.render(i, rng)
            params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
            pending.append(pool.submit(cv2.imwrite, str(out / "left" / f"{i:06d}.png"), image, params))
            if len(pending) > 8:
                if not all(f.result() for f in pending[:-4]):
                    raise OSError(f"cannot write frames to {out / 'left'}")
                pending = pending[-4:]
            present = truth.visibility in ("SAV", "PO")
            if present:
                bounds.append(best_homography_jaccard(resampled, truth.polygon, scene.size))
            coverage.append(truth.instrument_fraction)
            counts[truth.visibility] = counts.get(truth.visibility, 0) + 1
            gt.write(json.dumps({
                "frame": i, "polygon": _round(truth.polygon) if present else None,
                "visibility": truth.visibility, "visible_fraction": round(truth.visible_fraction, 4),
                "instrument_fraction": round(truth.instrument_fraction, 4),
                "in_image_fraction": round(truth.in_image_fraction, 4),
                "blackout": truth.blackout}) + "\n")
            if progress is not None:
                progress(i)
    if not all(f.result() for f in pending):
        raise OSError(f"cannot write frames to {out / 'left'}")
    pool.shutdown()
    if max_grad >= MAX_DEFORMATION_GRADIENT:
        raise RuntimeError(f"scene {name}: the deformation's gradient reaches {max_grad:.2f}"
                           f" (>= {MAX_DEFORMATION_GRADIENT}): too close to folding")
    coverage = np.asarray(coverage)
    meta = {
        "scenario": definition.name, "kind": "real-texture non-rigid (softtrack.sim.realwarp)",
        "split": definition.split, "description": definition.description, "seed": scene.seed,
        "frames": scene.frames, "fps": FPS, "width": scene.width, "height": scene.height,
        "source": source or definition.source.path, "source_frame": definition.source.frame,
        "source_crop": definition.source.crop, "source_upscale": definition.source.upscale,
        "instrument": None if scene.instrument is None else scene.instrument.source,
        "resample_spacing_px": RESAMPLE_SPACING_PX, "drawn_vertices": int(len(scene.drawn)),
        "truth_vertices": int(len(scene.resampled)),
        "best_homography_bound": float(np.mean(bounds)) if bounds else None,
        "blackout_frames": [scene.blackout_frames.start, scene.blackout_frames.stop - 1]
        if scene.blackout_frames else None,
        "frames_instrument_20_60pct": int(np.count_nonzero((coverage >= 0.2) & (coverage <= 0.6))),
        "max_instrument_fraction": float(coverage.max()) if len(coverage) else 0.0,
        "max_deformation_gradient": round(max_grad, 3),
        "visibility_counts": counts,
        "gt_extra_fields": {"instrument_fraction": "share of the AC's area an instrument covers",
                            "in_image_fraction": "share of the AC's area inside the image",
                            "blackout": "the frame is black (0.5 s blackout)"},
    }
    (out / "scene.json").write_text(json.dumps(meta, indent=1) + "\n")
    return meta
