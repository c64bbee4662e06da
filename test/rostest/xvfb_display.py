#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest node: a virtual display for tests that open windows (rviz, the define_constraint tool).

Starts Xvfb on a display number the server picks itself (softtrack.ros.xvfb), so a second test run
or a server left on the machine cannot collide with it, and sets the global parameter
``/test_display`` (e.g. ":3") for the test and for clients started through
``on_test_display.sh``. The server stops with this node."""
import time

import rospy

from softtrack.ros.xvfb import start_xvfb, stop_xvfb


def main():
    rospy.init_node("xvfb")
    try:
        proc, display = start_xvfb()
    except RuntimeError as e:
        rospy.logfatal("%s", e)
        raise SystemExit(1)
    rospy.on_shutdown(lambda: stop_xvfb(proc))
    rospy.set_param("/test_display", display)
    rospy.loginfo("virtual display %s (Xvfb pid %d)", display, proc.pid)
    while not rospy.is_shutdown() and proc.poll() is None:
        time.sleep(0.5)  # wall time: under use_sim_time a stopped bag would stop rospy.sleep
    if proc.poll() is not None and not rospy.is_shutdown():
        rospy.logfatal("Xvfb on %s exited with %s", display, proc.returncode)
        raise SystemExit(1)


if __name__ == "__main__":
    main()
