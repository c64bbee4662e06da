"""Tool-distance node: for each instrument tip, the distance to the active constraint's 3D points.

Subscribes ``/softtrack/constraint_points`` (PointCloud2, camera frame) and
``/softtrack/constraint`` (validity); looks the tips ``~tool_frames`` up in tf.  Publishes
``/softtrack/tool_distance`` (softtrack/ToolDistance, one message per tip) every time new
constraint points arrive and whenever tf moves a tip or the level changes (polled at ``~rate``);
until the first constraint points arrive (and again after ROS time went back), UNKNOWN with the
reason for every tip at ``~rate`` (header.frame_id empty before the first points);
``/softtrack/tool_distance_markers`` (a line from each tip to its closest point, coloured by level).

Constraint points give a level only when the newest constraint message is valid and so were the
points' own and every one since (by stamp, not by arrival; softtrack.tool_distance.points_verdict):
points of an older frame that come late after a lost, re-initializing or redefined constraint are
dropped; while usable points are still on their way nothing new is published, for at most the
cloud watchdog's timeout, then UNKNOWN. The level is that
of a lower bound of the distance, the measured one minus ``~distance_error`` (m, default
softtrack.tool_distance.DISTANCE_ERROR: why that value is there); ``distance`` is the measured one.

Parameters: ``~tool_frames`` (list; default the dVRK's PSM1/PSM2 tool tips as in softtrack's
simulator bags), ``~warn_distance`` and ``~stop_distance`` (m), ``~max_age`` (s: an older
constraint is UNKNOWN), ``~instrument_radius``/``~instrument_length`` (m: the instrument's own points
around its shaft, along the tip frame's -z axis, are left out), ``~max_points`` (a denser constraint
cloud is thinned to this many points before the k-d tree is built), ``~rate`` (Hz),
``~watchdog_periods``/``~watchdog_min_timeout`` (see below), ``~heap_trim_period`` (s, as the
tracker node's), ``~memory_report``/``~memory_report_period`` (a file and a period in s: a
diagnosis aid, off by default, see softtrack.ros.periodic.start_memory_report).

Never stale: besides an invalid or old constraint, every tip is UNKNOWN when the constraint or its
points stop coming: no message for ``~watchdog_periods`` (2) of their usual periods, at least
``~watchdog_min_timeout`` (0.1 s), measured on the wall clock (a paused bag stops ROS time, and
a dead tracker node says nothing).  The tips are polled on the wall clock too, so the check runs
with no input at all.  When ROS time jumps back (a bag played with --loop), the constraint points
and the remembered poses are dropped; tf2's listener clears its own buffer on such a jump.
"""

from __future__ import annotations

import collections
import gc
import threading
import time

import numpy as np

import rospy
import tf2_ros
from geometry_msgs.msg import Point, Vector3
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from softtrack.msg import ActiveConstraint, ToolDistance
from softtrack.ros.periodic import start_heap_trim, start_memory_report, start_periodic
from softtrack.ros.tracker_node import number_param, strip_frame_id
from softtrack.tool_distance import (DISTANCE_ERROR, REFUSE, STOP, UNKNOWN, WAIT, WARN, Assessment,
                                     ConstraintHistory, ConstraintIndex, assess, points_verdict)

COLORS = {UNKNOWN: (0.6, 0.6, 0.6), 1: (0.2, 0.9, 0.2), WARN: (1.0, 0.8, 0.0), STOP: (1.0, 0.1, 0.1)}


class Arrivals:
    """Wall-clock arrival times of one stream: how long since the last message, and whether that
    is longer than the stream's usual period allows."""

    def __init__(self, periods: float, min_timeout: float):
        self.periods, self.min_timeout = periods, min_timeout
        self.last = None
        self.intervals = collections.deque(maxlen=25)

    def arrived(self) -> None:
        now = time.monotonic()
        if self.last is not None:
            self.intervals.append(now - self.last)
        self.last = now

    def timeout(self) -> float:
        period = float(np.median(self.intervals)) if self.intervals else 0.04
        return max(self.min_timeout, self.periods * period)

    def silent_for(self) -> float:
        """Seconds since the last message when that is too long, else 0."""
        if self.last is None:
            return 0.0
        quiet = time.monotonic() - self.last
        return quiet if quiet > self.timeout() else 0.0


