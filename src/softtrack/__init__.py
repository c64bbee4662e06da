"""softtrack: real-time tracking of a surgeon-drawn active constraint on soft tissue.

The tracker core (this package, except ``softtrack.ros``) is plain Python with numpy, OpenCV and
scikit; it imports nothing from ROS.  Start with :class:`softtrack.tracker.Tracker` (its phases and
their transitions), then ``softtrack.track`` (the per-frame step both modes share) and
``softtrack.reinit_worker`` (the realtime mode's background re-initialization).
"""

__version__ = "0.1.0"
