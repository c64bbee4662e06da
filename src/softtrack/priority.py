"""Lowering the CPU priority of one thread, for background work beside a frame's processing."""

from __future__ import annotations

import os
import threading


def lower_current_thread(nice: int) -> bool:
    """Sets the calling thread's nice value to ``nice`` (clamped to 0..19); True when it took.

    On Linux a thread's nice value is its own (``threading.get_native_id()`` is its TID), so the
    rest of the process keeps its priority. Elsewhere, or where it is refused, nothing changes and
    False is returned: a background thread then merely competes at the normal priority."""
    nice = max(0, min(19, int(nice)))
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (OSError, AttributeError):
        return False
    return True
