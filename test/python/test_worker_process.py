"""The realtime worker in a process of its own: it is one, it comes back when killed, a warm one is
taken over, and the thread worker (``worker_process=False``) still does the same job."""

import os
import signal
import time

import pytest

from softtrack.config import TrackerConfig
from softtrack.geometry import polygon_jaccard
from softtrack.tracker import REINIT, Tracker


def feed(tr, frames, pace=0.03):
    out = []
    for f in frames:
        out.append(tr.update(f))
        time.sleep(pace)  # frames come at a camera's pace, the worker runs meanwhile
    return out


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie has not been waited for yet: it is gone all the same
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.parametrize("worker_process", [True, False])
def test_templates_refind_the_region_with_either_worker(blackout_sequence, worker_process):
    """Template re-initialization (scene recovery off) in a child process, or in a thread."""
    seq = blackout_sequence
    tr = Tracker(TrackerConfig.preset("realtime", scene_recovery=False, worker_process=worker_process))
    tr.init(seq.frames[0], seq.polygon)
    pid = getattr(tr._worker, "pid", None)
    if worker_process:
        assert pid is not None and pid != os.getpid() and alive(pid)
    else:
        assert pid is None
    results = feed(tr, seq.frames[1:])
    tr.close()
    after = [(i, r) for i, r in enumerate(results, 1) if i >= 30 and r.polygon is not None]
    assert after, "never re-found"
    assert min(polygon_jaccard(r.polygon, seq.truth[i]) for i, r in after) >= 0.85
    assert tr.reinit_history[-1].accepted
    # the buffer took the worker's templates, each under its own id (a child numbers its own)
    ids = [t.id for t in tr.buffer.templates()]
    assert len(ids) >= 2 and len(set(ids)) == len(ids)
    if worker_process:
        deadline = time.monotonic() + 5
        while alive(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(pid), "close() left the worker process running"


def test_a_killed_worker_process_is_a_failed_reinit_and_comes_back(blackout_sequence):
    seq = blackout_sequence
    tr = Tracker(TrackerConfig.preset("realtime", scene_recovery=False))
    tr.init(seq.frames[0], seq.polygon)
    feed(tr, seq.frames[1:20])
    first = tr._worker.pid
    os.kill(first, signal.SIGKILL)
    results = feed(tr, seq.frames[20:])  # black-out at 25: a re-initialization is needed
    reasons = [o.reason for o in tr.reinit_history]
    second = tr._worker.pid
    tr.close()
    assert all(r.phase == REINIT for r in results[5:10])  # the black frames: no claim, no exception
    assert any("worker process ended" in r for r in reasons), reasons
    assert second is not None and second != first
    found = [r for r in results[10:] if r.polygon is not None]
    assert found, f"never re-found after the worker came back: {reasons}"


def test_a_warm_worker_is_taken_by_the_next_tracker(panning_sequence):
    """warm_up parks its worker process; the tracker the node makes next runs on it."""
    from softtrack.tracker import warm_up

    cfg = TrackerConfig.preset("realtime")
    warm_up(cfg, (320, 240))
    from softtrack import worker_process

    parked = [w.pid for w in worker_process._spare]
    assert len(parked) == 1 and alive(parked[0])
    tr = Tracker(cfg)
    tr.init(panning_sequence.frames[0], panning_sequence.polygon)
    assert tr._worker.pid == parked[0] and not worker_process._spare
    tr.init(panning_sequence.frames[1], panning_sequence.polygon)  # a new AC: the same worker, reset
    assert tr._worker.pid == parked[0]
    tr.close()
