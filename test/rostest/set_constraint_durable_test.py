#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: a set_constraint answered success survives a crash right after the answer
(set_constraint_durable.test).

The test streams a still view of real tissue (a new noise pattern each frame, as a camera's) to the
tracker node, which runs with respawn on.  It defines AC A, then, again and again, switches to the
other polygon of A and B and SIGKILLs the node OFFSETS_MS after the answer.  The respawned node
restores the persisted definition and re-finds it; its first valid constraint must be the polygon
just answered, never the one before it: a controller would otherwise get the older AC as valid.
The answer times and how many frames were answered while a call was running are printed."""
import json
import os
import shutil
import signal
import threading
import time
import unittest

import cv2
import numpy as np
import rospy
import rostest
from cv_bridge import CvBridge
from geometry_msgs.msg import Point32
from sensor_msgs.msg import Image

from softtrack.geometry import polygon_jaccard
from softtrack.msg import ActiveConstraint
from softtrack.ros.graph import node_pid
from softtrack.srv import SetConstraint
from softtrack.synthetic import Motion, make_sequence

#: kill offsets after the answer (ms), each tried REPEATS times: the issue's 0-50 ms window
OFFSETS_MS = (0, 10, 20, 30, 40, 50)
REPEATS = 3
RATE = 15.0  # frames a second
#: a respawned node's first valid constraint: process start, warm-up, restore, re-initialization
VALID_AGAIN_S = 60.0
#: the two polygons do not overlap: a restored AC matches one with J > 0.8 and the other with 0
MATCH_J = 0.5


class StillCamera:
    """Publishes noisy frames of one view at RATE, from a thread; remembers each frame's stamp and
    wall-clock send time."""

    def __init__(self, frames):
        self.frames, self.bridge = frames, CvBridge()
        self.pub = rospy.Publisher("/camera/image_rect_color", Image, queue_size=2)
        self.lock, self.sent = threading.Lock(), []  # (wall time, stamp ns)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self):
        i = 0
        while not self.stop.is_set() and not rospy.is_shutdown():
            msg = self.bridge.cv2_to_imgmsg(self.frames[i % len(self.frames)], encoding="bgr8")
            msg.header.stamp = rospy.Time.now()
            msg.header.frame_id = "/left_frame"
            self.pub.publish(msg)
            with self.lock:
                self.sent.append((time.time(), msg.header.stamp.to_nsec()))
            i += 1
            time.sleep(1.0 / RATE)

    def sent_between(self, t0, t1):
        with self.lock:
            return [s for t, s in self.sent if t0 <= t <= t1]


class SetConstraintDurableTest(unittest.TestCase):
    def setUp(self):
        rospy.init_node("set_constraint_durable_test")
        seq = make_sequence(8, Motion(pan=(0.0, 0.0), rotation_deg=0.0, zoom=0.0))
        frames = [cv2.resize(f, (640, 360), interpolation=cv2.INTER_AREA) for f in seq.frames]
        a = seq.truth[0] * 0.5
        self.polygons = [a, a + [-190.0, -20.0]]  # A on the central tissue, B left of it
        self.lock, self.constraints = threading.Lock(), []  # (wall time, message)
        rospy.Subscriber("/softtrack/constraint", ActiveConstraint, self.on_constraint, queue_size=100)
        self.camera = StillCamera(frames)
        self.addCleanup(self.camera.stop.set)
        state_dir = rospy.get_param("/softtrack/state_dir")
        self.assertTrue(state_dir.startswith("/tmp/"), state_dir)
        self.addCleanup(shutil.rmtree, state_dir, True)
        self.state_file = os.path.join(state_dir, "softtrack.json")

    def on_constraint(self, msg):
        with self.lock:
            self.constraints.append((time.time(), msg))

    def first_valid_after(self, t0, timeout):
        deadline = time.time() + timeout
        while time.time() < deadline and not rospy.is_shutdown():
            with self.lock:
                valid = [m for t, m in self.constraints if t > t0 and m.valid]
            if valid:
                return valid[0]
            time.sleep(0.05)
        return None

    def answered_stamps(self):
        with self.lock:
            return {m.header.stamp.to_nsec() for _, m in self.constraints}

    def which(self, msg):
        """The index of the polygon ``msg`` shows (0 = A, 1 = B) and both Jaccard indices."""
        poly = np.array([[p.x, p.y] for p in msg.polygon])
        j = [polygon_jaccard(poly, p) for p in self.polygons]
        return int(np.argmax(j)), j

    def stored_polygon(self):
        try:
            with open(self.state_file) as f:
                return np.array(json.load(f)["polygon"])
        except (OSError, ValueError, KeyError):
            return None

    def define(self, index):
        setc = rospy.ServiceProxy("/softtrack/set_constraint", SetConstraint)
        t0 = time.time()
        answer = setc([Point32(float(x), float(y), 0.0) for x, y in self.polygons[index]], rospy.Time(0))
        return answer, t0, time.time()

    def test_a_kill_right_after_the_answer_never_restores_the_older_ac(self):
        rospy.wait_for_service("/softtrack/set_constraint", 90)
        deadline = time.time() + 90
        while not self.camera.sent_between(0, time.time()) or not (
                set(self.camera.sent_between(0, time.time())) & self.answered_stamps()):
            self.assertLess(time.time(), deadline, "the tracker node answers no frame")
            time.sleep(0.1)
        answer, _, t_reply = self.define(0)
        self.assertTrue(answer.success, answer.message)
        first = self.first_valid_after(t_reply, VALID_AGAIN_S)
        self.assertIsNotNone(first, "AC A never valid")
        self.assertEqual(self.which(first)[0], 0)
        # the starting point: A persisted (on the old code, in the background, some time later)
        deadline = time.time() + 30
        while self.stored_polygon() is None or np.abs(self.stored_polygon() - self.polygons[0]).max() > 1e-3:
            self.assertLess(time.time(), deadline, "AC A never persisted")
            time.sleep(0.1)

        current, outcomes, reply_ms, during = 0, [], [], [0, 0]
        for _ in range(REPEATS):
            for offset in OFFSETS_MS:
                target = 1 - current
                pid = node_pid("/softtrack", 60.0)
                self.assertIsNotNone(pid, "tracker node not registered")
                answer, t_call, t_reply = self.define(target)
                time.sleep(offset / 1000.0)
                os.kill(pid, signal.SIGKILL)
                self.assertTrue(answer.success, answer.message)
                reply_ms.append((t_reply - t_call) * 1000.0)
                # frames sent while the call ran (up to a frame period before its answer: the last
                # ones may still be in processing) and answered
                sent = self.camera.sent_between(t_call, t_reply - 1.0 / RATE)
                answered = self.answered_stamps()
                during[0] += len(sent)
                during[1] += sum(1 for s in sent if s in answered)
                deadline = time.time() + 60.0
                new_pid = pid
                while new_pid in (None, pid) and time.time() < deadline:
                    time.sleep(0.1)
                    new_pid = node_pid("/softtrack", 0.0)
                self.assertNotEqual(new_pid, pid, "the tracker node was not respawned")
                t_new = time.time()
                got = self.first_valid_after(t_new, VALID_AGAIN_S)
                self.assertIsNotNone(got, f"no valid constraint within {VALID_AGAIN_S} s of the respawn")
                restored, j = self.which(got)
                self.assertGreaterEqual(max(j), MATCH_J, f"restored AC matches neither polygon: {j}")
                outcomes.append((offset, restored == target, j[target], j[current]))
                rospy.loginfo("durable: killed %d ms after the answer (%.1f ms): %s restored (J %.2f new, "
                              "%.2f older)", offset, reply_ms[-1], "the answered AC" if restored == target
                              else "THE OLDER AC", j[target], j[current])
                current = restored
        older = [(o, round(jn, 2), round(jo, 2)) for o, ok, jn, jo in outcomes if not ok]
        rospy.loginfo("durable: %d kills, older AC restored %d times; answer ms median %.1f max %.1f; "
                      "frames answered while a call ran %d of %d", len(outcomes), len(older),
                      np.median(reply_ms), max(reply_ms), during[1], during[0])
        self.assertTrue(not older, f"the older AC was restored after a kill at these offsets (ms, J answered, "
                                f"J older): {older}")
        self.assertLess(np.abs(self.stored_polygon() - self.polygons[current]).max(), 1e-3)


if __name__ == "__main__":
    rostest.rosrun("softtrack", "set_constraint_durable", SetConstraintDurableTest)
