#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: a headless rviz (Xvfb, Mesa) showing softtrack's rviz config during a bag replay.

Takes screenshots of the whole virtual screen with imagemagick's `import` once constraints flow,
and checks the layout of rviz/softtrack.rviz: the surgeon-overlay panel (top left) is not blank
and shows tissue, and the 3D view (right) shows the dense cloud's tissue colours."""
import os
import subprocess
import tempfile
import time
import unittest

import cv2
import numpy as np
import rospy
import rostest

from sensor_msgs.msg import PointCloud2

from softtrack.msg import ActiveConstraint
from softtrack.ros.xvfb import announced_display


def tissue_fraction(img):
    """Fraction of pixels with tissue colours (red clearly above green and blue)."""
    b, g, r = [img[:, :, i].astype(int) for i in range(3)]
    return float(np.mean((r > g + 25) & (r > b + 15) & (r > 60)))


class RvizScreenshotTest(unittest.TestCase):
    def test_screenshot(self):
        rospy.init_node("rviz_screenshot_test")
        display = announced_display()  # set by xvfb_display.py
        clouds = []  # the dense clouds published while the screenshots are taken: a failure says
        rospy.Subscriber("/jhu_daVinci/points2", PointCloud2, lambda m: clouds.append(m.header.stamp),
                         queue_size=1, buff_size=2 ** 25, tcp_nodelay=True)
        # a valid constraint, not the first message: the tracker says "waiting" before the bag plays
        # (16 s of it at this rate), and shots taken then see no cloud (CI, 13 Dec 2026)
        deadline = time.time() + 90.0
        while True:
            try:
                msg = rospy.wait_for_message("/softtrack/constraint", ActiveConstraint,
                                             timeout=max(1.0, deadline - time.time()))
            except rospy.ROSException:
                self.fail("no valid ActiveConstraint within 90 s")
            if msg.valid:
                break
        shot = os.path.join(tempfile.mkdtemp(), "rviz.png")
        best = None
        for _ in range(20):  # rviz needs a few seconds to draw the first cloud on llvmpipe
            time.sleep(2.0)
            subprocess.run(["import", "-display", display, "-window", "root", shot], check=True,
                           timeout=30)
            img = cv2.imread(shot)
            self.assertIsNotNone(img, "import wrote no image")
            h, w = img.shape[:2]
            panel = img[int(0.08 * h):int(0.30 * h), 0:int(0.20 * w)]  # "Surgeon overlay" dock
            view = img[int(0.08 * h):int(0.65 * h), int(0.25 * w):int(0.68 * w)]  # 3D view
            score = (float(panel.std()), tissue_fraction(panel), tissue_fraction(view))
            best = score if best is None or sum(score[1:]) > sum(best[1:]) else best
            if score[0] > 20 and score[1] > 0.2 and score[2] > 0.1:
                break
        rospy.loginfo("rviz screenshot: panel std %.1f, panel tissue %.2f, 3D view tissue %.2f (%s)",
                      best[0], best[1], best[2], shot)
        self.assertGreater(float(img.std()), 5.0, "the screen is blank")
        self.assertGreater(best[0], 20.0, "the overlay panel is blank")
        self.assertGreater(best[1], 0.2, "no tissue in the overlay panel")
        self.assertGreater(best[2], 0.1, f"no dense cloud in the 3D view ({len(clouds)} dense clouds "
                                         f"were published meanwhile)")


if __name__ == "__main__":
    rostest.rosrun("softtrack", "rviz_screenshot", RvizScreenshotTest)
