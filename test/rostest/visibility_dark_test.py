#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest (visibility_dark.test): a real in-vivo frame under a known motion, published as the
rectified left image at 10 Hz to two tracker nodes (realtime and thesis), with frames 30-47 darkened
to near black (4 %), as the bag of issue 18 whose 17-18 such frames kept valid=true. No constraint
of a dark frame is valid; the AC is valid before them and again after."""
import threading
import time
import unittest

import cv2
import numpy as np
import rospy
import rostest
from cv_bridge import CvBridge
from sensor_msgs.msg import Image

from softtrack.msg import ActiveConstraint
from softtrack.synthetic import Motion, make_sequence

RATE = 10.0  # frames a second: two nodes share the two cores with the test
HIDDEN = range(30, 48)  # 18 frames
NODES = ("/softtrack", "/softtrack_thesis")


class VisibilityDarkTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rospy.init_node("visibility_dark_test")
        full = make_sequence(75, Motion(pan=(1.5, 0.8)))
        frames = [cv2.resize(f, (640, 360), interpolation=cv2.INTER_AREA) for f in full.frames]
        cls.frames = [(f * 0.04).astype(np.uint8) if i in HIDDEN else f for i, f in enumerate(frames)]
        cls.bridge = CvBridge()
        cls.lock = threading.Lock()
        cls.received = {node: {} for node in NODES}  # stamp (ns) -> ActiveConstraint
        cls.pub = rospy.Publisher("/camera/image_rect_color", Image, queue_size=5)
        for node in NODES:
            rospy.Subscriber(node + "/constraint", ActiveConstraint, cls.keeper(node), queue_size=100)
        # each node subscribes once it has warmed up
        deadline = time.time() + 60
        while cls.pub.get_num_connections() < len(NODES) and time.time() < deadline:
            time.sleep(0.1)

    @classmethod
    def keeper(cls, node):
        def keep(msg):
            with cls.lock:
                cls.received[node][msg.header.stamp.to_nsec()] = msg
        return keep

    def test_no_valid_constraint_on_frames_that_show_nothing(self):
        self.assertEqual(self.pub.get_num_connections(), len(NODES), "the tracker nodes did not subscribe")
        rate = rospy.Rate(RATE)
        sent = []
        for i, frame in enumerate(self.frames):
            msg = self.bridge.cv2_to_imgmsg(frame, encoding="bgr8")
            msg.header.stamp, msg.header.frame_id = rospy.Time.now(), "left_frame"
            self.pub.publish(msg)
            sent.append((i, msg.header.stamp.to_nsec()))
            rate.sleep()
        time.sleep(2.0)
        failures = []
        for node in NODES:
            with self.lock:
                got = {i: self.received[node].get(s) for i, s in sent}
            valid = [i for i, m in got.items() if m is not None and m.valid]
            answered_hidden = [i for i in HIDDEN if got[i] is not None]
            valid_hidden = [i for i in HIDDEN if i in valid]
            rospy.loginfo("visibility_dark %s: valid on %d of %d frames; dark frames answered %d, valid %s",
                          node, len(valid), len(sent), len(answered_hidden), valid_hidden)
            if valid_hidden:
                failures.append("%s: valid=true on dark frames %s" % (node, valid_hidden))
            if not answered_hidden:
                failures.append("%s: no constraint at all for the dark frames" % node)
            if not [i for i in valid if i < HIDDEN[0]]:
                failures.append("%s: never valid before the dark frames" % node)
            if not [i for i in valid if i > HIDDEN[-1]]:
                failures.append("%s: never valid again after the dark frames" % node)
        self.assertFalse(failures, "\n".join(failures))


if __name__ == "__main__":
    rostest.rosrun("softtrack", "visibility_dark", VisibilityDarkTest)
