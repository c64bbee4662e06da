"""The calibrated stereo endoscope: a rectified pinhole pair, like the dVRK's, and camera poses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: camera names of the calibration files
CAMERA_NAMES = ("jhu_daVinci_left", "jhu_daVinci_right")
# Image frame ids as a dVRK gscam launch might set them (leading slash: consumers must strip it);
# the tool-tip transform's parent is the same frame without the slash.
IMAGE_FRAME_IDS = ("/jhu_daVinci_left", "/jhu_daVinci_right")
TF_PARENT = "jhu_daVinci_left"
TF_CHILD = "psm1_tool_tip"
RIGHT_STAMP_OFFSET_S = 0.004  # the dVRK stamps its two cameras separately, a few ms apart


@dataclass(frozen=True)
class StereoRig:
    """A rectified stereo pair: same intrinsics, right camera ``baseline_mm`` along the left's +x.

    Pixel centres are at integer coordinates (OpenCV's convention); the principal point is the image
    centre.  Disparity of a point at depth Z (mm) is ``focal_px * baseline_mm / Z``.
    """

    width: int = 1280
    height: int = 720
    focal_px: float = 1000.0
    baseline_mm: float = 4.5

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2.0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.focal_px, 0, self.cx], [0, self.focal_px, self.cy], [0, 0, 1.0]])

    def projection(self, right: bool) -> np.ndarray:
        """The rectified 3x4 projection matrix (ROS camera_info P); translation in metres."""
        P = np.hstack([self.K, np.zeros((3, 1))])
        if right:
            P[0, 3] = -self.focal_px * self.baseline_mm / 1000.0
        return P


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# Looking straight down at the tissue: camera x = world X, camera y = world -Y, optical axis = -Z.
LOOK_DOWN = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])


@dataclass(frozen=True)
class CameraPose:
    """Pose of the left camera: ``R`` (world_from_camera rotation) and centre ``C`` (world, mm)."""

    R: np.ndarray
    C: np.ndarray

    @staticmethod
    def looking_at(target_xy, distance_mm: float, roll_rad: float = 0.0, tilt_x_rad: float = 0.0,
                   tilt_y_rad: float = 0.0, target_z: float = 0.0) -> "CameraPose":
        """The camera whose optical axis passes through ``(target_xy, target_z)`` at ``distance_mm``,
        tilted about its own x then y axes, then rolled about its optical axis."""
        R = LOOK_DOWN @ rot_x(tilt_x_rad) @ rot_y(tilt_y_rad) @ rot_z(roll_rad)
        target = np.array([target_xy[0], target_xy[1], target_z], float)
        return CameraPose(R=R, C=target - distance_mm * R[:, 2])

    def right(self, rig: StereoRig) -> "CameraPose":
        """The right camera of the rig."""
        return CameraPose(R=self.R, C=self.C + rig.baseline_mm * self.R[:, 0])

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> this camera's optical frame (N, 3), same units."""
        return (np.asarray(points_world, float) - self.C) @ self.R

    def project(self, rig: StereoRig, points_world: np.ndarray):
        """World points (N, 3) -> pixels (N, 2) and depths (N,) in this camera."""
        pc = self.to_camera(points_world)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            px = np.column_stack([rig.focal_px * pc[:, 0] / z + rig.cx,
                                  rig.focal_px * pc[:, 1] / z + rig.cy])
        return px, z
