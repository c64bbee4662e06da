"""The realtime worker in a process of its own (``worker_process``, the default).

In a thread, the worker shares the interpreter's lock with the tracking thread: every time the
tracking thread comes back from an OpenCV or numpy call (dozens a frame) it may wait up to the
switch interval for the worker's Python code to let go, and a tracking frame that costs 12 ms of
CPU took 2-3 times that in wall time while a re-initialization ran.  In its own process the worker
takes none of the tracking thread's lock, and its priority is its own.

:class:`ProcessWorker` has the thread worker's interface (``softtrack.tracker._Worker``), so the
tracker cannot tell them apart.  Underneath, the child (``python -m softtrack.worker_process FD NICE``)
runs that same thread worker, fed by messages over a socket pair:

* the parent's sender thread sends what the tracker asked for, latest first: a newer
  re-initialization or template request replaces one not sent yet, so a slow child is never fed
  stale work and the tracking thread never waits on the socket;
* the parent's receiver thread takes the results and keeps those of the current generation
  (re-initialization) or epoch (templates), as the thread worker's slots do;
* a child that dies (killed, out of memory) is reported once as a failed re-initialization and
  started again by the sender when there is work, at most every ``RESPAWN_S`` seconds.

A stopped worker can be parked (:func:`park`) and taken by the next :func:`obtain`:
:func:`softtrack.tracker.warm_up` leaves its warmed child for the tracker that follows it.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import List, Optional

from softtrack.config import TrackerConfig
from softtrack.model_buffer import renumbered
from softtrack.reinit import ReinitOutcome

#: the shortest time between two starts of a child (one that dies at once is not restarted in a loop)
RESPAWN_S = 2.0
#: frames the sender holds for the child's catch-up when the child reads slower than they come
_MAX_UNSENT_FRAMES = 250

_spare: List["ProcessWorker"] = []  # parked workers (see park / obtain)
_spare_lock = threading.Lock()


class _Child:
    """One child process and the parent's end of its socket."""

    def __init__(self, config: TrackerConfig):
        parent_end, child_end = socket.socketpair()
        env = dict(os.environ)
        # the child imports softtrack from where this process did (a source tree, a venv, devel space)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "softtrack.worker_process", str(child_end.fileno()),
                                          str(config.worker_nice)],
                                         pass_fds=(child_end.fileno(),), env=env, stdin=subprocess.DEVNULL)
        finally:
            child_end.close()
        self.conn = Connection(parent_end.detach())
        self.started = time.monotonic()
        self.conn.send(("config", config))

    def close(self, timeout: float = 2.0) -> None:
        try:
            self.conn.close()  # the child ends at the end of its socket
        except OSError:
            pass
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


