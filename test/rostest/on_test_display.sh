#!/bin/sh
# launch-prefix for a window-opening node in a rostest: waits for the virtual display that
# xvfb_display.py announces in /test_display, then runs the node on it.
for _ in $(seq 150); do
  display=$(rosparam get /test_display 2>/dev/null) && break
  sleep 0.2
done
if [ -z "$display" ]; then
  echo "on_test_display.sh: no /test_display parameter after 30 s (is xvfb_display.py running?)" >&2
  exit 1
fi
DISPLAY=$display exec "$@"
