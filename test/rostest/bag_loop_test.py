#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: the nodelets on a bag played with --loop and paused (bag_loop.test).

The test bag (4.8 s) loops at half rate under a simulated clock: at each loop the stamps and /clock
jump back 4.8 s. Checks that clouds come before and after a loop (stamps going back), that the dense
cloud reset its synchronizer for it, then pauses the player (rosbag's pause_playback service) for
4 s: no cloud while paused, /diagnostics still published (on wall time: the simulated clock stands
still), and clouds again after resuming; the nodelet manager the same process throughout.
"""
import threading
import time
import unittest

import rospy
import rostest
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import SetBool

from softtrack.ros.graph import node_pid

RIG = "/jhu_daVinci/"
MANAGER = RIG + "softtrack_manager"


class BagLoopTest(unittest.TestCase):
    def setUp(self):
        rospy.init_node("bag_loop_test")
        self.lock = threading.Lock()
        self.clouds = []  # (wall time of arrival, stamp in s)
        self.diagnostics = []  # (wall time, {key: value}) of the dense cloud's status
        rospy.Subscriber(RIG + "points2", PointCloud2, self.on_cloud, queue_size=2, buff_size=2 ** 25)
        rospy.Subscriber("/diagnostics", DiagnosticArray, self.on_diagnostics, queue_size=20)

    def on_cloud(self, msg):
        with self.lock:
            self.clouds.append((time.time(), msg.header.stamp.to_sec()))

    def on_diagnostics(self, msg):
        for status in msg.status:
            if status.name.endswith("dense cloud"):
                with self.lock:
                    self.diagnostics.append((time.time(), {kv.key: kv.value for kv in status.values}))

    def wait_for(self, condition, seconds):
        deadline = time.time() + seconds
        while time.time() < deadline and not rospy.is_shutdown():
            with self.lock:
                if condition():
                    return True
            time.sleep(0.1)
        with self.lock:
            return condition()

    def loop_index(self):
        """Index in self.clouds of the first cloud after a jump back of the stamps, or None."""
        for i in range(1, len(self.clouds)):
            if self.clouds[i][1] < self.clouds[i - 1][1] - 1.0:
                return i
        return None

    def test_loop_then_pause(self):
        self.assertTrue(self.wait_for(lambda: self.clouds, 60.0), "no cloud from the bag")
        pid = node_pid(MANAGER)
        self.assertIsNotNone(pid, "no PID for the nodelet manager")
        # A loop: 9.6 s of bag at half rate, then the stamps start again from the bag's start.
        self.assertTrue(self.wait_for(lambda: self.loop_index() is not None, 60.0), "no loop seen in the stamps")
        with self.lock:
            first_after = self.loop_index()
        self.assertTrue(self.wait_for(lambda: len(self.clouds) >= first_after + 5, 30.0),
                        "fewer than 5 clouds after the loop")
        with self.lock:
            after = [stamp for _, stamp in self.clouds[first_after:first_after + 5]]
        self.assertEqual(after, sorted(after), "clouds after the loop are not in stamp order")
        self.assertTrue(self.wait_for(lambda: self.diagnostics and int(
            self.diagnostics[-1][1].get("synchronizer resets (stamps went back)", 0)) >= 1, 10.0),
            "the loop was not counted as a synchronizer reset")

        # Pause: nothing comes, diagnostics still do; resume: clouds again.
        rospy.wait_for_service("/bag_player/pause_playback", 10.0)
        pause = rospy.ServiceProxy("/bag_player/pause_playback", SetBool)
        self.assertTrue(pause(True).success)
        time.sleep(1.0)  # the pairs already sent
        paused_at = time.time()
        time.sleep(4.0)
        with self.lock:
            clouds_paused = [c for c in self.clouds if c[0] > paused_at]
            diagnostics_paused = [d for d in self.diagnostics if d[0] > paused_at]
        self.assertTrue(pause(False).success)
        self.assertFalse(clouds_paused, "clouds came while the bag was paused")
        self.assertGreaterEqual(len(diagnostics_paused), 2, "diagnostics stopped while the bag was paused")
        resumed_at = time.time()
        self.assertTrue(self.wait_for(lambda: any(c[0] > resumed_at for c in self.clouds), 20.0),
                        "no cloud after the bag resumed")
        self.assertEqual(node_pid(MANAGER), pid, "the nodelet manager was restarted")
        with self.lock:
            d = self.diagnostics[-1][1]
        rospy.loginfo("bag loop: %d clouds; dense cloud: processed %s, dropped %s, synchronizer resets %s",
                      len(self.clouds), d.get("processed pairs"), d.get("dropped pairs"),
                      d.get("synchronizer resets (stamps went back)"))


if __name__ == "__main__":
    rostest.rosrun("softtrack", "bag_loop", BagLoopTest)
