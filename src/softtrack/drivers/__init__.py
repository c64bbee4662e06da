"""Drivers of the whole ROS pipeline, for benchmarks and long tests, not part of it: they start
``dvrk.launch`` themselves, feed it and score what comes out.

* :mod:`.replay`: ``make demo`` (a simulator bag through dvrk.launch and rviz, scored) and
  ``make bench-pipeline`` (end-to-end latency);
* :mod:`.soak`: ``make soak``, ``overload.test`` and ``soak_short.test`` (hours of video with faults
  injected, at up to several times the camera rate).
"""
