"""Synthetic stereo endoscopy scenes with ground truth (``softtrack simulate``).

A deformable, textured tissue surface seen by a calibrated, rectified stereo endoscope with a light
at its tip, with camera motion, breathing, heartbeat, an instrument that indents, grasps and
occludes, smoke, exposure changes, motion blur and sensor noise.  See docs/simulator.md.
"""

from .scenarios import SCENARIOS  # noqa: F401