def cloud_xyz(msg: PointCloud2) -> np.ndarray:
    """The x, y, z float32 fields of a PointCloud2 as an (N, 3) array, without a Python loop."""
    offs = {f.name: f.offset for f in msg.fields if f.datatype == 7}  # FLOAT32
    if not {"x", "y", "z"} <= set(offs) or msg.point_step == 0:
        raise ValueError("cloud has no float32 x, y, z")
    n = msg.width * msg.height
    raw = np.frombuffer(msg.data, np.uint8, count=n * msg.point_step).reshape(n, msg.point_step) \
        if msg.row_step == msg.width * msg.point_step else None
    if raw is None:  # padded rows
        rows = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.row_step)
        raw = rows[:, :msg.width * msg.point_step].reshape(n, msg.point_step)
    cols = [raw[:, offs[c]:offs[c] + 4].copy().view(np.float32).reshape(-1) for c in "xyz"]
    return np.stack(cols, axis=1)


class ToolDistanceNode:
    def __init__(self):
        self.tools = rospy.get_param("~tool_frames", ["psm1_tool_tip", "psm2_tool_tip"])
        self.warn = float(rospy.get_param("~warn_distance", 0.015))
        self.stop = float(rospy.get_param("~stop_distance", 0.006))
        self.max_age = float(rospy.get_param("~max_age", 0.5))
        self.future_constraints = 0  # constraint and points messages ignored: stamped ahead of ROS time
        self.radius = float(rospy.get_param("~instrument_radius", 0.0045))
        self.length = float(rospy.get_param("~instrument_length", 0.2))
        self.max_points = int(rospy.get_param("~max_points", 8000))
        self.error = float(rospy.get_param("~distance_error", DISTANCE_ERROR))
        if not 0 < self.stop <= self.warn:
            raise ValueError("need 0 < stop_distance <= warn_distance")
        if not self.error >= 0:
            raise ValueError("need distance_error >= 0")
        periods = float(rospy.get_param("~watchdog_periods", 2.0))
        min_timeout = float(rospy.get_param("~watchdog_min_timeout", 0.1))
        if periods < 1.0 or min_timeout <= 0:
            raise ValueError("need watchdog_periods >= 1 and watchdog_min_timeout > 0")
        self.constraint_arrivals = Arrivals(periods, min_timeout)
        self.cloud_arrivals = Arrivals(periods, min_timeout)
        self.last_now = None  # ROS time of the last update, to see time jump back
        self.dropped_reason = ""  # why there are no constraint points although some came
        self.lock = threading.Lock()
        # update() runs in three threads (the poll, a constraint, new points): each decides and
        # publishes under this lock, so that the messages go out in the order of the decisions (a
        # level decided just before the constraint was lost, published just after the UNKNOWN that
        # loss caused, would stand as the last word). Taken before self.lock, never inside it.
        self.publish_lock = threading.RLock()
        self.index = None
        self.cloud_frame = ""
        self.cloud_stamp = rospy.Time(0)
        self.history = ConstraintHistory()
        self.changed_wall = time.monotonic()  # when the newest constraint or points last arrived
        self.late_points = 0  # constraint points dropped: barred (ConstraintHistory) or older than the last
        self.used_points = 0
        rospy.on_shutdown(lambda: rospy.loginfo(
            "tool distance: %d constraint point clouds taken, %d dropped (barred or older than the last)",
            self.used_points, self.late_points))
        self.last_pose = {}
        self.last_level = {}
        self.tf_buffer = tf2_ros.Buffer(rospy.Duration(10.0))
        self.tf_listener = tf2_ros.TransformListener(self.tf_buffer)
        self.pub = rospy.Publisher("/softtrack/tool_distance", ToolDistance, queue_size=20)
        self.pub_markers = rospy.Publisher("/softtrack/tool_distance_markers", MarkerArray, queue_size=5)
        rospy.Subscriber("/softtrack/constraint", ActiveConstraint, self.on_constraint, queue_size=20)
        rospy.Subscriber("/softtrack/constraint_points", PointCloud2, self.on_cloud, queue_size=2,
                         buff_size=2 ** 24, tcp_nodelay=True)
        # polled on the wall clock (softtrack.ros.periodic: a paused or looping bag must not stop it)
        self.period = 1.0 / float(rospy.get_param("~rate", 50.0))
        start_periodic("tool distance: poll", self.period, lambda: self.update(force=False))

    def on_constraint(self, msg):
        now = self.check_time_jump()  # a new timeline's first message must not be judged against the old's
        # Taken in, it would stand as the newest over every message of the new timeline, and a
        # "lost" (which ends everything up to the newest) would bar them all.
        if self.from_old_timeline(msg.header.stamp, now, "a constraint"):
            return
        with self.lock:
            self.constraint_arrivals.arrived()
            newest = self.history.seen(msg.header.stamp.to_nsec(), msg.valid, msg.phase == "init",
                                       lost=msg.phase == "lost", dropped=msg.phase == "dropped")
            if newest:
                self.changed_wall = time.monotonic()
        # an invalid answer ends the level at once (a late one bars its frame's points); a dropped frame says nothing
        if not msg.valid and msg.phase != "dropped":
            self.update(force=True)

    def on_cloud(self, msg):
        try:
            xyz = cloud_xyz(msg)
        except ValueError as exc:
            rospy.logerr_throttle(5.0, "tool distance: constraint points skipped: %s", exc)
            return
        now = self.check_time_jump()
        # taken in, they would stand as the newest and turn away every newer cloud of the new
        # timeline as late
        if self.from_old_timeline(msg.header.stamp, now, "constraint points"):
            return
        stamp = msg.header.stamp.to_nsec()
        with self.lock:
            self.cloud_arrivals.arrived()
            late = self.history.barred(stamp) or self.index is not None and stamp < self.cloud_stamp.to_nsec()
            if late:
                self.late_points += 1
        if late:  # a constraint since them was lost or redefined, or newer points came first
            rospy.logdebug("tool distance: constraint points dropped: a constraint since them was not valid "
                           "or redefined the AC, or newer points came first (%d so far)", self.late_points)
            return
        t0 = time.perf_counter()
        index = ConstraintIndex(xyz, self.max_points)
        with self.lock:
            self.used_points += 1
            self.index = index
            self.dropped_reason = ""
            self.cloud_frame = strip_frame_id(msg.header.frame_id)
            self.cloud_stamp = msg.header.stamp
            self.changed_wall = time.monotonic()
        rospy.logdebug("tool distance: k-d tree of %d points in %.2f ms", len(index),
                       (time.perf_counter() - t0) * 1e3)
        self.update(force=True)

    def from_old_timeline(self, stamp, now, what: str) -> bool:
        """Whether a message stamped ``stamp`` is ahead of ROS time ``now`` by more than ~max_age:
        the old timeline's, arriving after time went back (a bag loop). Counted and logged
        (throttled); the caller ignores it."""
        ahead = (stamp - now).to_sec()
        if now.is_zero() or ahead <= self.max_age:
            return False
        self.future_constraints += 1
        rospy.logwarn_throttle(5.0, "tool distance: %s stamped %.2f s ahead of ROS time ignored (time went "
                               "back?)", what, ahead)
        return True

    def check_time_jump(self):
        """ROS time now; drops the constraint points when it went back: their stamps are of another
        timeline.  (Read under the lock: two threads' readings must not look like a jump.)"""
        with self.lock:
            now = rospy.Time.now()
            last, self.last_now = self.last_now, now
            if last is None or now >= last:
                return now
            self.index = None
            self.dropped_reason = (f"ROS time went back by {(last - now).to_sec():.2f} s: waiting for new "
                                   "constraint points")
            self.history.reset()
            self.changed_wall = time.monotonic()
            self.cloud_stamp = rospy.Time(0)
            self.last_pose.clear()
        # the listener clears it too, but only when the next tf message comes: until then a lookup
        # would give the old timeline's poses
        self.tf_buffer.clear()
        rospy.logwarn("tool distance: ROS time went back by %.3f s (bag loop?): constraint points dropped",
                      (last - now).to_sec())
        return now

    def stale_reason(self, stamp, now) -> str:
        """Why the constraint cannot be trusted although it says valid ('' when it can)."""
        quiet = self.constraint_arrivals.silent_for()
        if quiet:
            return f"no constraint message for {quiet:.2f} s (tracker or its input stopped)"
        quiet = self.cloud_arrivals.silent_for()
        if quiet:
            return f"no constraint points for {quiet:.2f} s (cloud stopped)"
        if (stamp - now).to_sec() > self.max_age:
            return f"the constraint is stamped {(stamp - now).to_sec():.2f} s ahead of ROS time (time jumped back)"
        return ""

    def tip_pose(self, tool):
        """(position, shaft direction) of the tip in the cloud frame, or (None, reason)."""
        try:
            t = self.tf_buffer.lookup_transform(self.cloud_frame, tool, rospy.Time(0))
        except (tf2_ros.LookupException, tf2_ros.ConnectivityException, tf2_ros.ExtrapolationException,
                tf2_ros.InvalidArgumentException) as exc:
            return None, None, f"no transform {self.cloud_frame} <- {tool}: {str(exc).splitlines()[0]}"
        p = t.transform.translation
        q = t.transform.rotation
        x, y, z, w = q.x, q.y, q.z, q.w
        z_axis = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        return np.array([p.x, p.y, p.z]), -z_axis, t.header.stamp

    def update(self, force: bool):
        with self.publish_lock:
            self._update(force)

    def _update(self, force: bool):
        now = self.check_time_jump()
        with self.lock:
            index, frame, stamp = self.index, self.cloud_frame, self.cloud_stamp
            verdict, why = points_verdict(stamp.to_nsec() if index is not None else None, self.history,
                                          time.monotonic() - self.changed_wall, self.cloud_arrivals.timeout())
            stale = self.stale_reason(stamp, now) if index is not None else self.dropped_reason
        if verdict == WAIT:  # usable points are on their way: the last message stands
            return
        markers = MarkerArray()
        for k, tool in enumerate(self.tools):
            tip, shaft, info = self.tip_pose(tool) if frame else (None, None, "")
            pose_stamp = info if tip is not None else now
            key = None if tip is None else tuple(np.round(tip, 5))
            age = (now - stamp).to_sec()
            if verdict == REFUSE:
                a = Assessment(UNKNOWN, stale if index is None and stale else why)
            elif stale:
                a = Assessment(UNKNOWN, stale)
            else:
                a = assess(index, tip, True, age, self.max_age, self.warn, self.stop, shaft, self.radius,
                           self.length, no_tip_reason=info if tip is None else "", error=self.error)
            # publish on new points, on a moved tip, and on any change of level (a constraint that
            # goes stale must turn UNKNOWN even when nothing moves); with no points at all, at every
            # poll: a controller that just connected hears why there is no level
            if not force and index is not None and key == self.last_pose.get(tool) \
                    and a.level == self.last_level.get(tool):
                continue
            self.last_pose[tool], self.last_level[tool] = key, a.level
            msg = ToolDistance()
            msg.header.frame_id = frame
            msg.header.stamp = pose_stamp if pose_stamp != rospy.Time(0) else now
            msg.tool_frame = tool
            msg.level, msg.level_name, msg.reason = a.level, a.level_name, a.reason
            msg.distance = a.distance
            if tip is not None:
                msg.tip = Point(*tip)
            if a.closest is not None:
                msg.closest_point = Point(*a.closest)
                msg.direction = Vector3(*a.direction)
            msg.constraint_stamp = stamp
            msg.constraint_age = age
            msg.constraint_points = len(index) if index is not None else 0
            self.pub.publish(msg)
            markers.markers.append(self.marker(k, msg, a, tip))
        if markers.markers:
            self.pub_markers.publish(markers)

    def marker(self, k, msg, a, tip):
        m = Marker()
        m.header = msg.header
        m.ns, m.id = "softtrack_tool_distance", k
        m.type = Marker.LINE_LIST
        m.pose.orientation.w = 1.0
        m.scale.x = 0.0008
        m.lifetime = rospy.Duration(0.5)
        r, g, b = COLORS[a.level]
        m.color = ColorRGBA(r, g, b, 1.0)
        if tip is not None and a.closest is not None:
            m.action = Marker.ADD
            m.points = [Point(*tip), Point(*a.closest)]
        else:
            m.action = Marker.DELETE
        return m


def main():
    rospy.init_node("softtrack_tool_distance")
    try:
        ToolDistanceNode()
        start_heap_trim(number_param("~heap_trim_period", 10.0))
        start_memory_report(str(rospy.get_param("~memory_report", "")),
                            number_param("~memory_report_period", 60.0, float, 1.0))
    except ValueError as exc:
        rospy.logfatal("softtrack tool distance: bad parameter: %s", exc)
        raise SystemExit(2)
    # what start-up made (rospy, tf2, scipy) is never garbage: keep full collections, which would
    # walk all of it (tens of ms), to what the node allocates from now on
    gc.freeze()
    rospy.spin()
