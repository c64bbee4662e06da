"""A scene: one scenario, seed and length, rendered frame by frame with its ground truth."""

from __future__ import annotations

import functools
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import List, Optional

import numpy as np

from .camera import CameraPose, StereoRig
from .render import Cylinder, Effects, Renderer
from .scenarios import SCENARIOS, Script, Tool
from .surface import Bump, GridFrame, Surface, SurfaceState, material_to_world
from .texture import paint_polygon, tissue_texture

FPS = 25.0
SHUTTER_S = 0.5 / FPS  # 180-degree shutter: motion blur integrates half the frame interval
MAX_BLUR_PX = 14.0  # longer blurs are capped (and the filter stays in OpenCV's fast direct path)
AC_VERTICES = 20
AC_DIAMETER_FRACTION = 0.17  # of the image width, at frame 0
SMOKE_OCCLUDES = 0.7  # smoke opacity above which the tissue counts as hidden
SHAFT = dict(albedo=(38, 38, 42), specular=0.35, shininess=16)
METAL = dict(albedo=(118, 120, 125), specular=0.7, shininess=32)


@functools.lru_cache(maxsize=2)
def _texture(seed: int):
    return tissue_texture(seed)


@functools.lru_cache(maxsize=2)
def _surface(seed: int):
    return Surface(seed)


@dataclass
class FrameState:
    """Everything about one frame, before rendering."""

    index: int
    time_s: float
    pose: CameraPose
    grid: np.ndarray
    hgrid: np.ndarray  # the grid's height channels (H, Hx, Hy), contiguous
    cylinders: List[Cylinder]
    tip_world: Optional[np.ndarray]  # jaw-tip midpoint, mm
    tool_axes: Optional[np.ndarray]  # 3x3 world rotation of the tool-tip frame (z along the jaws)
    effects: Effects  # of the left view
    right_noise_offset: tuple  # the right view differs only in its noise
    light: np.ndarray


@dataclass
class FrameResult:
    index: int
    time_s: float
    left: np.ndarray
    right: np.ndarray
    depth_mm: Optional[np.ndarray]
    polygon: Optional[np.ndarray]  # (K, 2) left pixels, or None under TO/OFV
    polygon_projected: np.ndarray  # (K, 2) left pixels, always (may lie outside the image)
    visibility: str
    visible_fraction: float
    in_image_fraction: float
    ac_boundary_cam_mm: np.ndarray  # (K, 3) left camera optical frame
    ac_interior_cam_mm: np.ndarray  # (M, 3)
    tip_cam_mm: Optional[np.ndarray]
    tip_rot_cam: Optional[np.ndarray]
    state: FrameState
    views: tuple  # (left, right) render.ViewBuffers: node-level geometry, for checks


def scaled_rig(width: int, height: int) -> StereoRig:
    """The dVRK-like rig at this resolution: focal 1000 px at 1280 px width (same field of view at
    smaller test sizes), baseline 4.5 mm."""
    return StereoRig(width=width, height=height, focal_px=1000.0 * width / 1280.0, baseline_mm=4.5)


