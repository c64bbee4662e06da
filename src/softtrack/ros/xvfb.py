"""A virtual X display (Xvfb) on a display number that is free, for headless rviz and the rostests.

A fixed number (``Xvfb :87``) fails when another X server already holds it (a second test run, a
server left by a killed run, a desktop): the new server exits, and the clients silently draw on the
other one. ``-displayfd`` makes the server itself take the first free number and report it, so
nothing can collide."""
import ctypes
import os
import select
import signal
import subprocess
import tempfile
import time

_PR_SET_PDEATHSIG = 1


def _die_with_parent():
    # runs in the child before exec: the server is stopped when whoever started it dies, even by
    # SIGKILL, so a killed test run leaves no server behind
    ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def start_xvfb(screen="1600x1000x24", timeout=15.0):
    """Start ``Xvfb`` on a free display; return ``(process, display)``, e.g. ``(Popen, ":3")``.

    Raises RuntimeError with the server's own words when it exits or says nothing in ``timeout``
    seconds. The server has its sockets open when this returns, and is the leader of a process
    group of its own (``os.killpg`` stops it alone). Stop it with ``stop_xvfb``."""
    read_fd, write_fd = os.pipe()
    errors = tempfile.TemporaryFile()  # not a pipe: the server writes to it for as long as it runs
    try:
        proc = subprocess.Popen(["Xvfb", "-displayfd", str(write_fd), "-screen", "0", screen,
                                 "-nolisten", "tcp"], pass_fds=(write_fd,),
                                stdout=subprocess.DEVNULL, stderr=errors,
                                preexec_fn=_die_with_parent, start_new_session=True)
    except OSError as e:
        errors.close()
        os.close(read_fd)
        os.close(write_fd)
        raise RuntimeError(f"cannot start Xvfb: {e}") from None
    os.close(write_fd)
    answer, deadline = b"", time.monotonic() + timeout
    try:
        while not answer.endswith(b"\n"):
            left = deadline - time.monotonic()
            ready = select.select([read_fd], [], [], max(left, 0))[0] if left > 0 else []
            if not ready:
                break
            chunk = os.read(read_fd, 64)
            if not chunk:  # the server closed the pipe: it exited
                break
            answer += chunk
    finally:
        os.close(read_fd)
    if not answer.strip().isdigit():
        stop_xvfb(proc)
        errors.seek(0)
        said = [l.strip() for l in errors.read().decode(errors="replace").splitlines()]
        errors.close()
        fatal = [l[4:].strip() for l in said if l.startswith("(EE)") and l[4:].strip()]  # X's error lines
        said = fatal or [l for l in said if l]
        raise RuntimeError("Xvfb did not start: " + (said[-1] if said else f"no display in {timeout:.0f} s"))
    errors.close()  # the server keeps its own descriptor of the (unlinked) file
    return proc, ":" + answer.strip().decode()


def stop_xvfb(proc, timeout=5.0):
    """Stop a server from ``start_xvfb`` (SIGTERM, then SIGKILL after ``timeout`` seconds)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def announced_display(param="/test_display", timeout=30.0):
    """The display a running ``xvfb_display.py`` node announced in ``param`` (waits up to
    ``timeout`` seconds; AssertionError if none came, as the rostests want)."""
    import rospy  # here, so that start_xvfb stays usable without ROS
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if rospy.has_param(param):
            return rospy.get_param(param)
        time.sleep(0.2)
    raise AssertionError(f"no {param} parameter after {timeout:.0f} s: the virtual display did not start")
