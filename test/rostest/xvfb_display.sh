#!/bin/sh
# A virtual display for rostests that open windows (rviz): `Xvfb DISPLAY`, stopped with the launch.
exec Xvfb "$1" -screen 0 1600x1000x24 -nolisten tcp