class ProcessWorker:
    """The thread worker's interface, the work done in a child process (see the module's text)."""

    def __init__(self, config: TrackerConfig):
        self.config = config
        self._cv = threading.Condition()
        self._unsent: list = []  # messages for the child, oldest first
        self._generation = 0
        self._epoch = 0
        self._reinit_running = False
        self._reinit_done = None
        self._templates_done: list = []
        self._stopped = False
        self._child: Optional[_Child] = None
        self._last_start = -1e9
        self._start_child()  # here, not in the sender: the worker has a process when this returns
        self._sender = threading.Thread(target=self._send_loop, name="softtrack-reinit-send", daemon=True)
        self._sender.start()

    @property
    def pid(self) -> Optional[int]:
        """The child's process id (None while none runs)."""
        child = self._child
        return child.proc.pid if child is not None else None

    # -- the tracker's side: the thread worker's interface
    def submit_reinit(self, frame, p, templates, area):
        with self._cv:
            self._generation += 1
            # a re-initialization not sent yet is stale, and so are the frames logged for it
            self._unsent = [m for m in self._unsent if m[0] not in ("reinit", "frame", "clear_log")]
            self._push(("reinit", frame, p, list(templates), area, self._generation))
            self._reinit_running = True
            self._reinit_done = None

    def cancel_reinit(self):
        with self._cv:
            self._generation += 1
            self._unsent = [m for m in self._unsent if m[0] not in ("reinit", "frame", "clear_log", "cancel")]
            self._push(("cancel", self._generation))
            self._reinit_running = False
            self._reinit_done = None

    def reset(self):
        with self._cv:
            self._generation += 1
            self._epoch += 1
            self._unsent = [m for m in self._unsent if m[0] == "config"]
            self._push(("reset", self._generation, self._epoch))
            self._reinit_running = False
            self._reinit_done = None
            self._templates_done = []

    def submit_template(self, frame, p, polygon, live):
        with self._cv:
            self._unsent = [m for m in self._unsent if m[0] != "template"]
            self._push(("template", frame, p, polygon, live))

    def log_frame(self, frame, gray):
        with self._cv:
            self._push(("frame", frame, gray))
            frames = [i for i, m in enumerate(self._unsent) if m[0] == "frame"]
            if len(frames) > _MAX_UNSENT_FRAMES:
                del self._unsent[frames[0]]

    def clear_log(self):
        with self._cv:
            self._unsent = [m for m in self._unsent if m[0] != "frame"]
            self._push(("clear_log",))

    def reinit_busy(self) -> bool:
        with self._cv:
            return self._reinit_running

    def take_reinit(self):
        with self._cv:
            done, self._reinit_done = self._reinit_done, None
            return done

    def take_templates(self):
        with self._cv:
            done, self._templates_done = self._templates_done, []
            return done

    def reconfigure(self, config: TrackerConfig) -> None:
        """Takes another tracker's configuration (a parked worker taken by :func:`obtain`)."""
        self.reset()
        with self._cv:
            if config != self.config:
                self.config = config
                self._push(("config", config))

    def stop(self):
        """Ends the child and this worker's threads."""
        with self._cv:
            self._stopped = True
            child, self._child = self._child, None
            self._cv.notify_all()
        self._sender.join(timeout=5.0)
        if child is not None:
            child.close()

    # -- inside
    def _push(self, msg):
        self._unsent.append(msg)
        self._cv.notify_all()

    def _start_child(self):
        """Starts a child (without the lock: starting a process takes milliseconds)."""
        with self._cv:
            self._last_start = time.monotonic()
            config = self.config
        try:
            child = _Child(config)
        except OSError as exc:  # no process could be started: report it as the tracker sees failures
            with self._cv:
                self._fail(f"error: cannot start the worker process: {exc}")
            return
        with self._cv:
            if self._stopped:
                child.close()
                return
            self._child = child
            # what the old child was told is gone with it: the new one starts from this generation
            # and epoch, with the configuration it was started with
            self._unsent = [m for m in self._unsent if m[0] != "config"]
            self._unsent.insert(0, ("reset", self._generation, self._epoch))
            if config != self.config:
                self._unsent.insert(1, ("config", self.config))
            self._cv.notify_all()
        threading.Thread(target=self._receive_loop, args=(child,), name="softtrack-reinit-receive",
                         daemon=True).start()

    def _fail(self, reason: str):
        """The running re-initialization cannot finish (the caller holds the lock)."""
        if self._reinit_running:
            self._reinit_done = (ReinitOutcome(None, 0.0, reason), None, None, None)
            self._reinit_running = False

    def _send_loop(self):
        while True:
            with self._cv:
                restart = False
                while not self._stopped and (not self._unsent or self._child is None):
                    if self._child is None and self._unsent:
                        # the child died: a new one for this work, at most every RESPAWN_S
                        wait = self._last_start + RESPAWN_S - time.monotonic()
                        if wait <= 0:
                            restart = True
                            break
                        self._cv.wait(wait)
                    else:
                        self._cv.wait()
                if self._stopped:
                    return
                if not restart:
                    msg, child = self._unsent.pop(0), self._child
            if restart:
                self._start_child()
                continue
            try:
                child.conn.send(msg)  # outside the lock: a slow child holds up this thread alone
            except (OSError, ValueError):
                pass  # the child is gone: the receiver reports it

    def _receive_loop(self, child: _Child):
        while True:
            try:
                msg = child.conn.recv()
            except Exception:  # EOF, a closed socket, or garbage: this child is done with
                break
            kind, tag, payload = msg
            with self._cv:
                if kind == "reinit" and tag == self._generation and self._reinit_running:
                    outcome = payload[0]
                    if outcome.template is not None:  # the child's template ids are its own
                        outcome.template = renumbered(outcome.template)
                    self._reinit_done = payload
                    self._reinit_running = False
                elif kind == "template" and tag == self._epoch:
                    t, live = payload
                    self._templates_done.append((renumbered(t), live))
        with self._cv:
            if self._child is child:  # died, not stopped
                self._child = None
                code = child.proc.poll()
                self._fail(f"error: the worker process ended (exit code {code})")
        try:
            child.proc.wait(1.0)
        except subprocess.TimeoutExpired:
            pass


def obtain(config: TrackerConfig) -> ProcessWorker:
    """A parked worker given ``config``, or a new one."""
    with _spare_lock:
        worker = _spare.pop() if _spare else None
    if worker is None or worker._child is None:
        if worker is not None:
            worker.stop()
        return ProcessWorker(config)
    worker.reconfigure(config)
    return worker


def park(worker: ProcessWorker) -> None:
    """Keeps a worker, its child warm, for the next :func:`obtain` (one is kept; older ones stop)."""
    worker.reset()
    with _spare_lock:
        _spare.append(worker)
        old = _spare[:-1]
        del _spare[:-1]
    for w in old:
        w.stop()


# ------------------------------------------------------------------------------- the child
def _child_main(fd: int, nice: int) -> int:
    # Ctrl-C in a terminal reaches the whole process group: the parent decides when this ends
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if nice > 0:
        try:  # before the imports (a second of CPU) and the threads, which inherit it
            os.setpriority(os.PRIO_PROCESS, 0, min(19, nice))
        except OSError:
            pass
    from softtrack.tracker import _Worker

    conn = Connection(fd)
    send_lock = threading.Lock()

    def deliver(kind, tag, payload):
        with send_lock:
            try:
                conn.send((kind, tag, payload))
            except (OSError, ValueError):
                pass  # the parent is gone: the next recv ends this process

    worker: Optional[_Worker] = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        kind = msg[0]
        if kind == "config":
            if worker is not None:
                worker.stop()  # stopped, not gone: its generation and epoch are read below
            old, worker = worker, _Worker(msg[1], deliver=deliver)
            if old is not None:  # the parent's generation and epoch go on
                worker.reset(old._generation, old._epoch)
        elif worker is None:
            continue
        elif kind == "reinit":
            worker.submit_reinit(*msg[1:])
        elif kind == "cancel":
            worker.cancel_reinit(msg[1])
        elif kind == "reset":
            worker.reset(msg[1], msg[2])
        elif kind == "template":
            worker.submit_template(*msg[1:])
        elif kind == "frame":
            worker.log_frame(*msg[1:])
        elif kind == "clear_log":
            worker.clear_log()
    if worker is not None:
        worker.stop()
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 3 or not all(a.isdigit() for a in sys.argv[1:]):
        sys.exit("usage: python -m softtrack.worker_process FD NICE (started by softtrack's tracker, not by hand)")
    sys.exit(_child_main(int(sys.argv[1]), int(sys.argv[2])))
