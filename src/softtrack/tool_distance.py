"""Instrument-tip to active-constraint distance, the cue a constraint controller acts on.

Pure functions (numpy/scipy, no ROS): a k-d tree over the constraint's 3D points, the closest point
and the direction away from it, the safety level from two thresholds, and the instrument's own
points left out (the dense cloud sees the instrument too when it is over the constraint).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

UNKNOWN, OK, WARN, STOP = 0, 1, 2, 3
LEVEL_NAMES = {UNKNOWN: "UNKNOWN", OK: "OK", WARN: "WARN", STOP: "STOP"}


@dataclass
class Assessment:
    level: int
    reason: str = ""
    distance: float = float("nan")
    closest: Optional[np.ndarray] = None
    direction: Optional[np.ndarray] = None

    @property
    def level_name(self) -> str:
        return LEVEL_NAMES[self.level]


def level_for(distance: float, warn: float, stop: float) -> int:
    """STOP at or below ``stop``, WARN at or below ``warn``, OK beyond."""
    if not np.isfinite(distance):
        return UNKNOWN
    return STOP if distance <= stop else WARN if distance <= warn else OK


def outside_instrument(points: np.ndarray, tip: np.ndarray, shaft_dir: Optional[np.ndarray],
                       radius: float, length: float) -> np.ndarray:
    """Mask of the points farther than ``radius`` from the segment from ``tip`` back along
    ``shaft_dir`` (unit vector from the tip towards the instrument's body) for ``length``."""
    if shaft_dir is None or radius <= 0 or len(points) == 0:
        return np.ones(len(points), bool)
    rel = points - tip
    s = np.clip(rel @ shaft_dir, 0.0, length)
    lateral = rel - s[:, None] * shaft_dir[None]
    return np.einsum("ij,ij->i", lateral, lateral) > radius * radius


class ConstraintIndex:
    """A k-d tree over one set of constraint points (built once per cloud, queried per tip).

    ``max_points`` bounds the build cost: a denser cloud is thinned to every k-th point. The dense
    cloud's points are a fraction of a millimetre apart, so thinning a 40 000-point AC to 8 000
    moves the closest point by well under a millimetre, far below the WARN/STOP thresholds.
    """

    def __init__(self, points: np.ndarray, max_points: int = 0):
        self.points = np.asarray(points, np.float64).reshape(-1, 3)
        self.points = self.points[np.all(np.isfinite(self.points), axis=1)]
        self.thinned_from = len(self.points)
        if max_points and len(self.points) > max_points:
            step = int(np.ceil(len(self.points) / max_points))
            self.points = self.points[::step]
        # sliding-midpoint tree: ~3x faster to build than the balanced default, queries as fast
        self.tree = cKDTree(self.points, leafsize=24, balanced_tree=False, compact_nodes=False) \
            if len(self.points) else None

    def __len__(self) -> int:
        return len(self.points)

    def closest(self, tip: np.ndarray, shaft_dir: Optional[np.ndarray] = None, radius: float = 0.0,
                length: float = 0.0, k: int = 64):
        """(distance, closest point) to ``tip`` among the points not on the instrument, or None."""
        if self.tree is None:
            return None
        tip = np.asarray(tip, np.float64)
        kk = min(k, len(self.points))
        while True:
            d, idx = self.tree.query(tip, k=kk)
            d, idx = np.atleast_1d(d), np.atleast_1d(idx)
            keep = outside_instrument(self.points[idx], tip, shaft_dir, radius, length)
            if keep.any():
                j = int(np.argmax(keep))  # query results are sorted by distance
                return float(d[j]), self.points[idx[j]]
            if kk >= len(self.points):
                return None
            kk = min(len(self.points), kk * 4)  # the nearest ones were all on the instrument


def assess(index: Optional[ConstraintIndex], tip: Optional[np.ndarray], constraint_valid: bool,
           age: float, max_age: float, warn: float, stop: float,
           shaft_dir: Optional[np.ndarray] = None, radius: float = 0.0, length: float = 0.0,
           no_tip_reason: str = "no transform for the tip") -> Assessment:
    """The safety assessment of one tip. UNKNOWN, never OK, whenever the answer is not known."""
    if index is None:
        return Assessment(UNKNOWN, "no constraint received yet")
    if not constraint_valid:
        return Assessment(UNKNOWN, "the constraint is not valid (tracker lost or re-initializing)")
    if age > max_age:
        return Assessment(UNKNOWN, f"the constraint is {age:.2f} s old (limit {max_age:.2f} s)")
    if len(index) == 0:
        return Assessment(UNKNOWN, "the constraint has no 3D points (no depth inside the AC)")
    if tip is None:
        return Assessment(UNKNOWN, no_tip_reason)
    found = index.closest(tip, shaft_dir, radius, length)
    if found is None:
        return Assessment(UNKNOWN, "every constraint point is on the instrument")
    d, q = found
    direction = (tip - q) / d if d > 1e-12 else np.zeros(3)
    return Assessment(level_for(d, warn, stop), "", d, q, direction)
