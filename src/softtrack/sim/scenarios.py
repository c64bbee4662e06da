"""The five scenarios, named after the thesis's experiments, as scripts over normalised time.

A script maps (tau, t, duration) -> :class:`Script`, where tau in [0, 1] is the progress through
the scenario and t the time in seconds.  Camera moves, instrument actions, smoke and exposure
events are keyed on tau, so ``--frames`` makes the same story shorter (faster) or longer (slower);
breathing and heartbeat run in seconds at physiological rates.  Positions of the instrument and of
deformations are relative to ``ac`` (the AC centre's world position at frame 0, mm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Sequence, Tuple


from .surface import Bump

BASE_TILT = math.radians(10.0)  # surgeons rarely look straight down at the tissue


@dataclass
class Tool:
    """Where the instrument is.  Working pose: the tip over rest-plane point ``tip_xy`` (mm, world),
    ``height_mm`` above the tissue there (< 0 indents it).  With ``grasp_lift_mm`` > 0 the jaws hold
    the tissue at ``tip_xy`` and lift it by that much and drag it by ``drag_mm`` (the tip follows).  ``near_camera`` in [0, 1] blends
    towards a pose close to the lens over the AC's line of sight (total occlusion)."""

    tip_xy: Tuple[float, float]
    height_mm: float = 10.0
    azimuth_deg: float = 20.0  # direction of the shaft from the tip, in the world XY plane
    elevation_deg: float = 40.0
    jaw_open_deg: float = 10.0
    grasp_lift_mm: float = 0.0
    drag_mm: Tuple[float, float] = (0.0, 0.0)
    near_camera: float = 0.0
    near_depth_mm: float = 22.0
    near_azimuth_deg: float = 0.0  # shaft direction in the image for the near-camera pose


@dataclass
class Script:
    """Everything a scenario decides for one instant."""

    target_xy: Tuple[float, float] = (0.0, 0.0)
    distance_mm: float = 80.0
    roll_deg: float = 0.0
    tilt_x_deg: float = math.degrees(BASE_TILT)
    tilt_y_deg: float = 0.0
    breathing: float = 1.0  # scale of the breathing motion
    heartbeat: float = 1.0
    tool: Optional[Tool] = None
    bumps: List[Bump] = field(default_factory=list)  # deformations not made by the visible tool
    smoke: float = 0.0
    exposure: float = 1.0
    noise_sigma: float = 2.0


def smoothstep(x: float) -> float:
    x = min(1.0, max(0.0, x))
    return x * x * (3 - 2 * x)


def keyed(tau: float, keys: Sequence[Tuple[float, object]]):
    """Value at ``tau`` of a piecewise smooth (smoothstep-eased) curve through ``keys``
    [(tau_i, value_i), ...] sorted by tau; values are numbers or tuples of numbers."""
    if tau <= keys[0][0]:
        return keys[0][1]
    for (t0, v0), (t1, v1) in zip(keys, keys[1:]):
        if tau <= t1:
            w = smoothstep((tau - t0) / (t1 - t0)) if t1 > t0 else 1.0
            if isinstance(v0, tuple):
                return tuple(a + (b - a) * w for a, b in zip(v0, v1))
            return v0 + (v1 - v0) * w
    return keys[-1][1]


def recoil(t: float, t_release: float, amplitude: float) -> float:
    """Damped oscillation of tissue released at ``t_release`` from a displacement ``amplitude``."""
    if t < t_release:
        return 0.0
    dt = t - t_release
    return amplitude * math.exp(-dt / 0.22) * math.cos(2 * math.pi * 2.5 * dt)


def add(p, q):
    return (p[0] + q[0], p[1] + q[1])


