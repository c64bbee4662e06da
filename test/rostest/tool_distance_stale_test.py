#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: the tool distance keys on the constraint's stamp, not on arrival order (tool_distance_stale.test).

The test is the tracker, the constraint cloud, tf and the clock: a tissue plane 30 mm from the tip
(OK), then
- a newer constraint that is not valid, then the points of the older valid frame, late (as a
  loaded constraint cloud delivers them): UNKNOWN, and never OK/WARN/STOP again from them;
- a newer valid constraint, then the older frame's points, late: no level from those points, a
  level again once the newest constraint's own points come;
- ROS time goes back 10 s (a bag loop): the new timeline's constraint and points give a level again;
- the tracker's watchdog says "lost" with a stamp older than the newest constraint (its clock, not an
  image's: a paused bag holds ROS time, a camera's clock may run ahead of the tracker's), and the
  points of the newest valid frame come after it: never a level from them.
"""
import threading
import time
import unittest

import numpy as np
import rospy
import rostest
import tf2_ros
from geometry_msgs.msg import TransformStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs import point_cloud2
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header

from softtrack.msg import ActiveConstraint, ToolDistance
from softtrack.tool_distance import OK, UNKNOWN

FRAME = "left_frame"
SETTLE_S = 1.0  # how long a late message is given to do harm (the node's poll is 50 Hz)


def tissue(n=60, z=0.08, half=0.01):
    g = np.linspace(-half, half, n)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


class ToolDistanceStaleTest(unittest.TestCase):
    def setUp(self):
        self.lock = threading.Lock()
        self.offset = 0.0  # s added to the wall clock to make ROS time
        self.wall0 = time.time()
        rospy.init_node("tool_distance_stale_test")
        self.clock_pub = rospy.Publisher("/clock", Clock, queue_size=10)
        threading.Thread(target=self.run_clock, daemon=True).start()
        self.constraint_pub = rospy.Publisher("/softtrack/constraint", ActiveConstraint, queue_size=10)
        self.points_pub = rospy.Publisher("/softtrack/constraint_points", PointCloud2, queue_size=10)
        self.got = []
        rospy.Subscriber("/softtrack/tool_distance", ToolDistance, self.on_distance, queue_size=100)
        self.tf = tf2_ros.StaticTransformBroadcaster()
        t = TransformStamped()
        t.header.frame_id, t.child_frame_id = FRAME, "psm1_tool_tip"
        t.transform.translation.z = 0.05  # 30 mm in front of the tissue
        t.transform.rotation.w = 1.0
        self.tf.sendTransform(t)
        deadline = time.time() + 30.0  # the node's start-up on a loaded 2-core machine
        while time.time() < deadline and (self.constraint_pub.get_num_connections() == 0
                                          or self.points_pub.get_num_connections() == 0 or not self.got):
            time.sleep(0.1)

    def now(self) -> rospy.Time:
        return rospy.Time.from_sec(1000.0 + time.time() - self.wall0 + self.offset)

    def run_clock(self):
        while not rospy.is_shutdown():
            with self.lock:
                stamp = self.now()
            self.clock_pub.publish(Clock(clock=stamp))
            time.sleep(0.01)

    def on_distance(self, msg):
        with self.lock:
            self.got.append((time.monotonic(), msg))

    def constraint(self, stamp, valid, phase=None):
        m = ActiveConstraint()
        m.header = Header(stamp=stamp, frame_id=FRAME)
        m.valid, m.phase = valid, phase or ("tracking" if valid else "lost")
        self.constraint_pub.publish(m)
        return time.monotonic()

    def points(self, stamp):
        self.points_pub.publish(point_cloud2.create_cloud_xyz32(Header(stamp=stamp, frame_id=FRAME), tissue()))
        return time.monotonic()

    def since(self, t):
        with self.lock:
            return [m for w, m in self.got if w >= t]

    def wait_for(self, t, level, constraint_stamp=None, timeout=5.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(m.level == level and (constraint_stamp is None or m.constraint_stamp == constraint_stamp)
                   for m in self.since(t)):
                return
            time.sleep(0.02)
        self.fail(f"no {level} (constraint stamp {constraint_stamp}) within {timeout} s: "
                  f"{[(m.level_name, m.reason) for m in self.since(t)][-5:]}")

    def test_late_points_never_stand_for_a_newer_constraint(self):
        t1 = self.now()
        w = self.constraint(t1, True)
        self.points(t1)
        self.wait_for(w, OK, t1)

        # a newer constraint, not valid; then the older valid frame's points, late
        time.sleep(0.1)
        t2 = self.now()
        w = self.constraint(t2, False)
        self.wait_for(w, UNKNOWN)
        time.sleep(0.05)
        self.points(t1)
        time.sleep(SETTLE_S)
        levels = [(m.level_name, m.reason) for m in self.since(w) if m.level != UNKNOWN]
        self.assertEqual(levels, [], "late points of an older valid frame gave a level after a newer invalid constraint")

        # a newer valid constraint; the older frame's points, late, then its own
        t3 = self.now()
        w = self.constraint(t3, True)
        self.points(t1)
        time.sleep(SETTLE_S)
        self.points(t3)
        self.wait_for(w, OK, t3)
        older = [m.constraint_stamp.to_sec() for m in self.since(w) if m.level != UNKNOWN and m.constraint_stamp < t3]
        self.assertEqual(older, [], "a level from points older than the newest constraint")

        # ROS time goes back: the new timeline starts over
        with self.lock:
            self.offset -= 10.0
        time.sleep(0.5)
        t4 = self.now()
        self.assertLess(t4, t1)
        w = self.constraint(t4, True)
        time.sleep(0.05)
        self.points(t4)
        self.wait_for(w, OK, t4)

        # one node and one clock for every case: a second test method's set-up would restart the
        # clock (time going back) under the node
        self.lost_stamped_before_the_newest_constraint_ends_it()

    def lost_stamped_before_the_newest_constraint_ends_it(self):
        # 25 Hz of valid frames, each with its points: the node learns their periods and says OK
        stamps = []
        for _ in range(25):
            stamps.append(self.now())
            w = self.constraint(stamps[-1], True)
            self.points(stamps[-1])
            time.sleep(0.04)
        self.wait_for(w, OK, stamps[-1])
        # the watchdog's "lost", stamped 0.1 s before the newest frame; then the newest valid
        # frame's points, late (the dense cloud lags the tracker)
        self.constraint(stamps[-1] - rospy.Duration(0.1), False, "lost")
        time.sleep(0.03)
        w = self.points(stamps[-1])
        time.sleep(SETTLE_S)
        levels = [(m.level_name, m.constraint_stamp.to_sec()) for m in self.since(w) if m.level != UNKNOWN]
        self.assertEqual(levels, [], "a level after the watchdog's lost, from the points of a frame before it")


if __name__ == "__main__":
    rostest.rosrun("softtrack", "tool_distance_stale", ToolDistanceStaleTest)
