#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: `rosrun softtrack define_constraint` on a virtual display, clicked with xdotool.

Frames of real tissue stream to the tracker node (no AC defined); the tool opens its window on the
latest frame; four clicks around the window's centre and Enter send the polygon; the tracker must
then publish a valid ActiveConstraint with those four vertices, in the middle of the image."""
import os
import subprocess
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
from softtrack.ros.xvfb import announced_display
from softtrack.synthetic import make_sequence


def xdotool(display, *args):
    env = dict(os.environ, DISPLAY=display)
    return subprocess.run(["xdotool", *args], env=env, capture_output=True, text=True, timeout=20)


class DefineConstraintTest(unittest.TestCase):
    def test_click_a_polygon(self):
        rospy.init_node("define_constraint_test")
        display = announced_display()  # set by xvfb_display.py
        frames = [cv2.resize(f, (640, 360), interpolation=cv2.INTER_AREA) for f in make_sequence(20).frames]
        pub = rospy.Publisher("/camera/image_rect_color", Image, queue_size=2)
        bridge, stop = CvBridge(), threading.Event()
        valid = []
        rospy.Subscriber("/softtrack/constraint", ActiveConstraint,
                         lambda m: valid.append(m) if m.valid else None, queue_size=50)

        def stream():
            i = 0
            while not stop.is_set() and not rospy.is_shutdown():
                msg = bridge.cv2_to_imgmsg(frames[i % len(frames)], "bgr8")
                msg.header.stamp, msg.header.frame_id = rospy.Time.now(), "left_frame"
                pub.publish(msg)
                i += 1
                time.sleep(0.1)

        threading.Thread(target=stream, daemon=True).start()
        # the tool must show a frame the tracker node has seen: start it once the node listens
        deadline = time.time() + 30
        while pub.get_num_connections() < 1 and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(1.0)
        env = dict(os.environ, DISPLAY=display, PYTHONUNBUFFERED="1")  # its log, should it fail
        tool = subprocess.Popen(["rosrun", "softtrack", "define_constraint", "image:=/camera/image_rect_color"],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            window = ""
            deadline = time.time() + 40
            while time.time() < deadline and not window:
                time.sleep(1.0)
                window = xdotool(display, "search", "--name", "define the active constraint").stdout.split()
                window = window[0] if window else ""
            self.assertTrue(window, "the tool's window never appeared")
            geo = dict(l.split("=") for l in xdotool(display, "getwindowgeometry", "--shell", window).stdout.split())
            x0, y0, w, h = (int(geo[k]) for k in ("X", "Y", "WIDTH", "HEIGHT"))
            cx, cy = x0 + w // 2, y0 + h // 2
            # a loaded machine may still be drawing the window: try the whole drawing up to 4 times
            for attempt in range(4):
                time.sleep(2.0 + attempt)
                xdotool(display, "mousemove", str(cx), str(cy))
                for _ in range(6):  # clear what an earlier attempt left
                    xdotool(display, "click", "3")
                    time.sleep(0.1)
                for dx, dy in ((-60, -40), (60, -40), (70, 40), (-50, 45)):
                    xdotool(display, "mousemove", str(cx + dx), str(cy + dy), "click", "1")
                    time.sleep(0.3)
                # a real key press (XTEST) to the focused window: Tk ignores synthetic (--window) events
                xdotool(display, "windowfocus", "--sync", window)
                xdotool(display, "key", "Return")
                deadline = time.time() + 10
                while time.time() < deadline and not valid:
                    time.sleep(0.5)
                if valid:
                    break
        finally:
            stop.set()
            tool.terminate()
            try:
                out = tool.communicate(timeout=10)[0]
            except subprocess.TimeoutExpired:
                tool.kill()
                out = tool.communicate()[0]
        self.assertTrue(valid, "no valid ActiveConstraint after the clicks; tool said:\n" + out[-2000:])
        poly = np.array([[p.x, p.y] for p in valid[0].polygon], np.float32)
        # the tracker publishes the AC with its edges split (so that they can bend with the tissue):
        # the four clicked corners are what is left once the points along straight edges are dropped
        corners = cv2.approxPolyDP(poly.reshape(-1, 1, 2), 2.0, True).reshape(-1, 2)
        self.assertEqual(len(corners), 4, f"{len(poly)} vertices, {len(corners)} corners")
        centre = poly.mean(axis=0)
        self.assertTrue(160 < centre[0] < 480 and 90 < centre[1] < 270, f"polygon centre {centre}")


if __name__ == "__main__":
    rostest.rosrun("softtrack", "define_constraint", DefineConstraintTest)