# -- exp1: rotation and translation -------------------------------------------------------------
def exp1(tau: float, t: float, duration: float, ac) -> Script:
    target = keyed(tau, [(0.0, (0.0, 0.0)), (0.06, (0.0, 0.0)), (0.18, (14.0, 6.0)), (0.32, (-14.0, -6.0)),
                         (0.40, (0.0, 0.0)), (0.92, (0.0, 0.0)), (1.0, (6.0, -4.0))])
    roll = keyed(tau, [(0.0, 0.0), (0.40, 0.0), (0.50, 40.0), (0.60, -35.0), (0.68, 0.0), (0.92, 0.0),
                       (1.0, 25.0)])
    dist = keyed(tau, [(0.0, 80.0), (0.68, 80.0), (0.76, 55.0), (0.86, 125.0), (0.92, 80.0)])
    tilt = keyed(tau, [(0.0, 10.0), (0.92, 10.0), (1.0, 22.0)])
    return Script(target_xy=target, distance_mm=dist, roll_deg=roll, tilt_x_deg=tilt, breathing=0.6)


# -- exp2: instrument manipulation with partial occlusion -----------------------------------------
def exp2(tau: float, t: float, duration: float, ac) -> Script:
    tip = keyed(tau, [(0.0, (70.0, 25.0)), (0.08, (70.0, 25.0)), (0.22, (-14.0, 2.0)), (0.30, (9.0, -8.0)),
                      (0.45, (9.0, -8.0)), (0.50, (3.0, 11.0)), (0.68, (3.0, 11.0)), (0.681, (7.0, 14.0)),
                      (0.72, (9.0, 18.0)), (0.88, (-20.0, 8.0)), (1.0, (-80.0, 30.0))])
    height = keyed(tau, [(0.0, 14.0), (0.22, 11.0), (0.30, 0.0), (0.34, -5.0), (0.38, -1.0), (0.42, -5.5),
                         (0.45, 0.0), (0.50, 0.0), (0.68, 0.0), (0.72, 10.0), (1.0, 14.0)])
    lift = keyed(tau, [(0.0, 0.0), (0.52, 0.0), (0.60, 7.0), (0.68, 7.0), (0.681, 0.0)])
    drag = keyed(tau, [(0.0, (0.0, 0.0)), (0.52, (0.0, 0.0)), (0.60, (4.0, 3.0)), (0.68, (4.0, 3.0)),
                       (0.681, (0.0, 0.0))])
    jaw = keyed(tau, [(0.0, 10.0), (0.45, 10.0), (0.49, 45.0), (0.52, 4.0), (0.68, 4.0), (0.70, 40.0),
                      (0.76, 10.0)])
    tool = Tool(tip_xy=add(ac, tip), height_mm=height, grasp_lift_mm=lift, drag_mm=drag, jaw_open_deg=jaw,
                azimuth_deg=15.0, elevation_deg=38.0)
    bumps = _release_bumps(tau, t, duration, 0.68, add(ac, (3.0, 11.0)), (4.0, 3.0), 7.0, 7.0)
    return Script(tool=tool, bumps=bumps, target_xy=keyed(tau, [(0.0, (0.0, 0.0)), (1.0, (2.0, -1.5))]))


def _release_bumps(tau, t, duration, tau_release, rest_xy, drag, lift, sigma):
    """The tissue's damped recoil after the jaws let go of the material at ``rest_xy`` that they had
    lifted by ``lift`` and dragged by ``drag`` (a bump no longer held by the tool)."""
    t_release = tau_release * duration
    k = recoil(t, t_release, 1.0)
    if k == 0.0 or abs(k) < 1e-3:
        return []
    return [Bump(x=rest_xy[0] + drag[0] * k, y=rest_xy[1] + drag[1] * k, sigma_mm=sigma, amp_mm=lift * k,
                 drag_mm=(drag[0] * k, drag[1] * k))]


