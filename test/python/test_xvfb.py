"""softtrack.ros.xvfb: a virtual display on a free number, never on one another server holds."""
import shutil
import subprocess
import time

import pytest

from softtrack.ros.xvfb import start_xvfb, stop_xvfb

pytestmark = pytest.mark.skipif(shutil.which("Xvfb") is None, reason="Xvfb is not installed")


def _answers(display):
    return subprocess.run(["xdpyinfo", "-display", display], capture_output=True, timeout=20).returncode == 0


def test_two_servers_take_different_free_displays_and_stop():
    first, d1 = start_xvfb()
    try:
        second, d2 = start_xvfb()
        try:
            assert d1 != d2
            assert _answers(d1) and _answers(d2)  # ready when start_xvfb returns
        finally:
            stop_xvfb(second)
        assert second.returncode is not None and not _answers(d2)
        assert _answers(d1)  # stopping one leaves the other alone
    finally:
        stop_xvfb(first)


def test_a_display_held_by_a_fixed_number_server_is_skipped():
    probe, free = start_xvfb()  # the number a start would take now
    stop_xvfb(probe)
    # a fixed-number server on it, as the rostests used to start (`Xvfb :87`)
    held = subprocess.Popen(["Xvfb", free, "-nolisten", "tcp"], stderr=subprocess.DEVNULL)
    try:
        for _ in range(50):
            if _answers(free):
                break
            time.sleep(0.1)
        assert held.poll() is None and _answers(free)
        proc, display = start_xvfb()
        try:
            assert display != free and _answers(display)
        finally:
            stop_xvfb(proc)
        assert held.poll() is None  # the other server is untouched
    finally:
        held.terminate()
        held.wait(10)


def test_a_server_that_cannot_start_is_one_line():
    with pytest.raises(RuntimeError) as e:
        start_xvfb(screen="not-a-screen")
    assert str(e.value) == "Xvfb did not start: Invalid screen configuration not-a-screen for -screen 0"
