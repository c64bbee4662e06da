"""When the tracker node's processing thread should leave its re-initialization worker some time.

The realtime tracker re-initializes in a worker thread at a lower priority (``worker_nice``) in the
same process. At 25 Hz the processing thread idles between frames and the worker has the rest of a
core. Under sustained overload the processing thread never idles (a newer frame always waits), the
worker got about a tenth of a core, and the AC was re-found seconds late or not at all
(docs/performance.md, ninth round). So while the worker runs and frames keep being dropped, the
processing thread waits a multiple of its last frame's time before the next frame. No ROS here:
the node feeds it its mailbox's drop counter.
"""

from __future__ import annotations

from collections import deque


class ReinitPacing:
    """``factor`` x the last frame's time (at most ``max_wait`` s) while the worker re-initializes
    and a frame was dropped before at least ``drops`` of the last ``window`` processed ones (input
    at 1.4x the processing rate or more with the defaults). A slow frame now and then is not
    overload: a wait after it would only delay the next one. ``factor`` 0 = never wait."""

    def __init__(self, factor: float = 1.0, window: int = 25, drops: int = 10, max_wait: float = 0.1):
        if factor < 0 or window < 1 or not 1 <= drops <= window or max_wait < 0:
            raise ValueError("need factor >= 0, window >= 1, 1 <= drops <= window and max_wait >= 0")
        self.factor, self.drops, self.max_wait = factor, drops, max_wait
        self._dropped_before = deque(maxlen=window)
        self._dropped_total = 0
        self.waits = 0  #: how many times it asked for a wait (for diagnostics)

    def frame_taken(self, dropped_total: int) -> None:
        """A frame was taken for processing; ``dropped_total`` is the mailbox's drop count now."""
        self._dropped_before.append(dropped_total > self._dropped_total)
        self._dropped_total = dropped_total

    @property
    def overloaded(self) -> bool:
        return sum(self._dropped_before) >= self.drops

    def wait_after(self, frame_seconds: float, reinit_running: bool) -> float:
        """Seconds to wait after a frame that took ``frame_seconds`` (0 = take the next at once)."""
        if self.factor <= 0 or not reinit_running or not self.overloaded:
            return 0.0
        self.waits += 1
        return min(self.max_wait, self.factor * max(0.0, frame_seconds))
