#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: time jumps back and a paused bag (time_jump.test).

dvrk.launch replays the exp2 bag with --loop (at every loop ROS time and the image stamps jump back
4.8 s) and the AC from ~initial_polygon.  The test watches two loops, then pauses the bag for
PAUSE_S through rosbag play's pause_playback service and resumes it.  It checks:
- after each jump the tracker re-initializes (the first constraint after the cut is "reinit", not
  tracked across it) and claims a valid AC again within MAX_FRAMES_AFTER_JUMP frames;
- no tool distance level is computed from a tip pose and a constraint of different timelines;
- during the pause the constraint is "lost" within LOST_S and the tool distance UNKNOWN within
  WATCHDOG_S (wall clock: ROS time stands still), with no valid constraint and no OK/WARN/STOP
  until resumed;
  valid again within VALID_AGAIN_S of resuming;
- the tracker's diagnostics keep coming (also during the pause) and count the jumps;
- no node died (the same PIDs throughout) and /rosout has at most MAX_TF_WARNINGS TF_OLD_DATA /
  TF_REPEATED_DATA warnings (tf2's listener clears its buffer on the jump).
Figures are printed."""
import threading
import time
import unittest

import rospy
import rostest
from diagnostic_msgs.msg import DiagnosticArray
from rosgraph_msgs.msg import Log
from std_srvs.srv import SetBool

from softtrack.msg import ActiveConstraint, ToolDistance
from softtrack.ros.graph import node_pid
from softtrack.tool_distance import UNKNOWN

#: frames (constraints of images) from a jump to the next valid AC: a re-initialization from the
#: model buffer, on a loaded 2-core machine (the bag's 120 frames are one loop)
MAX_FRAMES_AFTER_JUMP = 40
#: the watchdogs' 2-2.5 frame periods (0.3 s at the bag's 7.5 Hz here) plus delivery, loaded machine
WATCHDOG_S = 1.0
#: the tracker's own "lost" after its input stops: 2.5 of its processed-frame periods (under load
#: ~0.3-0.4 s here, some frames dropped) after the last image, plus delivery
LOST_S = 2.0
PAUSE_S = 5.0
VALID_AGAIN_S = 60.0
MAX_TF_WARNINGS = 5
NODES = ("/softtrack", "/softtrack_tool_distance", "/jhu_daVinci/softtrack_manager", "/bag_player")


class TimeJumpTest(unittest.TestCase):
    def setUp(self):
        rospy.init_node("time_jump_test")
        self.lock = threading.Lock()
        self.constraints, self.distances, self.diagnostics, self.logs = [], [], [], []
        rospy.Subscriber("/softtrack/constraint", ActiveConstraint, self.add, self.constraints, queue_size=100)
        rospy.Subscriber("/softtrack/tool_distance", ToolDistance, self.add, self.distances, queue_size=100)
        rospy.Subscriber("/diagnostics", DiagnosticArray, self.on_diagnostics, queue_size=20)
        rospy.Subscriber("/rosout", Log, self.add, self.logs, queue_size=200)

    def add(self, msg, where):
        with self.lock:
            where.append((time.time(), msg))

    def on_diagnostics(self, msg):
        for st in msg.status:
            if st.name.endswith("softtrack: tracker"):
                self.add({kv.key: kv.value for kv in st.values}, self.diagnostics)

    def since(self, where, t0, t1=float("inf")):
        with self.lock:
            return [(t, m) for t, m in where if t0 <= t < t1]

    def wait(self, what, timeout):
        deadline = time.time() + timeout
        while time.time() < deadline and not rospy.is_shutdown():
            found = what()
            if found:
                return found
            time.sleep(0.05)
        return None

    def frames(self, t0=0.0):
        """The constraints of images (not the watchdog's), in arrival order."""
        return [(t, m) for t, m in self.since(self.constraints, t0) if m.phase != "lost"]

    def jumps(self):
        """Indices into frames() where the stamp went back."""
        f = self.frames()
        return [i for i in range(1, len(f)) if f[i][1].header.stamp < f[i - 1][1].header.stamp]

    def test_loops_and_a_pause(self):
        self.assertTrue(self.wait(lambda: sum(m.valid for _, m in self.frames()) >= 5, 120), "no valid AC")
        pids = {n: node_pid(n, 60.0) for n in NODES}

        # two loops of the bag, each followed by a valid AC again
        def two_jumps_then_valid():
            j = self.jumps()
            return len(j) >= 2 and any(m.valid for _, m in self.frames()[j[1]:])
        self.assertTrue(self.wait(two_jumps_then_valid, 150), f"jumps seen {len(self.jumps())}")
        f = self.frames()
        after_jump = []
        for j in self.jumps():
            self.assertFalse(f[j][1].valid, "AC claimed on the first frame after a jump back")
            self.assertEqual(f[j][1].phase, "reinit", "the first frame after the jump was not a re-initialization")
            n = next((k for k in range(j, len(f)) if f[k][1].valid), None)
            if n is not None:
                after_jump.append(n - j)
        rospy.loginfo("time jump: frames from a jump to a valid AC: %s", after_jump)
        self.assertLessEqual(max(after_jump), MAX_FRAMES_AFTER_JUMP)

        # the pause: ROS time stops
        rospy.wait_for_service("/bag_player/pause_playback", 10)
        pause = rospy.ServiceProxy("/bag_player/pause_playback", SetBool)
        self.assertTrue(pause(True).success)
        t_pause = time.time()
        time.sleep(PAUSE_S)
        t_resume = time.time()
        self.assertTrue(pause(False).success)
        valid = self.wait(lambda: [t for t, m in self.since(self.constraints, t_resume) if m.valid], VALID_AGAIN_S)
        self.assertTrue(valid, f"no valid AC within {VALID_AGAIN_S} s of resuming")
        lost = [t for t, m in self.since(self.constraints, t_pause, t_resume) if m.phase == "lost"]
        self.assertTrue(lost, "no 'lost' constraint during the pause")
        self.assertLessEqual(lost[0] - t_pause, LOST_S)
        self.assertFalse([m for _, m in self.since(self.constraints, t_pause + LOST_S, t_resume) if m.valid],
                         "valid constraint during the pause")
        tip = [(t, m) for t, m in self.since(self.distances, 0, t_pause + WATCHDOG_S) if m.tool_frame == "psm1_tool_tip"]
        self.assertTrue(tip and tip[-1][1].level == UNKNOWN, "psm1 not UNKNOWN during the pause")
        first_unknown = next((t for t, m in self.since(self.distances, t_pause)
                              if m.tool_frame == "psm1_tool_tip" and m.level == UNKNOWN), float("nan"))
        self.assertFalse([m for _, m in self.since(self.distances, t_pause + WATCHDOG_S, t_resume)
                          if m.level != UNKNOWN], "a level other than UNKNOWN during the pause")
        during = self.since(self.diagnostics, t_pause + 1.5, t_resume)
        self.assertTrue(during, "no tracker diagnostics during the pause")
        rospy.loginfo("time jump: pause: constraint lost after %.2f s, psm1 UNKNOWN after %.2f s; valid AC "
                      "%.2f s after resuming", lost[0] - t_pause, first_unknown - t_pause, valid[0] - t_resume)

        time.sleep(3.0)
        # diagnostics still come (a rospy.Timer would have ended at the first jump) and count the jumps
        diag = self.since(self.diagnostics, time.time() - 3.0)
        self.assertTrue(diag, "tracker diagnostics stopped")
        self.assertGreaterEqual(int(diag[-1][1]["time_jump"]), 2, diag[-1][1])
        # levels only from a tip pose and a constraint of one timeline
        mixed = [m for _, m in self.since(self.distances, 0) if m.level != UNKNOWN
                 and abs((m.header.stamp - m.constraint_stamp).to_sec()) > 1.0]
        self.assertFalse(mixed, f"{len(mixed)} levels from a pose and a constraint seconds apart")
        after = [m for _, m in self.since(self.distances, t_resume) if m.tool_frame == "psm1_tool_tip"]
        self.assertTrue([m for m in after if m.level != UNKNOWN],
                        "psm1 never measured after the jumps and pause; its reasons: "
                        + "; ".join(sorted({m.reason for m in after}))[:600])
        logs = [m for _, m in self.since(self.logs, 0)]
        tf_warnings = [m for m in logs if "TF_OLD_DATA" in m.msg or "TF_REPEATED_DATA" in m.msg]
        cleared = [m for m in logs if "Clearing TF buffer" in m.msg]
        errors = [f"{m.name}: {m.msg}" for m in logs if m.level >= Log.ERROR and m.name.startswith("/softtrack")]
        rospy.loginfo("time jump: %d TF_OLD_DATA/TF_REPEATED_DATA warnings, %d tf buffer clears, errors of "
                      "softtrack's nodes: %s", len(tf_warnings), len(cleared), errors[:5])
        self.assertLessEqual(len(tf_warnings), MAX_TF_WARNINGS)
        self.assertEqual({n: node_pid(n, 5.0) for n in NODES}, pids, "a node died or was restarted")


if __name__ == "__main__":
    rostest.rosrun("softtrack", "time_jump", TimeJumpTest)
