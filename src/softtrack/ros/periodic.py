"""Work on the wall clock, for the nodes' watchdogs, polls and diagnostics.

A rospy.Timer follows ROS time: it stops while a bag is paused and dies with
ROSTimeMovedBackwardsException when a bag loops, which is exactly when a watchdog must run.
"""

from __future__ import annotations

import ctypes
import os
import threading
import time
from typing import Callable, Optional

import rospy

from softtrack.ros.graph import proc_rss_mb


def start_periodic(name: str, period: float, work: Callable[[], None]) -> threading.Thread:
    """Calls ``work()`` every ``period`` wall-clock seconds in a daemon thread until ROS shuts down.

    A fixed rate without bursts: after a stall the next call comes one period later, not once for
    every missed period. ``work`` raising rospy.ROSException (shutting down) ends the thread; any
    other exception is logged (throttled) and the thread lives on.
    """

    def loop():
        next_t = time.monotonic()
        while not rospy.is_shutdown():
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
            next_t = max(next_t, time.monotonic() - period)
            try:
                work()
            except rospy.ROSException:
                return
            except Exception as exc:  # the node must outlive anything one call can do
                rospy.logerr_throttle(5.0, "%s failed: %r", name, exc)

    thread = threading.Thread(target=loop, name=name, daemon=True)
    thread.start()
    return thread


def start_heap_trim(period: float) -> Optional[threading.Thread]:
    """Gives freed heap memory back to the system every ``period`` wall-clock seconds (glibc's
    ``malloc_trim(0)``; None when ``period`` <= 0 or the C library is not glibc).

    A Python node frees and allocates frame-sized buffers all the time; glibc keeps what was freed
    inside its heaps for reuse, and which pages stay resident drifts with the order of the
    allocations: in the hour-long soaks the nodes' RSS floor rose 1-9 % in steps, run to run, with
    nothing left alive to account for it.  The call runs without the GIL (ctypes) and takes a few
    milliseconds at most.
    """
    if period <= 0:
        return None
    try:
        trim = ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return start_periodic("heap trim", period, lambda: trim(0))


def start_memory_report(path: str, period: float, frames: int = 6) -> Optional[threading.Thread]:
    """A diagnosis aid for memory over hours (off by default: ``path`` empty): traces the
    interpreter's allocations (tracemalloc, numpy's arrays included) and every ``period`` wall
    seconds appends to ``path`` the process's RSS, what tracemalloc holds, and the 12 call sites
    whose holdings grew most since the first report.  RSS rising while the traced total stays
    flat points at the allocator (fragmentation) or at C/C++ code, not at Python objects kept alive.

    Tracing slows every allocation: for diagnosis runs, not for the operating room.
    """
    if not path or period <= 0:
        return None
    import tracemalloc

    tracemalloc.start(frames)
    state = {"first": None, "t0": time.monotonic()}

    def report():
        snap = tracemalloc.take_snapshot().filter_traces(
            [tracemalloc.Filter(False, tracemalloc.__file__)])
        current, peak = tracemalloc.get_traced_memory()
        lines = [f"--- t {time.monotonic() - state['t0']:.0f} s: RSS {proc_rss_mb(os.getpid()):.1f} MB, traced "
                 f"{current / 2 ** 20:.1f} MB (peak {peak / 2 ** 20:.1f} MB)"]
        if state["first"] is None:
            state["first"] = snap
        else:
            for stat in snap.compare_to(state["first"], "lineno")[:12]:
                lines.append(f"  {stat.size_diff / 2 ** 10:+9.1f} KiB {stat.count_diff:+7d} blocks  "
                             f"{stat.traceback[0]}")
        with open(path, "a") as f:
            f.write("\n".join(lines) + "\n")

    return start_periodic("memory report", period, report)