# -- exp3: total occlusions ---------------------------------------------------------------------
def exp3(tau: float, t: float, duration: float, ac) -> Script:
    tip = keyed(tau, [(0.0, (70.0, -20.0)), (0.10, (60.0, -10.0)), (0.20, (-12.0, 0.0)), (0.36, (-12.0, 0.0)),
                      (0.44, (-70.0, 10.0)), (0.66, (-70.0, 10.0)), (0.72, (-10.0, 6.0)), (0.86, (-10.0, 6.0)),
                      (1.0, (-80.0, 20.0))])
    near = keyed(tau, [(0.0, 0.0), (0.20, 0.0), (0.26, 1.0), (0.33, 1.0), (0.38, 0.0), (0.72, 0.0),
                       (0.75, 1.0), (0.81, 1.0), (0.86, 0.0)])
    azimuth = 200.0 if tau > 0.5 else 10.0
    tool = Tool(tip_xy=add(ac, tip), height_mm=10.0, azimuth_deg=azimuth, elevation_deg=35.0,
                near_camera=near, near_azimuth_deg=180.0 if tau > 0.5 else 0.0)
    smoke = keyed(tau, [(0.0, 0.0), (0.50, 0.0), (0.55, 1.9), (0.60, 1.9), (0.66, 0.0)])
    target = keyed(tau, [(0.0, (0.0, 0.0)), (0.27, (0.0, 0.0)), (0.32, (5.0, 3.0)), (0.76, (5.0, 3.0)),
                         (0.80, (1.0, -2.0))])
    roll = keyed(tau, [(0.0, 0.0), (0.27, 0.0), (0.32, 12.0), (0.76, 12.0), (0.80, 0.0)])
    return Script(tool=tool, smoke=smoke, target_xy=target, roll_deg=roll)


# -- exp4: severe deformation -------------------------------------------------------------------
def exp4(tau: float, t: float, duration: float, ac) -> Script:
    tip = keyed(tau, [(0.0, (60.0, -40.0)), (0.05, (60.0, -40.0)), (0.13, (0.0, -10.0)), (0.36, (0.0, -10.0)),
                      (0.361, (0.0, -18.0)), (0.42, (0.0, 0.0)), (0.60, (0.0, 0.0)), (0.64, (40.0, -30.0)),
                      (0.78, (40.0, -30.0)), (0.82, (11.0, 0.0)), (0.92, (11.0, 0.0)), (0.921, (20.0, 0.0)),
                      (1.0, (60.0, -30.0))])
    height = keyed(tau, [(0.0, 12.0), (0.13, 0.0), (0.36, 0.0), (0.39, 8.0), (0.42, 0.0), (0.47, -7.0),
                         (0.52, -2.0), (0.56, -7.5), (0.60, 0.0), (0.63, 12.0), (0.80, 10.0), (0.82, 0.0),
                         (0.92, 0.0), (0.95, 10.0)])
    lift = keyed(tau, [(0.0, 0.0), (0.15, 0.0), (0.26, 9.0), (0.36, 9.0), (0.361, 0.0), (0.83, 0.0),
                       (0.88, 6.0), (0.92, 6.0), (0.921, 0.0)])
    drag = keyed(tau, [(0.0, (0.0, 0.0)), (0.15, (0.0, 0.0)), (0.26, (0.0, -8.0)), (0.36, (0.0, -8.0)),
                       (0.361, (0.0, 0.0)), (0.83, (0.0, 0.0)), (0.88, (9.0, 0.0)), (0.92, (9.0, 0.0)),
                       (0.921, (0.0, 0.0))])
    jaw = keyed(tau, [(0.0, 30.0), (0.13, 40.0), (0.15, 4.0), (0.36, 4.0), (0.38, 35.0), (0.42, 5.0),
                      (0.82, 40.0), (0.83, 4.0), (0.92, 4.0), (0.94, 35.0)])
    tool = Tool(tip_xy=add(ac, tip), height_mm=height, grasp_lift_mm=lift, drag_mm=drag, jaw_open_deg=jaw,
                azimuth_deg=-35.0, elevation_deg=42.0)
    if tau < 0.5:
        bumps = _release_bumps(tau, t, duration, 0.36, add(ac, (0.0, -10.0)), (0.0, -8.0), 9.0, 10.0)
    else:
        bumps = _release_bumps(tau, t, duration, 0.92, add(ac, (11.0, 0.0)), (9.0, 0.0), 6.0, 10.0)
    # Twisting and stretching of the whole region (as if pulled by a second, unseen instrument).
    twist = keyed(tau, [(0.0, 0.0), (0.62, 0.0), (0.70, 0.35), (0.74, -0.3), (0.78, 0.0)])
    stretch = keyed(tau, [(0.0, 0.0), (0.62, 0.0), (0.68, 0.28), (0.74, -0.2), (0.78, 0.0)])
    lift_region = keyed(tau, [(0.0, 0.0), (0.62, 0.0), (0.70, 5.0), (0.78, 0.0)])
    if twist or stretch or lift_region:
        bumps.append(Bump(x=ac[0], y=ac[1], sigma_mm=16.0, amp_mm=lift_region, twist_rad=twist,
                          stretch=stretch))
    return Script(tool=tool, bumps=bumps, breathing=1.4)


