#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: a fresh tool-distance node speaks at once (tool_distance_start.test).

With no constraint, no points and no tf at all, every configured tip gets UNKNOWN with the reason
at the node's ~rate, from the first second: a controller that connects hears why there is no
level instead of nothing.
"""
import collections
import threading
import time
import unittest

import rospy
import rostest

from softtrack.msg import ToolDistance
from softtrack.tool_distance import UNKNOWN

TOOLS = ("psm1_tool_tip", "psm2_tool_tip", "psm3_tool_tip")
RATE = 20.0
FIRST_S = 15.0  # the node's start-up (rospy, tf2, scipy) on a loaded 2-core machine
WINDOW_S = 3.0


class ToolDistanceStartTest(unittest.TestCase):
    def test_unknown_with_the_reason_from_the_start(self):
        rospy.init_node("tool_distance_start_test")
        lock = threading.Lock()
        got = []

        def on_distance(m):
            with lock:
                got.append((time.monotonic(), m))

        rospy.Subscriber("/softtrack/tool_distance", ToolDistance, on_distance, queue_size=200)
        deadline = time.monotonic() + FIRST_S
        while time.monotonic() < deadline and not got:
            time.sleep(0.02)
        self.assertTrue(got, f"no tool distance message within {FIRST_S} s of the start")
        t0 = time.monotonic()
        time.sleep(WINDOW_S)
        with lock:
            window = [m for w, m in got if w >= t0]
        per_tool = collections.Counter(m.tool_frame for m in window)
        rospy.loginfo("tool distance start: %s messages in %.1f s", dict(per_tool), WINDOW_S)
        for tool in TOOLS:
            self.assertGreaterEqual(per_tool[tool], 0.7 * RATE * WINDOW_S, f"{tool}: {per_tool[tool]} messages")
        self.assertTrue(all(m.level == UNKNOWN for m in window))
        self.assertTrue(all("no constraint points received yet" in m.reason for m in window),
                        {m.reason for m in window})


if __name__ == "__main__":
    rostest.rosrun("softtrack", "tool_distance_start", ToolDistanceStartTest)
