"""The tracker node's pacing: it leaves the re-initialization worker time only under sustained overload."""

import pytest

from softtrack.ros.reinit_pacing import ReinitPacing


def feed(pacing, drops_per_frame):
    """Frames taken with ``drops_per_frame[i]`` frames dropped just before frame i."""
    total = 0
    for d in drops_per_frame:
        total += d
        pacing.frame_taken(total)


def test_no_wait_when_frames_come_in_time():
    p = ReinitPacing()
    feed(p, [0] * 50)
    assert not p.overloaded
    assert p.wait_after(0.02, reinit_running=True) == 0.0


def test_a_slow_frame_now_and_then_is_not_overload():
    p = ReinitPacing()
    feed(p, [0, 0, 0, 0, 1] * 5)  # one drop in five frames: 5 of the last 25
    assert not p.overloaded
    assert p.wait_after(0.05, reinit_running=True) == 0.0
    assert p.waits == 0


def test_sustained_overload_waits_its_frame_time_while_the_worker_runs():
    p = ReinitPacing(factor=1.0)
    feed(p, [0] * 15 + [1] * 10)  # 10 of the last 25 came after a drop
    assert p.overloaded
    assert p.wait_after(0.02, reinit_running=True) == pytest.approx(0.02)
    assert p.wait_after(0.02, reinit_running=False) == 0.0  # nothing to leave time to
    assert p.wait_after(5.0, reinit_running=True) == pytest.approx(0.1)  # bounded
    assert p.waits == 2


def test_overload_ends_when_drops_stop():
    p = ReinitPacing()
    feed(p, [2] * 25)
    assert p.overloaded
    feed(p, [0] * 16)  # 9 of the last 25 after a drop
    assert not p.overloaded


def test_factor_zero_never_waits_and_bad_settings_are_refused():
    p = ReinitPacing(factor=0.0)
    feed(p, [1] * 25)
    assert p.wait_after(0.02, reinit_running=True) == 0.0
    with pytest.raises(ValueError):
        ReinitPacing(factor=-1.0)
    with pytest.raises(ValueError):
        ReinitPacing(window=5, drops=6)
