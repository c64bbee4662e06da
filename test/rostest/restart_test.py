#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: restarts with a persisted AC (restart.test).

dvrk.launch (respawn on) replays the exp2 bag in a loop.  The test defines the AC through
set_constraint on an early frame, waits for valid constraints, then
1. SIGKILLs the tracker node's own process (PID from the node's XML-RPC getPid): the tool distance
   must say UNKNOWN within WATCHDOG_S, the services must answer again within SERVICE_BACK_S, the
   new node must publish invalid constraints (re-initialization) until it re-finds the AC, and then
   valid ones that match the ground truth, without any further set_constraint call;
2. SIGKILLs the nodelet manager: the tracker's watchdog must mark the constraint lost within
   LOST_S and the tool distance say UNKNOWN within WATCHDOG_S; points2 and constraint_points must
   resume within CLOUD_BACK_S (the nodelet loaders notice the dead manager by their bond's 4 s
   heartbeat timeout, exit, are respawned and load into the respawned manager), valid constraints
   after.
Every interval is measured on the wall clock and printed."""
import os
import shutil
import signal
import threading
import time
import unittest

import numpy as np
import rospy
import rostest
from geometry_msgs.msg import Point32, PolygonStamped
from sensor_msgs.msg import PointCloud2

from softtrack.geometry import polygon_jaccard
from softtrack.msg import ActiveConstraint, ToolDistance
from softtrack.ros.graph import node_pid
from softtrack.srv import SetConstraint
from softtrack.tool_distance import UNKNOWN

#: the issue's figure for the services of a restarted tracker node (process start to service)
SERVICE_BACK_S = 5.0
#: UNKNOWN / invalid after the constraint stops: the watchdogs' 2-2.5 frame periods (0.3 s at the
#: bag's 7.5 Hz here) plus delivery on a loaded 2-core machine
WATCHDOG_S = 1.0
#: the tracker's own "lost" after its input stops: 2.5 of its processed-frame periods (under load
#: ~0.3-0.4 s here, some frames dropped) after the last image, plus delivery
LOST_S = 2.0
#: points2 after the manager is killed: bond timeout (4 s) + respawn + nodelet load, loaded machine
CLOUD_BACK_S = 30.0
#: a re-found AC after a restart: re-initialization on this bag, loaded machine
VALID_AGAIN_S = 90.0
#: frames early in the bag, before the instrument comes near the AC: where the AC is drawn
EARLY_S = 1.0


class Streams:
    """Every message of the watched topics with its wall-clock arrival time."""

    def __init__(self):
        self.lock = threading.Lock()
        self.constraints, self.distances, self.points2, self.cpoints = [], [], [], []
        self.gt = {}
        rospy.Subscriber("/softtrack/constraint", ActiveConstraint, self.add, self.constraints, queue_size=100)
        rospy.Subscriber("/softtrack/tool_distance", ToolDistance, self.add, self.distances, queue_size=100)
        # arrival only: no need to deserialize megabytes of cloud
        rospy.Subscriber("/jhu_daVinci/points2", rospy.AnyMsg, lambda m: self.add(None, self.points2),
                         queue_size=2, buff_size=2 ** 24)
        rospy.Subscriber("/softtrack/constraint_points", PointCloud2, self.add, self.cpoints,
                         queue_size=5, buff_size=2 ** 24)
        rospy.Subscriber("/softtrack_gt/polygon", PolygonStamped, self.on_gt, queue_size=50)

    def add(self, msg, where):
        with self.lock:
            where.append((time.time(), msg))

    def on_gt(self, msg):
        with self.lock:
            self.gt[msg.header.stamp.to_nsec()] = np.array([[p.x, p.y] for p in msg.polygon.points])

    def since(self, where, t0, t1=float("inf")):
        with self.lock:
            return [(t, m) for t, m in where if t0 <= t < t1]

    def wait(self, what, timeout, poll=0.05):
        deadline = time.time() + timeout
        while time.time() < deadline and not rospy.is_shutdown():
            found = what()
            if found:
                return found
            time.sleep(poll)
        return None


class RestartTest(unittest.TestCase):
    def setUp(self):
        rospy.init_node("restart_test")
        state_dir = rospy.get_param("/softtrack/state_dir")
        self.assertTrue(state_dir.startswith("/tmp/"), state_dir)
        self.addCleanup(shutil.rmtree, state_dir, True)
        self.state_file = os.path.join(state_dir, "softtrack.json")
        self.s = Streams()

    def jaccards(self, constraints):
        out = []
        for _, m in constraints:
            truth = self.s.gt.get(m.header.stamp.to_nsec())
            if m.valid and truth is not None and len(truth) >= 3:
                poly = np.array([[p.x, p.y] for p in m.polygon]) * (1280.0 / m.image_width)
                out.append(polygon_jaccard(poly, truth))
        return out

    def check_unknown_while_down(self, t_down, t_back, what):
        """Tool distance UNKNOWN within WATCHDOG_S of t_down and nothing else from then until t_back;
        the seconds from t_down to that first UNKNOWN.  (A restarted tracker may re-find the AC in
        less than WATCHDOG_S, so the level at t_down + WATCHDOG_S may rightly be OK again.)"""
        first = [t for t, m in self.s.since(self.s.distances, t_down)
                 if m.tool_frame == "psm1_tool_tip" and m.level == UNKNOWN]
        self.assertTrue(first, f"{what}: psm1 never UNKNOWN")
        self.assertLessEqual(first[0] - t_down, WATCHDOG_S, f"{what}: psm1 not UNKNOWN {WATCHDOG_S} s after")
        # (t_back: the test's arrival of the first valid constraint; the tool distance's messages
        # come on another connection and may be a few ms ahead of or behind it)
        self.assertLess(first[0], t_back + 0.3, f"{what}: psm1 UNKNOWN only after the AC was valid again")
        later = [m for _, m in self.s.since(self.s.distances, first[0], t_back - 0.3) if m.level != UNKNOWN]
        self.assertFalse(later, f"{what}: {later[0].level_name if later else ''} said while down")
        return first[0] - t_down

    def test_restarts_restore_the_ac(self):
        s = self.s
        rospy.wait_for_service("/softtrack/set_constraint", 90)
        tool_distance_pid = node_pid("/softtrack_tool_distance", 60.0)
        setc = rospy.ServiceProxy("/softtrack/set_constraint", SetConstraint)

        # the surgeon draws the AC (the true polygon at the tracker's half resolution) on an early
        # frame the tracker has seen
        start = None
        answer = None
        deadline = time.time() + 90
        while time.time() < deadline:
            with s.lock:
                gt = dict(s.gt)
            if gt:
                start = min(gt) if start is None else min(start, min(gt))
                early = [k for k in gt if k - start < EARLY_S * 1e9 and len(gt[k]) >= 3]
                if early and max(gt) - max(early) < 0.5e9:  # drawn on a frame that just came
                    stamp = max(early)
                    answer = setc([Point32(x / 2, y / 2, 0) for x, y in gt[stamp]], rospy.Time(0, stamp))
                    if answer.success:
                        break
            time.sleep(0.2)
        self.assertTrue(answer is not None and answer.success, answer)
        t_defined = time.time()
        self.assertTrue(s.wait(lambda: len([m for _, m in s.since(s.constraints, t_defined) if m.valid]) >= 5, 60),
                        "no valid constraints after set_constraint")
        self.assertTrue(s.wait(lambda: os.path.exists(self.state_file), 10), "AC definition not persisted")
        jac = self.jaccards(s.since(s.constraints, t_defined))
        self.assertGreaterEqual(np.mean(jac), 0.7, f"defined AC: mean Jaccard {np.mean(jac):.3f}")

        # 1. the tracker node dies
        old_pid = node_pid("/softtrack", 60.0)
        t_kill = time.time()
        os.kill(old_pid, signal.SIGKILL)
        t_service = None
        while time.time() < t_kill + 60 and t_service is None:
            try:
                answer = rospy.ServiceProxy("/softtrack/set_constraint", SetConstraint)(
                    [Point32(1, 1, 0), Point32(2, 2, 0)], rospy.Time(0))
                t_service = time.time()
            except (rospy.ServiceException, rospy.ROSException, OSError):
                time.sleep(0.05)
        self.assertIsNotNone(t_service, "set_constraint did not come back")
        self.assertFalse(answer.success)  # a 2-vertex polygon: refused, and nothing defined
        new_pid = node_pid("/softtrack", 60.0)
        self.assertNotEqual(new_pid, old_pid)
        valid_again = s.wait(lambda: [t for t, m in s.since(s.constraints, t_kill + 0.5) if m.valid], VALID_AGAIN_S)
        self.assertTrue(valid_again, f"no valid constraint within {VALID_AGAIN_S} s of the restart")
        t_valid = valid_again[0]
        before = [m for _, m in s.since(s.constraints, t_kill + 0.5, t_valid)]
        self.assertTrue(before, "the restarted node published nothing before its first valid AC")
        self.assertIn("reinit", [m.phase for m in before], "the persisted AC was not re-initialized")
        unknown_after = self.check_unknown_while_down(t_kill, t_valid, "tracker killed")
        time.sleep(10.0)
        after = s.since(s.constraints, t_valid)
        jac = self.jaccards(after)
        self.assertGreaterEqual(len(jac), 5, "too few valid constraints after the restart")
        self.assertGreaterEqual(np.mean(jac), 0.7, f"restored AC: mean Jaccard {np.mean(jac):.3f}")
        rospy.loginfo("restart: tracker killed: tool distance UNKNOWN after %.2f s, service back after "
                      "%.2f s, valid AC after %.2f s (%d invalid constraints before; phases %s), mean "
                      "Jaccard after %.3f", unknown_after, t_service - t_kill, t_valid - t_kill, len(before),
                      sorted(set(m.phase for m in before)), np.mean(jac))
        self.assertLessEqual(t_service - t_kill, SERVICE_BACK_S, "set_constraint back too late")

        # 2. the nodelet manager dies: no rectified image, no cloud
        t_kill = time.time()
        os.kill(node_pid("/jhu_daVinci/softtrack_manager", 60.0), signal.SIGKILL)
        lost = s.wait(lambda: [t for t, m in s.since(s.constraints, t_kill + 0.2) if m.phase == "lost"], 10)
        self.assertTrue(lost, "the tracker's watchdog did not mark the constraint lost")
        back = s.wait(lambda: s.since(s.points2, t_kill + 2.0), CLOUD_BACK_S, poll=0.2)
        self.assertTrue(back, f"points2 did not resume within {CLOUD_BACK_S} s")
        cback = s.wait(lambda: s.since(s.cpoints, back[0][0]), 20)
        self.assertTrue(cback, "constraint_points did not resume")
        # the first valid constraint after the watchdog's "lost" (not after this test's own receipt of
        # points2: 5 MB clouds reach a Python test late on a loaded machine, and the tracker, which
        # needs only the rectified image, may be back before that)
        valid_again = s.wait(lambda: [t for t, m in s.since(s.constraints, lost[0]) if m.valid], VALID_AGAIN_S)
        self.assertTrue(valid_again, "no valid constraint after the manager came back")
        t_valid = valid_again[0]
        unknown_after = self.check_unknown_while_down(t_kill, t_valid, "manager killed")
        rospy.loginfo("restart: manager killed: constraint lost after %.2f s, tool distance UNKNOWN after "
                      "%.2f s, points2 back after %.2f s, constraint_points after %.2f s, valid AC after %.2f s",
                      lost[0] - t_kill, unknown_after, back[0][0] - t_kill, cback[0][0] - t_kill, t_valid - t_kill)
        self.assertLessEqual(lost[0] - t_kill, LOST_S)

        # nothing else died, and the restarted tracker was not restarted again
        self.assertEqual(node_pid("/softtrack_tool_distance", 60.0), tool_distance_pid)
        self.assertEqual(node_pid("/softtrack", 60.0), new_pid)


if __name__ == "__main__":
    rostest.rosrun("softtrack", "restart", RestartTest)
