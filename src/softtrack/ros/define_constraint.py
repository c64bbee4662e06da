"""`rosrun softtrack define_constraint`: draw the active constraint on the latest frame.

Shows the newest image of ``image`` (the tracker's input) in a window (matplotlib with Tk, since
softtrack's OpenCV is headless); the user clicks the polygon's vertices free-hand (left button adds,
right button removes the last, Enter sends, `r` takes a fresh frame, Esc quits), and the tool calls
``/softtrack/set_constraint`` with the stamp of the frame it was drawn on.  The node's answer
(accepted, or why not) is shown in the window title and logged.
"""

from __future__ import annotations

import sys

import numpy as np

import rospy
from cv_bridge import CvBridge
from geometry_msgs.msg import Point32
from sensor_msgs.msg import Image

from softtrack.srv import SetConstraint


def polygon_request(points, stamp):
    """The SetConstraint request arguments for clicked ``points`` on the frame of ``stamp``."""
    return [Point32(float(x), float(y), 0.0) for x, y in points], stamp


class ClickTool:
    def __init__(self, topic, service, bridge):
        import matplotlib.pyplot as plt

        self.plt, self.topic, self.service, self.bridge = plt, topic, service, bridge
        self.points = []
        self.fig, self.ax = plt.subplots(figsize=(10, 6))
        self.fig.canvas.manager.set_window_title("softtrack: define the active constraint")
        self.fig.canvas.mpl_connect("button_press_event", self.on_click)
        self.fig.canvas.mpl_connect("key_press_event", self.on_key)
        self.new_frame()

    def new_frame(self):
        self.msg = rospy.wait_for_message(self.topic, Image, timeout=10.0)
        rgb = self.bridge.imgmsg_to_cv2(self.msg, "rgb8")
        self.points = []
        self.ax.clear()
        self.ax.imshow(rgb)
        self.ax.set_axis_off()
        self.line, = self.ax.plot([], [], "-o", color="lime", markersize=4)
        self.say("left click: add vertex · right click: undo · Enter: send · r: new frame · Esc: quit")

    def say(self, text):
        self.ax.set_title(text, fontsize=9)
        self.fig.canvas.draw_idle()

    def redraw(self):
        pts = self.points + self.points[:1] if len(self.points) > 2 else self.points
        self.line.set_data([p[0] for p in pts], [p[1] for p in pts])
        self.fig.canvas.draw_idle()

    def on_click(self, event):
        if event.inaxes is not self.ax or event.xdata is None:
            return
        if event.button == 1:
            self.points.append((event.xdata, event.ydata))
        elif event.button == 3 and self.points:
            self.points.pop()
        self.redraw()

    def on_key(self, event):
        if event.key == "escape":
            self.plt.close(self.fig)
        elif event.key == "r":
            self.new_frame()
        elif event.key == "enter":
            if len(self.points) < 3:
                self.say("a polygon needs at least 3 vertices")
                return
            try:
                rospy.wait_for_service(self.service, timeout=5.0)
                polygon, stamp = polygon_request(self.points, self.msg.header.stamp)
                answer = rospy.ServiceProxy(self.service, SetConstraint)(polygon, stamp)
            except (rospy.ROSException, rospy.ServiceException) as exc:
                self.say(f"service {self.service} unavailable: {exc}")
                rospy.logerr("define_constraint: %s", exc)
                return
            (rospy.loginfo if answer.success else rospy.logerr)("define_constraint: %s", answer.message)
            if not answer.success and "unknown stamp" in answer.message:
                self.new_frame()  # the tracker never had (or no longer has) this frame
                self.say("the tracker does not have that frame: here is a new one, draw again")
                return
            self.say(("sent: " if answer.success else "refused: ") + answer.message)


def main():
    rospy.init_node("define_constraint", anonymous=True)
    service = rospy.get_param("~service", "/softtrack/set_constraint")
    topic = rospy.resolve_name("image")
    try:
        import matplotlib

        matplotlib.use("TkAgg")
        import matplotlib.pyplot  # noqa: F401  (fails here without a display)
    except Exception as exc:
        rospy.logerr("define_constraint: cannot open a window (%s); is DISPLAY set?", exc)
        sys.exit(2)
    rospy.loginfo("define_constraint: waiting for an image on %s", topic)
    try:
        tool = ClickTool(topic, service, CvBridge())
    except rospy.ROSException:
        rospy.logerr("define_constraint: no image on %s", topic)
        sys.exit(2)
    tool.plt.show()
