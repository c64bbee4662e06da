"""Writing a simulated scene to disk: frames, calibration, ground truth, and optionally a ROS bag.

Layout of ``DIR`` (units and conventions are in docs/simulator.md):

    left/000000.png ...    right/000000.png ...     rectified BGR frames
    depth/000000.png ...   left-view depth, uint16, 1 unit = 0.01 mm (0 = none)
    left.yaml, right.yaml  ROS camera_calibration_parsers calibration
    polygon.json           the AC at frame 0, the tracker's input format
    gt.jsonl               per frame: {"frame", "polygon", "visibility", "visible_fraction"}
    ac_points.jsonl        per frame: AC boundary and interior points, left optical frame, metres
    frames.jsonl           per frame: time, camera pose, tool tip, effects, visible fractions
    scene.json             scenario, seed, intrinsics, baseline, frame rate, file formats
    scene.bag              with --bag
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Optional

import cv2
import numpy as np

# The dVRK's names and stamping live with the rig (camera.py), which bag.py reads too.
from .camera import CAMERA_NAMES, IMAGE_FRAME_IDS, StereoRig
from .scene import FPS, FrameResult, Scene

DEPTH_UNIT_MM = 0.01


def calibration_yaml(rig: StereoRig, right: bool) -> str:
    """camera_calibration_parsers YAML of one rectified camera (distortion-free, R = identity)."""
    def mat(rows, cols, values):
        data = ", ".join(repr(float(v)) for v in np.asarray(values).ravel())
        return f"  rows: {rows}\n  cols: {cols}\n  data: [{data}]\n"

    return (f"image_width: {rig.width}\nimage_height: {rig.height}\n"
            f"camera_name: {CAMERA_NAMES[int(right)]}\n"
            f"camera_matrix:\n{mat(3, 3, rig.K)}"
            f"distortion_model: plumb_bob\n"
            f"distortion_coefficients:\n{mat(1, 5, np.zeros(5))}"
            f"rectification_matrix:\n{mat(3, 3, np.eye(3))}"
            f"projection_matrix:\n{mat(3, 4, rig.projection(right))}")


def _round(a, digits):
    return np.round(np.asarray(a, float), digits).tolist()


class SceneWriter:
    """Writes frames as they are rendered; PNG encoding runs in worker threads."""

    def __init__(self, scene: Scene, out_dir: str, bag: bool = False, workers: int = 2):
        self.scene = scene
        self.out = out_dir
        for sub in ("left", "right", "depth"):
            os.makedirs(os.path.join(out_dir, sub), exist_ok=True)
        self.pool = ThreadPoolExecutor(max_workers=workers)
        self.pending = []
        self.gt = open(os.path.join(out_dir, "gt.jsonl"), "w")
        self.points = open(os.path.join(out_dir, "ac_points.jsonl"), "w")
        self.frames = open(os.path.join(out_dir, "frames.jsonl"), "w")
        self.bag = None
        if bag:
            from .bag import BagWriter
            self.bag = BagWriter(os.path.join(out_dir, "scene.bag"), scene.rig)
        rig = scene.rig
        for right in (False, True):
            with open(os.path.join(out_dir, "right.yaml" if right else "left.yaml"), "w") as f:
                f.write(calibration_yaml(rig, right))
        self._write_json("scene.json", self.description())

    def description(self) -> dict:
        sc, rig = self.scene, self.scene.rig
        return {
            "scenario": sc.scenario.name, "description": sc.scenario.description, "seed": sc.seed,
            "frames": sc.frames, "fps": FPS, "width": rig.width, "height": rig.height,
            "fx": rig.focal_px, "fy": rig.focal_px, "cx": rig.cx, "cy": rig.cy,
            "baseline_m": rig.baseline_mm / 1000.0,
            "camera_names": list(CAMERA_NAMES), "image_frame_ids": list(IMAGE_FRAME_IDS),
            "depth": {"files": "depth/%06d.png", "dtype": "uint16", "unit_m": DEPTH_UNIT_MM / 1000.0,
                      "zero": "no data"},
            "ac_vertices": int(len(sc.ac_uv)),
            "ac_surface_uv_mm": _round(sc.ac_uv, 4),
        }

    def _write_json(self, name, obj):
        with open(os.path.join(self.out, name), "w") as f:
            json.dump(obj, f, indent=1)
            f.write("\n")

    def _png(self, path, image):
        # Noisy 8-bit frames barely compress with LZ77: Huffman-only is faster and even smaller;
        # smooth 16-bit depth compresses well with the default strategy.
        params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
        if image.dtype == np.uint8:
            params += [cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
        if not cv2.imwrite(path, image, params):
            raise OSError(f"cannot write {path}")

    def write(self, r: FrameResult) -> None:
        i = r.index
        name = f"{i:06d}.png"
        depth = np.clip(np.round(r.depth_mm / DEPTH_UNIT_MM), 0, 65535).astype(np.uint16)
        for sub, img in (("left", r.left), ("right", r.right), ("depth", depth)):
            self.pending.append(self.pool.submit(self._png, os.path.join(self.out, sub, name), img))
        if len(self.pending) > 12:  # bound the memory held by queued frames
            for fut in self.pending[:-6]:
                fut.result()
            self.pending = self.pending[-6:]
        if i == 0:
            self._write_json("polygon.json", {"polygon": _round(r.polygon_projected, 3)})
        polygon = None if r.polygon is None else _round(r.polygon, 3)
        self.gt.write(json.dumps({"frame": i, "polygon": polygon, "visibility": r.visibility,
                                  "visible_fraction": round(float(r.visible_fraction), 4)}) + "\n")
        self.points.write(json.dumps({
            "frame": i, "boundary": _round(r.ac_boundary_cam_mm / 1000.0, 7),
            "interior": _round(r.ac_interior_cam_mm / 1000.0, 7)}) + "\n")
        st = r.state
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = st.pose.R, st.pose.C / 1000.0
        fx = st.effects
        self.frames.write(json.dumps({
            "frame": i, "time_s": round(r.time_s, 4),
            "world_from_left": _round(T, 7),
            "tool_tip_left_m": None if r.tip_cam_mm is None else _round(r.tip_cam_mm / 1000.0, 7),
            "visible_fraction": round(r.visible_fraction, 4),
            "in_image_fraction": round(r.in_image_fraction, 4),
            "exposure": round(fx.exposure, 4), "smoke": round(fx.smoke_density, 4),
            "motion_blur_px": _round(fx.blur_px, 2), "noise_sigma": round(fx.noise_sigma, 3)}) + "\n")
        if self.bag is not None:
            self.bag.write(r)

    def close(self) -> None:
        for fut in self.pending:
            fut.result()
        self.pool.shutdown()
        for f in (self.gt, self.points, self.frames):
            f.close()
        if self.bag is not None:
            self.bag.close()


def simulate(name: str, out_dir: str, seed: int = 0, frames: Optional[int] = None, width: int = 1280,
             height: int = 720, bag: bool = False, progress=None) -> Scene:
    """Render the whole scenario into ``out_dir``; returns the scene (for its metadata)."""
    scene = Scene(name, seed=seed, frames=frames, width=width, height=height)
    writer = SceneWriter(scene, out_dir, bag=bag)
    try:
        for i in range(scene.frames):
            writer.write(scene.render(i))
            if progress is not None:
                progress(i)
    finally:
        writer.close()
        scene.close()
    return scene