# -- exp5: in-vivo-like mix -----------------------------------------------------------------------
def exp5(tau: float, t: float, duration: float, ac) -> Script:
    target = keyed(tau, [(0.0, (0.0, 0.0)), (0.10, (5.0, -3.0)), (0.30, (5.0, -3.0)), (0.36, (75.0, -3.0)),
                         (0.42, (75.0, -3.0)), (0.50, (2.0, 0.0)), (0.78, (2.0, 0.0)), (0.83, (2.0, -62.0)),
                         (0.88, (2.0, -62.0)), (0.93, (0.0, 0.0))])
    dist = keyed(tau, [(0.0, 80.0), (0.20, 80.0), (0.26, 62.0), (0.30, 80.0), (0.70, 80.0), (0.76, 115.0),
                       (0.80, 85.0)])
    roll = keyed(tau, [(0.0, 0.0), (0.24, 0.0), (0.30, 20.0), (0.50, 20.0), (0.56, 0.0), (0.92, 0.0),
                       (1.0, -25.0)])
    tip = keyed(tau, [(0.0, (70.0, 30.0)), (0.10, (70.0, 30.0)), (0.20, (-40.0, -5.0)), (0.24, (-80.0, -5.0)),
                      (0.56, (-80.0, -5.0)), (0.62, (-9.0, 6.0)), (0.70, (-9.0, 6.0)), (0.74, (-70.0, 20.0))])
    height = keyed(tau, [(0.0, 12.0), (0.56, 12.0), (0.62, 0.0), (0.64, -5.0), (0.67, -1.0), (0.69, -5.0),
                         (0.70, 0.0), (0.74, 12.0)])
    tool = Tool(tip_xy=add(ac, tip), height_mm=height, azimuth_deg=160.0 if tau > 0.4 else 15.0,
                elevation_deg=38.0)
    smoke = keyed(tau, [(0.0, 0.0), (0.52, 0.0), (0.56, 0.7), (0.60, 0.5), (0.66, 0.0)])
    exposure = keyed(tau, [(0.0, 1.0), (0.12, 1.0), (0.14, 0.7), (0.18, 0.85), (0.22, 1.0), (0.58, 1.0),
                           (0.60, 1.35), (0.64, 1.0), (0.92, 1.0), (0.96, 0.65), (1.0, 0.9)])
    return Script(target_xy=target, distance_mm=dist, roll_deg=roll, tool=tool, smoke=smoke,
                  exposure=exposure, breathing=1.2, heartbeat=1.5, noise_sigma=2.5)


@dataclass(frozen=True)
class Scenario:
    name: str
    script: Callable[..., Script]
    default_frames: int
    description: str


SCENARIOS: Dict[str, Scenario] = {s.name: s for s in [
    Scenario("exp1", exp1, 400, "rotation and translation: camera pan, roll, zoom in and out, tilt"),
    Scenario("exp2", exp2, 400, "instrument manipulation with partial occlusion: crossing, indentation, "
                                "grasp, pull and release"),
    Scenario("exp3", exp3, 400, "total occlusions: instrument close to the lens (twice) and dense smoke"),
    Scenario("exp4", exp4, 400, "severe deformation: large grasp-and-pull, deep indentation, twist and "
                                "stretch, release with recoil"),
    Scenario("exp5", exp5, 500, "in-vivo-like mix: camera motion, breathing, heartbeat, instrument, smoke, "
                                "exposure changes, two out-of-view periods"),
]}