class Scene:
    """Scenario ``name`` with ``seed``, ``frames`` long, at ``width`` x ``height`` pixels."""

    def __init__(self, name: str, seed: int = 0, frames: Optional[int] = None, width: int = 1280,
                 height: int = 720, threads: int = 2):
        self.scenario = SCENARIOS[name]
        self.seed = int(seed)
        self.frames = int(frames) if frames is not None else self.scenario.default_frames
        self.rig = scaled_rig(width, height)
        self.texture, self.tex_frame = _texture(self.seed)
        self.surface = _surface(self.seed)
        self.grid_frame: GridFrame = self.surface.grid
        self.renderer = Renderer(self.rig, self.texture, self.tex_frame, self.grid_frame, self.seed)
        self.rng = np.random.default_rng([self.seed, 1234])
        self.duration_s = self.frames / FPS
        self.pool = ThreadPoolExecutor(max_workers=threads) if threads > 1 else None
        self.breath_phase, self.heart_phase = self.rng.uniform(0, 2 * np.pi, 2)
        self.ac_xy = (0.0, 0.0)
        self._define_ac()

    # -- the active constraint ------------------------------------------------------------------
    def _define_ac(self) -> None:
        """Draw the surgeon's polygon on frame 0 and back-project it onto the surface."""
        rig = self.rig
        st = self.state(0)
        _, points, sample, _ = self.renderer.intersect_surface(st.grid, st.pose)
        uv_nodes = np.stack([points[0] - sample[..., 3], points[1] - sample[..., 4]], -1)
        centre = np.array([rig.cx + self.rng.uniform(-0.06, 0.06) * rig.width,
                           rig.cy + self.rng.uniform(-0.06, 0.06) * rig.height])
        radius = 0.5 * AC_DIAMETER_FRACTION * rig.width
        phases = self.rng.uniform(0, 2 * np.pi, 3)
        theta = np.linspace(0, 2 * np.pi, AC_VERTICES, endpoint=False)
        r = radius * (1 + 0.16 * np.sin(2 * theta + phases[0]) + 0.08 * np.sin(3 * theta + phases[1])
                      + 0.04 * np.sin(5 * theta + phases[2]))
        r *= radius / np.mean(r)
        poly_px = centre + np.column_stack([r * np.cos(theta), r * np.sin(theta)])
        self.ac_uv = self.renderer.sample_nodes(uv_nodes, poly_px)
        # Interior samples (for visibility and ac_points): a regular grid in surface coordinates.
        lo, hi = self.ac_uv.min(0), self.ac_uv.max(0)
        n = 24
        gu, gv = np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))
        cand = np.column_stack([gu.ravel(), gv.ravel()])
        inside = _points_in_polygon(cand, self.ac_uv)
        self.ac_interior_uv = cand[inside].astype(np.float32)
        step = max(1, len(self.ac_interior_uv) // 100)
        self.ac_interior_export = np.arange(0, len(self.ac_interior_uv), step)
        c = self.renderer.sample_nodes(uv_nodes, centre[None])[0]
        self.ac_xy = (float(c[0]), float(c[1]))

    def painted_texture(self, bgr=(0, 255, 0)) -> np.ndarray:
        """The scene's texture with the AC filled in a flat colour (for checking the ground truth)."""
        return paint_polygon(self.texture, self.tex_frame, self.ac_uv, bgr)

    # -- the state of one frame ------------------------------------------------------------------
    def script(self, tau: float) -> Script:
        return self.scenario.script(tau, tau * self.duration_s, self.duration_s, self.ac_xy)

    def tau(self, index: float) -> float:
        return index / max(1, self.frames - 1)

    def pose_at(self, tau: float) -> CameraPose:
        sc = self.script(tau)
        return CameraPose.looking_at(sc.target_xy, sc.distance_mm, math.radians(sc.roll_deg),
                                     math.radians(sc.tilt_x_deg), math.radians(sc.tilt_y_deg))

    def state(self, index: int) -> FrameState:
        tau = self.tau(index)
        t = index / FPS
        sc = self.script(tau)
        pose = self.pose_at(tau)
        breath = math.sin(2 * math.pi * 0.25 * t + self.breath_phase)
        beat = 2 * math.pi * 1.2 * t + self.heart_phase
        surface = SurfaceState(breathing_mm=1.8 * sc.breathing * breath,
                               breathing_slide_mm=(0.6 * sc.breathing * breath, 0.9 * sc.breathing * breath),
                               heartbeat_mm=(0.35 * sc.heartbeat * math.sin(beat),
                                             0.25 * sc.heartbeat * math.sin(beat - 1.3)),
                               bumps=list(sc.bumps))
        cylinders, tip, axes = [], None, None
        if sc.tool is not None:
            tip, axes, tool_bumps = self._place_tool(sc.tool, surface, pose)
            surface.bumps.extend(tool_bumps)
            cylinders = _tool_cylinders(tip, axes, sc.tool.jaw_open_deg)
        grid = self.surface.grid_at(surface)
        # Auto-exposure compensates most of the inverse-square change with the working distance.
        auto = (sc.distance_mm / 80.0) ** 1.6
        if sc.tool is not None:  # ... and darkens when bright metal comes close to the lens
            auto *= 1.0 - 0.35 * sc.tool.near_camera
        blur = self._blur(tau)
        frame_rng = np.random.default_rng([self.seed, index, 77])
        effects = Effects(exposure=auto * sc.exposure, smoke_density=sc.smoke, smoke_time_s=t,
                          blur_px=blur, noise_sigma=sc.noise_sigma * math.sqrt(max(auto * sc.exposure, 0.3)),
                          noise_offset=tuple(int(v) for v in frame_rng.integers(0, 64, 2)))
        right_noise = tuple(int(v) for v in frame_rng.integers(0, 64, 2))
        light = pose.C + pose.R @ np.array([self.rig.baseline_mm / 2, -2.5, 0.0])
        return FrameState(index=index, time_s=t, pose=pose, grid=grid,
                          hgrid=np.ascontiguousarray(grid[..., :3]), cylinders=cylinders, tip_world=tip,
                          tool_axes=axes, effects=effects, right_noise_offset=right_noise, light=light)

    def _place_tool(self, tool: Tool, surface: SurfaceState, pose: CameraPose):
        """Tip position, tool axes and the deformation the tool makes."""
        bumps: List[Bump] = []
        rest = np.array(tool.tip_xy, float)
        ground = self.surface.height_at(surface, rest[0], rest[1])
        xy = rest.copy()
        z = ground + tool.height_mm
        if tool.grasp_lift_mm > 0:
            xy = rest + np.array(tool.drag_mm)
            z = ground + tool.grasp_lift_mm
            bumps.append(Bump(x=xy[0], y=xy[1], sigma_mm=7.0 if tool.grasp_lift_mm < 8 else 10.0,
                              amp_mm=tool.grasp_lift_mm, drag_mm=tool.drag_mm))
        elif tool.height_mm < 0:
            bumps.append(Bump(x=xy[0], y=xy[1], sigma_mm=5.0, amp_mm=tool.height_mm))
        az, el = math.radians(tool.azimuth_deg), math.radians(tool.elevation_deg)
        shaft = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        tip = np.array([xy[0], xy[1], z])
        if tool.near_camera > 0:
            # Close to the lens, across the line of sight to the AC: the shaft fills the AC's view.
            ac_world = np.array([self.ac_xy[0], self.ac_xy[1], self.surface.height_at(surface, *self.ac_xy)])
            sight = ac_world - pose.C
            sight /= np.linalg.norm(sight)
            anchor = pose.C + tool.near_depth_mm * sight
            a = math.radians(tool.near_azimuth_deg)
            lateral = pose.R @ np.array([math.cos(a), math.sin(a), -0.15])
            lateral /= np.linalg.norm(lateral)
            near_tip = anchor - 26.0 * lateral  # the 8 mm shaft, not the jaws, is over the AC
            w = tool.near_camera
            tip = (1 - w) * tip + w * near_tip
            shaft = (1 - w) * shaft + w * lateral
            shaft /= np.linalg.norm(shaft)
        # Tool-tip frame: z along the jaws (away from the shaft), x along the jaw hinge.
        z_axis = -shaft
        hinge = np.cross(shaft, [0.0, 0.0, 1.0])
        if np.linalg.norm(hinge) < 1e-6:
            hinge = np.array([1.0, 0.0, 0.0])
        hinge /= np.linalg.norm(hinge)
        y_axis = np.cross(z_axis, hinge)
        axes = np.column_stack([hinge, y_axis, z_axis])
        return tip, axes, bumps

    def _blur(self, tau: float):
        """Image motion (px) of the AC centre during the exposure, from the camera's motion."""
        dtau = 0.5 * SHUTTER_S / max(self.duration_s, 1e-6)
        p = np.array([[self.ac_xy[0], self.ac_xy[1], 0.0]])
        a, _ = self.pose_at(max(0.0, tau - dtau)).project(self.rig, p)
        b, _ = self.pose_at(min(1.0, tau + dtau)).project(self.rig, p)
        v = (b - a)[0]
        if not np.all(np.isfinite(v)):
            return (0.0, 0.0)
        length = float(np.hypot(*v))
        if length > MAX_BLUR_PX:
            v = v * (MAX_BLUR_PX / length)
        return (float(v[0]), float(v[1]))

    # -- rendering ---------------------------------------------------------------------------------
    def render(self, index: int, texture: Optional[np.ndarray] = None, effects: bool = True,
               want_depth: bool = True) -> FrameResult:
        st = self.state(index)
        fx_left = st.effects
        fx_right = replace(st.effects, noise_offset=st.right_noise_offset)
        if not effects:
            fx_left = fx_right = Effects(exposure=st.effects.exposure)
        right_pose = st.pose.right(self.rig)
        args_l = (st.grid, st.pose, st.light, st.cylinders, fx_left, want_depth, texture, st.hgrid)
        args_r = (st.grid, right_pose, st.light, st.cylinders, fx_right, False, texture, st.hgrid)
        if self.pool is not None:
            fut = self.pool.submit(self.renderer.render, *args_r)
            left = self.renderer.render(*args_l)
            right = fut.result()
        else:
            left = self.renderer.render(*args_l)
            right = self.renderer.render(*args_r)
        return self._ground_truth(st, left, right)

    def _ground_truth(self, st: FrameState, left, right) -> FrameResult:
        rig = self.rig
        boundary = material_to_world(st.grid, self.grid_frame, self.ac_uv)
        interior = material_to_world(st.grid, self.grid_frame, self.ac_interior_uv)
        poly, _ = st.pose.project(rig, boundary)
        cam_b = st.pose.to_camera(boundary)
        cam_i = st.pose.to_camera(interior)
        # Visibility: interior and boundary samples in the image and not hidden.
        pts = np.vstack([interior, boundary])
        px, z = st.pose.project(rig, pts)
        finite = np.all(np.isfinite(px), 1) & (z > 0)
        inside = finite & (px[:, 0] >= 0) & (px[:, 0] <= rig.width - 1) & (px[:, 1] >= 0) & \
            (px[:, 1] <= rig.height - 1)
        visible = inside.copy()
        if inside.any():
            g = np.round(self.renderer.node_index(px[inside])).astype(int)
            gi = np.clip(g[:, 0], 0, left.instrument.shape[1] - 1)
            gj = np.clip(g[:, 1], 0, left.instrument.shape[0] - 1)
            hidden = left.instrument[gj, gi] | (left.smoke[gj, gi] > SMOKE_OCCLUDES)
            visible[np.flatnonzero(inside)[hidden]] = False
        in_frac = float(inside.mean())
        vis_frac = float(visible.mean())
        if not inside.any():
            label = "OFV"
        elif not visible.any():
            label = "TO"
        elif visible.all():
            label = "SAV"
        else:
            label = "PO"
        tip_cam = rot = None
        if st.tip_world is not None:
            tip_cam = st.pose.to_camera(st.tip_world[None])[0]
            rot = st.pose.R.T @ st.tool_axes
        return FrameResult(index=st.index, time_s=st.time_s, left=left.image, right=right.image,
                           depth_mm=left.depth, polygon=None if label in ("TO", "OFV") else poly,
                           polygon_projected=poly, visibility=label, visible_fraction=vis_frac,
                           in_image_fraction=in_frac, ac_boundary_cam_mm=cam_b,
                           ac_interior_cam_mm=cam_i[self.ac_interior_export], tip_cam_mm=tip_cam,
                           tip_rot_cam=rot, state=st, views=(left, right))

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()


def _tool_cylinders(tip: np.ndarray, axes: np.ndarray, jaw_open_deg: float) -> List[Cylinder]:
    """Shaft, clevis and two jaws of a dVRK-like 8 mm instrument whose jaw tips meet at ``tip``."""
    hinge, y_axis, z_axis = axes[:, 0], axes[:, 1], axes[:, 2]
    half = math.radians(max(jaw_open_deg, 0.0)) / 2
    jaw_len = 9.0
    wrist = tip - z_axis * jaw_len * math.cos(half)
    shaft_dir = -z_axis
    cyl = [Cylinder(wrist + 7.0 * shaft_dir, wrist + 400.0 * shaft_dir, 4.2, **SHAFT),
           Cylinder(wrist, wrist + 7.0 * shaft_dir, 2.7, **METAL)]
    for side in (1, -1):
        d = z_axis * math.cos(half) + side * y_axis * math.sin(half)
        cyl.append(Cylinder(wrist, wrist + jaw_len * d, 1.2, **METAL))
    return cyl


def _points_in_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd rule point-in-polygon test, vectorised over points."""
    x, y = points[:, 0], points[:, 1]
    inside = np.zeros(len(points), bool)
    n = len(polygon)
    for k in range(n):
        x1, y1 = polygon[k]
        x2, y2 = polygon[(k + 1) % n]
        crosses = (y1 > y) != (y2 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (x < xc)
    return inside
