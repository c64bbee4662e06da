"""The bench, demo and soak drivers need the catkin workspace sourced: without it they say so in one
line, instead of a traceback after roslaunch has started."""

import os
import subprocess
import sys

import pytest


def without_workspace():
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONPATH", "ROS_PACKAGE_PATH", "CMAKE_PREFIX_PATH", "ROS_MASTER_URI")}
    return env


@pytest.mark.parametrize("argv", [["softtrack.drivers.replay", "bench"], ["softtrack.drivers.replay", "demo"],
                                  ["softtrack.drivers.soak", "--video-minutes", "0.1"]])
def test_driver_without_the_workspace_says_so_in_one_line(argv):
    r = subprocess.run([sys.executable, "-m", *argv], env=without_workspace(), capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "source build/catkin_ws/devel/setup.bash" in lines[0], r.stderr
    assert "Traceback" not in r.stderr and "roslaunch on" not in r.stdout + r.stderr
