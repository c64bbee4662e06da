"""Instrument-tip to active-constraint distance, the cue a constraint controller acts on.

Pure functions (numpy/scipy, no ROS): a k-d tree over the constraint's 3D points, the closest point
and the direction away from it, the safety level from two thresholds on a lower bound of the
distance, the instrument's own points left out (the dense cloud sees the instrument too when it is
over the constraint), and which constraint points may give a level at all (by the stamps and
validity of the constraint messages, not by arrival order).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial import cKDTree

UNKNOWN, OK, WARN, STOP = 0, 1, 2, 3
LEVEL_NAMES = {UNKNOWN: "UNKNOWN", OK: "OK", WARN: "WARN", STOP: "STOP"}

#: m, how much the measured distance can exceed the true one where that decides a level: the level
#: is that of the lower bound ``distance - DISTANCE_ERROR`` (the tool-distance node's
#: ~distance_error). Chosen on five replays of simulator exp2 (400 frames, seed 3) played as
#: test/rostest/tool_distance_replay.test plays it (0.3x), every tip message judged against the
#: scene's true tip-to-AC distance (docs/performance.md, "Against the simulator's truth"): at the
#: touch the jaws hide the tissue and its points within ~instrument_radius are left out as the
#: instrument's, so a true 0.1-5 mm measured up to 8.35 mm with the previous node's points up to
#: 0.5 s old (the grasp lifts the tissue), up to 6.0 mm in this node's four runs. 3 mm was the least
#: error with no false-safe level in any run; 4 mm keeps 1 mm over it.
DISTANCE_ERROR = 0.004

#: what the node does with the constraint points it has (points_verdict)
USE, WAIT, REFUSE = "use", "wait", "refuse"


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


def level_for(distance: float, warn: float, stop: float, error: float = 0.0) -> int:
    """The level of the lower bound ``distance - error`` of the true distance: STOP at or below
    ``stop``, WARN at or below ``warn``, OK beyond. A level is a promise that the tip is at least
    that far, so it is never chosen on the measured distance alone."""
    if not np.isfinite(distance):
        return UNKNOWN
    bound = distance - error
    return STOP if bound <= stop else WARN if bound <= warn else OK


class ConstraintHistory:
    """What the ActiveConstraint messages said, keyed by stamp (ns), not by arrival order: the
    newest one, the newest stamp that was not valid (lost, reinit, waiting) and the newest that
    defined a new AC (phase "init"), and which recent stamps were valid. A message that comes late
    still counts for its own stamp: a late "lost" bars every point of its frame and before."""

    RECENT = 64  # valid stamps remembered: ~2.5 s of frames at 25 Hz, more than ~max_age

    def __init__(self):
        self.reset()

    def seen(self, stamp: int, valid: bool, new_definition: bool = False, lost: bool = False,
             dropped: bool = False) -> bool:
        """Takes one message; True when it is now the newest (same stamp: the later word counts).

        ``lost``: the tracker's watchdog's message (phase "lost": no image came). It is about now,
        not about an image: its stamp is the tracker's clock reading, which can be older than the
        newest image's stamp (a paused bag holds ROS time; a camera whose clock runs ahead of the
        tracker's), so it bars everything seen up to it and stands as the newest.

        ``dropped``: an image the tracker had no time for (phase "dropped"). It says nothing of the
        AC (the frames before and after it say that), so it changes nothing here: barring the points
        before it would leave every tip UNKNOWN after each dropped frame until points of a newer
        frame came, which the dense cloud delivers 1-7 frames late on a loaded machine."""
        if dropped:
            return False
        if lost and self.stamp is not None:
            stamp = max(stamp, self.stamp)
        if not valid:
            self.invalid_at = max(self.invalid_at or stamp, stamp)
            self.valid_stamps.discard(stamp)
        else:
            self.valid_stamps.add(stamp)
            while len(self.valid_stamps) > self.RECENT:
                self.valid_stamps.discard(min(self.valid_stamps))
            if new_definition:
                self.defined_at = max(self.defined_at or stamp, stamp)
        if self.stamp is not None and stamp < self.stamp:
            return False
        self.stamp, self.valid = stamp, bool(valid)
        return True

    def barred(self, points_stamp: int) -> bool:
        """Points of this stamp can never give a level: a constraint at or after them was not
        valid, or a new AC was defined after them (they are of the old one)."""
        return (self.invalid_at is not None and points_stamp <= self.invalid_at
                or self.defined_at is not None and points_stamp < self.defined_at)

    def reset(self) -> None:
        """Forgets everything (ROS time went back: a new timeline's stamps are all older)."""
        self.stamp: Optional[int] = None
        self.valid = False
        self.invalid_at: Optional[int] = None
        self.defined_at: Optional[int] = None
        self.valid_stamps = set()


def points_verdict(points_stamp: Optional[int], history: ConstraintHistory, waited: float,
                   patience: float):
    """(USE | WAIT | REFUSE, reason): may the constraint points stamped ``points_stamp`` (ns) give
    a level? Only when the newest constraint is valid, the points' own constraint was valid, and
    every constraint since them too, of the same AC (ConstraintHistory.barred, REFUSE at once):
    points of an older frame that arrive late never stand for a newer lost or re-initializing
    constraint, whatever the arrival order. (Points older than a newest valid constraint of the
    same AC are used: the dense cloud lags the tracker by one to several frames on a loaded
    machine; the caller's ~max_age limits their age.) Otherwise the node WAITs (publishes nothing new) for at most
    ``patience`` s since the later of points and constraint arrived (``waited``: the points of a new
    constraint come tens of ms after it), then REFUSEs (UNKNOWN)."""
    if points_stamp is None:
        return REFUSE, "no constraint points received yet"
    if history.stamp is not None and not history.valid:
        return REFUSE, "the constraint is not valid (tracker lost or re-initializing)"
    if history.barred(points_stamp):  # at once: they can never become usable
        return REFUSE, "no constraint points since the constraint was lost, re-initialized or redefined"
    if history.stamp is not None and points_stamp in history.valid_stamps:
        return USE, ""
    if waited < patience:
        return WAIT, ""
    if history.stamp is None or points_stamp > history.stamp:
        return REFUSE, f"no constraint message for the constraint points, for {waited:.2f} s"
    return REFUSE, f"no valid constraint message of the constraint points' frame, for {waited:.2f} s"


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
           no_tip_reason: str = "no transform for the tip", error: float = 0.0) -> Assessment:
    """The safety assessment of one tip. UNKNOWN, never OK, whenever the answer is not known; the
    level is that of the lower bound ``distance - error`` (level_for), the distance the measured one."""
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
    return Assessment(level_for(d, warn, stop, error), "", d, q, direction)
