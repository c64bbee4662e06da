"""Overload and soak of the whole ROS pipeline (dvrk.launch): `make soak`, the overload and short-soak
rostests.

    python -m softtrack.drivers.soak [--scene DIR] [--rate 50] [--video-minutes 60] [--faults]
                                 [--json OUT.json] [launch_args ...]

Run inside the catkin workspace's environment (`source build/catkin_ws/devel/setup.bash`).  It
starts dvrk.launch itself on a private master port (rviz off, no bag) and is its own stereo camera:
the frames of a simulator scene (its scene.bag, read once into memory) are published forward then
backward (ping-pong: the motion stays continuous) with fresh, increasing wall-clock stamps, both
camera_infos and the tool tip's tf, at ``--rate`` Hz.  "Video time" is frames published / 25 Hz, so
at 50 Hz an hour of video takes half an hour.  With ``--use-running-graph`` it uses the master and
nodes already running (the rostests include dvrk.launch themselves).

Measured per minute of video: latency from publishing a left image to receiving its
ActiveConstraint (matched by stamp; median, p99), constraints and valid constraints per input frame,
the drops counted by the tracker node and the dense cloud (/diagnostics), the RSS and CPU of every
node process (PIDs from each node's XML-RPC getPid), ERROR/FATAL messages on /rosout and the
load average.  At the end: the frame accounting (every published frame is answered or counted as
dropped somewhere; the unaccounted difference is reported), memory after warm-up vs at the end,
latency of the first vs the last window, errors, and a verdict.  Exit status 1 when a criterion
fails (see :func:`judge`), so `make soak` is a real check.

Faults (``--faults``, every ``--fault-every`` video seconds, in turn): a pause of the input (the
tracker's watchdog must mark the constraint lost), a malformed pair (left image of the wrong size:
the dense cloud drops it with an error), a forced re-initialization (the surgeon's switch).  Their
error messages are expected; any other ERROR is not.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from softtrack.ros.graph import node_pids, proc_rss_mb, workspace_problem
from softtrack.drivers.replay import REPO, Processes, ensure_scene, free_port

VIDEO_HZ = 25.0
#: video minutes of a run left out before its first window (memory, latency): the nodes fill their
#: caches (the tracker node keeps a keyframe a second for a minute of wall time)
DEFAULT_WARMUP_MINUTES = 5.0
LEFT_IMAGE = "/jhu_daVinci/left/image_raw"
RIGHT_IMAGE = "/jhu_daVinci/right/image_raw"
LEFT_INFO = "/jhu_daVinci/left/camera_info"
RIGHT_INFO = "/jhu_daVinci/right/camera_info"
CONSTRAINT = "/softtrack/constraint"
TRACKER_NODE = "/softtrack"
#: ERROR messages that are the expected, counted consequence of overload or of an injected fault
EXPECTED_ERRORS = {
    # "not synchronized": under overload the dense cloud's subscriber queues (roscpp, uncounted)
    # lose an image now and then, and ApproximateTime pairs its partner with a neighbour's; the
    # nodelet refuses that pair, logs and counts it
    "overload": ("pair dropped (busy)", "pair dropped (not synchronized)"),
    # the left image of a bad pair is refused by the left image's own path too
    "bad_pair": ("pair dropped (image size mismatch)", "left image not rectified (image size mismatch)"),
}


def log(msg: str) -> None:
    print(f"[softtrack soak] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------- input
@dataclass
class Frame:
    left: object
    right: object
    left_info: object
    right_info: object
    tf: Optional[object]  # tf2_msgs/TFMessage of the tool tip, when the scene has one


def load_frames(bag_path: Path) -> List[Frame]:
    """Every stereo frame of a simulator bag, in order, kept in memory (~5.5 MB a 1280x720 pair)."""
    import rosbag

    from softtrack.sim import bag as simbag

    by_stamp: Dict[int, dict] = {}
    topics = [simbag.LEFT_IMAGE, simbag.RIGHT_IMAGE, simbag.LEFT_INFO, simbag.RIGHT_INFO, simbag.TF]
    with rosbag.Bag(str(bag_path)) as bag:
        order = []  # left stamps in bag order; the right camera's stamps are a few ms later
        for topic, msg, t in bag.read_messages(topics):
            if topic == simbag.TF:
                stamp = msg.transforms[0].header.stamp.to_nsec()
                by_stamp.setdefault(stamp, {})["tf"] = msg
                continue
            if topic in (simbag.LEFT_IMAGE, simbag.LEFT_INFO):
                stamp = msg.header.stamp.to_nsec()
                if topic == simbag.LEFT_IMAGE:
                    order.append(stamp)
                by_stamp.setdefault(stamp, {})[topic] = msg
            else:  # right side: belongs to the latest left frame
                by_stamp.setdefault(order[-1], {})[topic] = msg
    frames = []
    for s in order:
        d = by_stamp[s]
        frames.append(Frame(d[simbag.LEFT_IMAGE], d[simbag.RIGHT_IMAGE], d[simbag.LEFT_INFO],
                            d[simbag.RIGHT_INFO], d.get("tf")))
    return frames


def ping_pong(n: int, k: int) -> int:
    """Index of the k-th published frame when n frames are played forward, backward, forward..."""
    if n == 1:
        return 0
    period = 2 * (n - 1)
    i = k % period
    return i if i < n else period - i


# ---------------------------------------------------------------------------------------- graph
def proc_cpu_and_faults(pid: int) -> Tuple[Optional[float], Optional[int]]:
    """utime + stime of a process (seconds) and its minor page faults so far, from one read of
    /proc/PID/stat; (None, None) when it is gone.  A process whose big buffers land on fresh pages
    instead of reused ones shows it in its minor faults first."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"), int(fields[7])
    except (OSError, IndexError, ValueError):
        return None, None


def keep_big_buffers_on_the_heap() -> None:
    """glibc policy for the driver's own process: 2.7 MB image buffers come from the heap and
    freed memory stays there for the next one.

    The driver serializes two 2.7 MB images 50 times a second.  With glibc's adaptive thresholds,
    where those buffers land changes as the driver's records grow: in the hour-long soaks its CPU
    went from ~20 % to ~35 % of a core after 20-25 min of wall time (py-spy: 3.7x more samples in
    Image.serialize), and the pipeline, which shares the two cores, slowed with it.  Fixed
    thresholds make the first minute and the last cost the same."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 32 << 20)  # M_MMAP_THRESHOLD: its maximum, 32 MB
        libc.mallopt(-1, 1 << 30)  # M_TRIM_THRESHOLD: keep up to 1 GB of freed heap
    except (OSError, AttributeError):
        pass  # not glibc: nothing to tune


def diag_is(status_name: str, which: str) -> bool:
    """The tracker node's status ("/softtrack: tracker") or the dense cloud's ("...: dense cloud")."""
    if which == "tracker":
        return status_name.startswith(TRACKER_NODE + ":") and status_name.endswith("tracker")
    return status_name.endswith(which)


def kinds(errors) -> Dict[str, int]:
    """ERROR messages by node and the start of their text (before the first ':' of the detail)."""
    out: Dict[str, int] = {}
    for e in errors:
        key = f"{e['node']}: {e['msg'].split('):')[0][:60]})"
        out[key] = out.get(key, 0) + 1
    return out


def ac_quality(claims: List[Tuple[np.ndarray, object]], image_size: Tuple[int, int],
               at_most: int = 120) -> dict:
    """How the valid constraints of a stretch of the run compare with the scene's truth.

    ``claims``: (polygon in full-resolution pixels, the frame's GtFrame or None) for every valid
    constraint of the stretch.  Returns the median AC area (thousands of pixels), the mean Jaccard
    against the truth where the target is present (clipped to the image, as `softtrack evaluate`
    does; on at most ``at_most`` claims spread evenly over the stretch, each Jaccard costs ~1 ms),
    and how many claims were made while the target was absent (out of view or fully occluded).
    """
    from softtrack.evaluation import metrics
    from softtrack.geometry import polygon_area

    out = {"ac_area_kpx": float("nan"), "jaccard_mean": float("nan"), "valid_while_absent": 0}
    if not claims:
        return out
    areas = [polygon_area(np.asarray(p, np.float64)) for p, _ in claims]
    out["ac_area_kpx"] = round(float(np.median(areas)) / 1000.0, 2)
    present = [(p, t) for p, t in claims if t is not None and t.present]
    out["valid_while_absent"] = sum(1 for _, t in claims if t is not None and not t.present)
    if present:
        pick = np.unique(np.linspace(0, len(present) - 1, min(at_most, len(present))).round().astype(int))
        out["jaccard_mean"] = round(float(np.mean(
            [metrics.jaccard(present[i][0], present[i][1].polygon, image_size) for i in pick])), 3)
    return out


def percentile(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


# ---------------------------------------------------------------------------------------- run
@dataclass
class Record:
    """What was published and what came back (shared with the subscriber threads, under lock)."""
    stamps: List[int] = field(default_factory=list)  # left stamp of every published frame, ns
    t_pub: List[float] = field(default_factory=list)  # perf_counter just before the left image
    fault: List[str] = field(default_factory=list)  # "" or the fault this frame carried
    scene_frame: List[int] = field(default_factory=list)  # which frame of the scene it was
    # stamp -> (t_recv, valid, phase, ms, re-initializations, live trackers)
    answers: Dict[int, tuple] = field(default_factory=dict)
    polygons: Dict[int, np.ndarray] = field(default_factory=dict)  # stamp -> valid AC, full-res pixels
    answer_order: List[int] = field(default_factory=list)  # stamps in the order answered
    lost_times: List[float] = field(default_factory=list)  # the watchdog's "lost" messages
    #: the tracker node's answers (never valid) for images its mailbox dropped: counted there, so
    #: not "answered" here (neither in the latency nor in the accounting)
    dropped_answers: int = 0
    #: header.seq of every constraint received, in arrival order: rospy numbers a publisher's
    #: messages, so a gap is a constraint lost on its way here (its publisher queue overflowed)
    constraint_seqs: List[int] = field(default_factory=list)
    pauses: List[tuple] = field(default_factory=list)  # (start, end) of injected input pauses
    diag: Dict[str, dict] = field(default_factory=dict)  # status name -> {key: value}, latest
    diag_time: Dict[str, float] = field(default_factory=dict)
    errors: List[tuple] = field(default_factory=list)  # (t, node, msg)
    samples: List[dict] = field(default_factory=list)  # monitor samples


class Soak:
    def __init__(self, frames: List[Frame], args, gt: Optional[dict] = None):
        self.frames = frames
        self.full_width = frames[0].left.width
        self.gt = gt or {}  # scene frame -> softtrack.evaluation.records.GtFrame
        self.args = args
        self.rec = Record()
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.pids: Dict[str, int] = {}
        self.pid_cpu0: Dict[str, float] = {}
        self.t0 = None

    # -------------------------------------------------------------- listening
    def subscribe(self):
        import rospy
        from diagnostic_msgs.msg import DiagnosticArray
        from rosgraph_msgs.msg import Log

        from softtrack.msg import ActiveConstraint

        def on_constraint(m):
            now = time.perf_counter()
            s = m.header.stamp.to_nsec()
            with self.lock:
                self.rec.constraint_seqs.append(int(m.header.seq))
                if m.phase == "lost":
                    self.rec.lost_times.append(now)
                    return
                if m.phase == "dropped":
                    self.rec.dropped_answers += 1
                    return
                self.rec.answers[s] = (now, bool(m.valid), m.phase, float(m.processing_ms), int(m.reinit_count),
                                       int(m.live_trackers))
                self.rec.answer_order.append(s)
                if m.valid and m.polygon:  # in the tracker's image; the scene's truth is full-res
                    k = self.full_width / float(m.image_width or self.full_width)
                    self.rec.polygons[s] = np.array([(p.x * k, p.y * k) for p in m.polygon], np.float32)

        def on_diag(m):
            now = time.perf_counter()
            with self.lock:
                for st in m.status:
                    self.rec.diag[st.name] = {kv.key: kv.value for kv in st.values}
                    self.rec.diag_time[st.name] = now

        def on_log(m):
            if m.level >= Log.ERROR and m.name != rospy.get_name():
                with self.lock:
                    self.rec.errors.append((time.perf_counter(), m.name, m.msg))

        rospy.Subscriber(CONSTRAINT, ActiveConstraint, on_constraint, queue_size=500, tcp_nodelay=True)
        rospy.Subscriber("/diagnostics", DiagnosticArray, on_diag, queue_size=50)
        # /rosout itself (every node publishes there): rostest runs no rosout node, so no /rosout_agg
        rospy.Subscriber("/rosout", Log, on_log, queue_size=500)

    def diag_values(self, which: str) -> Optional[dict]:
        with self.lock:
            for name, values in self.rec.diag.items():
                if diag_is(name, which):
                    return dict(values)
        return None

    def fresh_diagnostics(self, timeout: float = 10.0) -> tuple:
        """The tracker's and the dense cloud's counters, published after this call began."""
        import rospy

        t = time.perf_counter()
        deadline = time.time() + timeout
        while time.time() < deadline and not rospy.is_shutdown():
            with self.lock:
                times = {w: max([v for k, v in self.rec.diag_time.items() if diag_is(k, w)], default=0.0)
                         for w in ("tracker", "dense cloud")}
            if min(times.values()) > t:
                break
            time.sleep(0.1)
        else:
            log("no fresh diagnostics from the tracker node and the dense cloud within "
                f"{timeout:.0f} s; seen: {sorted(self.rec.diag)}")
        return self.diag_values("tracker"), self.diag_values("dense cloud")

    # -------------------------------------------------------------- monitoring
    def sample(self):
        now = time.perf_counter()
        with self.lock:
            published = len(self.rec.stamps)
        row = {"t": now - self.t0, "video_s": published / VIDEO_HZ, "rss_mb": {}, "cpu_s": {},
               "minflt": {}, "alive": {}, "load1": os.getloadavg()[0]}
        for name, pid in self.pids.items():
            rss = proc_rss_mb(pid)
            row["alive"][name] = rss is not None
            if rss is not None:
                row["rss_mb"][name] = rss
                row["cpu_s"][name], row["minflt"][name] = proc_cpu_and_faults(pid)
        row["cpu_s"]["(driver)"], row["minflt"]["(driver)"] = proc_cpu_and_faults(os.getpid())
        cloud = self.diag_values("constraint cloud")
        if cloud and "last points" in cloud:  # the size of the last constraint cloud (1 Hz status)
            row["cloud_points"] = int(float(cloud["last points"]))
        with self.lock:
            self.rec.samples.append(row)

    def monitor_loop(self):
        while not self.stop.wait(self.args.sample_period):
            self.sample()

    # -------------------------------------------------------------- publishing
    def wait_for_graph(self, pubs, timeout: float = 120.0):
        import rospy

        deadline = time.time() + timeout
        while time.time() < deadline and not rospy.is_shutdown():
            if all(p.get_num_connections() > 0 for p in pubs) and self.tracker_subscribed():
                return
            time.sleep(0.5)
        raise RuntimeError("the pipeline did not subscribe to the camera topics within "
                           f"{timeout:.0f} s (is dvrk.launch running?)")

    @staticmethod
    def tracker_subscribed() -> bool:
        import rosgraph

        _, subs, _ = rosgraph.Master("/softtrack_soak").getSystemState()
        return any(t == "/jhu_daVinci/left/image_rect_color" and TRACKER_NODE in nodes for t, nodes in subs)

    def run(self) -> dict:
        import rospy
        from sensor_msgs.msg import CameraInfo, Image
        from std_srvs.srv import Trigger
        from tf2_msgs.msg import TFMessage

        args = self.args
        self.subscribe()
        # Synchronous publishing (queue_size=None): a rospy queue would drop frames silently when the
        # receiver falls behind, or release them in bursts; this way the driver never drops, is
        # slowed by the socket instead (the input rate reached is measured), and a frame lost on
        # the way is the receiving node's, which the accounting must see.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pub = {topic: rospy.Publisher(topic, cls, queue_size=None, tcp_nodelay=True)
                   for topic, cls in ((LEFT_IMAGE, Image), (RIGHT_IMAGE, Image), (LEFT_INFO, CameraInfo),
                                      (RIGHT_INFO, CameraInfo))}
        pub_tf = rospy.Publisher("/tf", TFMessage, queue_size=8)
        self.wait_for_graph(list(pub.values()))
        log("pipeline subscribed; priming until the first ActiveConstraint comes back")
        self.prime(pub, pub_tf)
        self.pids = node_pids(rospy.get_name())
        log("node processes: " + ", ".join(f"{n}={p}" for n, p in sorted(self.pids.items())))
        diag0 = self.fresh_diagnostics()
        with self.lock:  # the measured run starts here: counters are taken relative to now
            self.rec.answers.clear()
            self.rec.answer_order.clear()
            self.rec.polygons.clear()
            self.rec.errors.clear()
            self.rec.lost_times.clear()
            self.rec.dropped_answers = 0
            self.rec.constraint_seqs.clear()
        self.t0 = time.perf_counter()
        self.sample()
        threading.Thread(target=self.monitor_loop, name="soak-monitor", daemon=True).start()

        n_total = int(round(args.video_minutes * 60.0 * VIDEO_HZ))
        fault_every = int(round(args.fault_every * VIDEO_HZ)) if args.faults else 0
        fault_kinds = ("pause", "bad_pair", "force_reinit")
        faults_done = {k: 0 for k in fault_kinds}
        reinit = rospy.ServiceProxy("/softtrack/force_reinit", Trigger)
        period = 1.0 / args.rate
        next_t = time.perf_counter()
        last_stamp = 0
        last_report = time.perf_counter()
        for k in range(n_total):
            if rospy.is_shutdown():
                break
            fault = ""
            if fault_every and k > 0 and k % fault_every == 0:
                fault = fault_kinds[(k // fault_every - 1) % len(fault_kinds)]
                faults_done[fault] += 1
                if fault == "pause":  # no input for a second: the watchdog must declare the AC lost
                    t_pause = time.perf_counter()
                    time.sleep(args.pause_s)
                    next_t = time.perf_counter()
                    with self.lock:
                        self.rec.pauses.append((t_pause, next_t))
                elif fault == "force_reinit":
                    try:
                        reinit()
                    except rospy.ServiceException as exc:
                        log(f"force_reinit failed: {exc}")
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:  # far behind (the driver was descheduled): do not burst to catch up
                next_t = time.perf_counter()
            next_t += period
            stamp_ns = max(rospy.Time.now().to_nsec(), last_stamp + 1000)
            last_stamp = stamp_ns
            t_pub = self.publish(pub, pub_tf, self.frames[ping_pong(len(self.frames), k)], stamp_ns,
                                 bad=(fault == "bad_pair"))
            with self.lock:
                self.rec.stamps.append(stamp_ns)
                self.rec.t_pub.append(t_pub)
                self.rec.fault.append(fault)
                self.rec.scene_frame.append(ping_pong(len(self.frames), k))
            if time.perf_counter() - last_report > 60.0:
                last_report = time.perf_counter()
                self.progress(k + 1, n_total)
        # drain: the newest frame must still be answered (nothing replaces it)
        time.sleep(args.drain_s)
        self.sample()
        self.stop.set()
        diag1 = self.fresh_diagnostics()
        self.sample()
        return self.summary(diag0, diag1, faults_done)

    def prime(self, pub, pub_tf):
        """Frames at 5 Hz until an ActiveConstraint comes back (subscriptions are connected and the
        AC is defined), then a pause so that every counter is quiet when the run starts."""
        import rospy

        deadline = time.time() + 120.0
        k = 0
        while time.time() < deadline and not rospy.is_shutdown():
            self.publish(pub, pub_tf, self.frames[ping_pong(len(self.frames), k)],
                         rospy.Time.now().to_nsec())
            k += 1
            time.sleep(0.2)
            with self.lock:
                if any(a[2] != "waiting" for a in self.rec.answers.values()) and k > 10:
                    break
        else:
            raise RuntimeError("no ActiveConstraint within 120 s of priming")
        time.sleep(1.5)

    def publish(self, pub, pub_tf, frame: Frame, stamp_ns: int, bad: bool = False) -> float:
        import genpy
        from sensor_msgs.msg import Image

        stamp = genpy.Time(stamp_ns // 10 ** 9, stamp_ns % 10 ** 9)
        right_ns = stamp_ns + int(round(self.args.right_offset_ms * 1e6))
        right_stamp = genpy.Time(right_ns // 10 ** 9, right_ns % 10 ** 9)
        if frame.tf is not None:
            frame.tf.transforms[0].header.stamp = stamp
            pub_tf.publish(frame.tf)
        left = frame.left
        if bad:  # a left image of another size than its camera_info: the dense cloud must drop it
            left = Image(header=frame.left.header, height=frame.left.height // 2, width=frame.left.width,
                         encoding=frame.left.encoding, is_bigendian=0, step=frame.left.step,
                         data=frame.left.data[:len(frame.left.data) // 2])
        left.header.stamp = stamp
        frame.left_info.header.stamp = stamp
        frame.right.header.stamp = right_stamp
        frame.right_info.header.stamp = right_stamp
        t_pub = time.perf_counter()
        pub[LEFT_IMAGE].publish(left)
        pub[LEFT_INFO].publish(frame.left_info)
        pub[RIGHT_IMAGE].publish(frame.right)
        pub[RIGHT_INFO].publish(frame.right_info)
        return t_pub

    def progress(self, k: int, n_total: int):
        with self.lock:
            lat = [(self.rec.answers[s][0] - t) * 1000.0 for s, t in
                   zip(self.rec.stamps[-1500:], self.rec.t_pub[-1500:]) if s in self.rec.answers]
            n_err = len(self.rec.errors)
            rss = self.rec.samples[-1]["rss_mb"] if self.rec.samples else {}
        log(f"{k / VIDEO_HZ / 60.0:.1f} / {n_total / VIDEO_HZ / 60.0:.1f} video min: last minute "
            f"latency p50 {percentile(lat, 50):.1f} ms, p99 {percentile(lat, 99):.1f} ms, answered "
            f"{len(lat)}; errors {n_err}; RSS MB "
            + ", ".join(f"{n}={v:.0f}" for n, v in sorted(rss.items())))

    # -------------------------------------------------------------- figures
    def summary(self, diag0, diag1, faults_done) -> dict:
        args = self.args
        with self.lock:
            rec = self.rec
            stamps, t_pub, fault = list(rec.stamps), list(rec.t_pub), list(rec.fault)
            answers = dict(rec.answers)
            polygons = dict(rec.polygons)
            scene_frame = list(rec.scene_frame)
            answer_order = list(rec.answer_order)
            errors = list(rec.errors)
            samples = list(rec.samples)
            lost_times, pauses = list(rec.lost_times), list(rec.pauses)
            seqs = list(rec.constraint_seqs)
            dropped_answers = rec.dropped_answers
            diag_names = sorted(rec.diag)
        n = len(stamps)
        wall = (t_pub[-1] - t_pub[0]) if n > 1 else float("nan")
        video_s = np.arange(n) / VIDEO_HZ
        lat = np.array([(answers[s][0] - t) * 1000.0 if s in answers else np.nan
                        for s, t in zip(stamps, t_pub)])
        valid = np.array([bool(answers[s][1]) if s in answers else False for s in stamps])
        answered = ~np.isnan(lat)
        image_size = (self.full_width, self.frames[0].left.height)

        def claims(sl):
            """(valid polygon, the scene's truth for that frame) of the frames in ``sl``."""
            return [(polygons[s], self.gt.get(f)) for s, f in zip(stamps[sl], scene_frame[sl]) if s in polygons]

        # per minute of video
        rows = []
        per_min = int(60 * VIDEO_HZ)
        for m in range(int(math.ceil(n / per_min))):
            sl = slice(m * per_min, min(n, (m + 1) * per_min))
            t_lo, t_hi = t_pub[sl.start] - self.t0, t_pub[sl.stop - 1] - self.t0
            ss = [s for s in samples if t_lo <= s["t"] <= t_hi + args.sample_period] or samples[-1:]
            row = {"minute": m, "frames": sl.stop - sl.start,
                   "input_hz": (sl.stop - sl.start - 1) / max(1e-9, t_hi - t_lo),
                   "answered": int(answered[sl].sum()), "valid": int(valid[sl].sum()),
                   "latency_p50_ms": percentile(lat[sl][answered[sl]], 50),
                   "latency_p99_ms": percentile(lat[sl][answered[sl]], 99),
                   "errors": sum(1 for e in errors if t_lo <= e[0] - self.t0 <= t_hi),
                   "load1": float(np.mean([s["load1"] for s in ss])),
                   "rss_mb": {k: round(v, 1) for k, v in ss[-1]["rss_mb"].items()},
                   **ac_quality(claims(sl), image_size)}
            # an invalid constraint has an empty cloud: the size of the valid ones
            points = [s["cloud_points"] for s in ss if s.get("cloud_points")]
            if points:
                row["cloud_points"] = int(np.median(points))
            dt = ss[-1]["t"] - ss[0]["t"] if len(ss) >= 2 else 0.0
            if dt > 0:
                def per_second(key, scale, digits):
                    """Each process's rate of a cumulative counter over the minute's samples."""
                    a, b = ss[0].get(key, {}), ss[-1].get(key, {})
                    return {k: round(scale * (b[k] - a[k]) / dt, digits)
                            for k in b if k in a and None not in (a[k], b[k])}

                row["cpu_pct"] = per_second("cpu_s", 100.0, 1)
                row["minflt_per_s"] = per_second("minflt", 1.0, None)
            rows.append(row)

        if args.answers:
            self.write_answers(Path(args.answers), stamps, scene_frame, fault, answers, polygons, image_size)

        # windows: after warm-up, the first and the last (10 video minutes, or a third of what is left)
        warm = min(n, int(args.warmup_minutes * 60 * VIDEO_HZ))
        win = max(1, min(int(10 * 60 * VIDEO_HZ), (n - warm) // 3))
        first, last = slice(warm, warm + win), slice(n - win, n)

        def window(sl):
            a = answered[sl]
            return {"video_min": [round(sl.start / VIDEO_HZ / 60, 2), round(sl.stop / VIDEO_HZ / 60, 2)],
                    "frames": sl.stop - sl.start, "answered": int(a.sum()), "valid": int(valid[sl].sum()),
                    "latency_p50_ms": percentile(lat[sl][a], 50), "latency_p99_ms": percentile(lat[sl][a], 99),
                    "latency_max_ms": float(np.nanmax(lat[sl])) if a.any() else float("nan"),
                    **ac_quality(claims(sl), image_size, at_most=600)}

        # memory: median of the samples in the first `memory_window_s` after warm-up vs the last ones
        t_warm = (t_pub[warm] - self.t0) if warm < n else samples[-1]["t"]
        after_warm = [s for s in samples if t_warm <= s["t"] <= t_warm + args.memory_window_s]
        at_end = [s for s in samples if s["t"] >= samples[-1]["t"] - args.memory_window_s]
        memory = {}
        for name in self.pids:
            a = [s["rss_mb"][name] for s in after_warm if name in s["rss_mb"]]
            b = [s["rss_mb"][name] for s in at_end if name in s["rss_mb"]]
            if a and b:
                # the 10th percentile of each window: the dense cloud's manager holds a varying number
                # of 2.7 MB images in flight (+-25 MB from one sample to the next); a leak raises the
                # floor under those peaks, which this follows
                a, b = float(np.percentile(a, 10)), float(np.percentile(b, 10))
                memory[name] = {"after_warmup_mb": round(a, 1), "end_mb": round(b, 1),
                                "growth_pct": round(100.0 * (b / a - 1.0), 2)}
        dead = sorted(name for name in self.pids if not samples[-1]["alive"].get(name, False))

        # accounting: every published frame is answered, or counted as dropped by a node
        def count(d, key):
            try:
                return int(float(d.get(key, 0))) if d else 0
            except ValueError:
                return 0

        tr0, dc0 = diag0
        tr1, dc1 = diag1
        acc = {"published": n, "answered": int(answered.sum()),
               "dense_received_left": count(dc1, "received left images") - count(dc0, "received left images"),
               "dense_received_right": count(dc1, "received right images") - count(dc0, "received right images"),
               "dense_synchronized": count(dc1, "synchronized sets") - count(dc0, "synchronized sets"),
               "dense_processed": count(dc1, "processed pairs") - count(dc0, "processed pairs"),
               "dense_dropped": count(dc1, "dropped pairs") - count(dc0, "dropped pairs"),
               "dense_dropped_by_reason": {k[len("dropped: "):]: count(dc1, k) - count(dc0, k)
                                           for k in (dc1 or {}) if k.startswith("dropped: ")},
               # the nodelet's count, not a subscriber's: at the input's rate the publisher's queue
               # of one may skip a message for a slow subscriber (the tracker counts its gaps)
               "rectified_out": count(dc1, "rectified left images") - count(dc0, "rectified left images"),
               "tracker_received": count(tr1, "received") - count(tr0, "received"),
               "tracker_dropped": count(tr1, "dropped") - count(tr0, "dropped"),
               "tracker_dropped_answered": dropped_answers,
               "tracker_lost_in_transport": (count(tr1, "dropped_in_transport")
                                             - count(tr0, "dropped_in_transport")),
               "dense_lost_before_callback": max(
                   count(dc1, f"lost before the callback: {side} images")
                   - count(dc0, f"lost before the callback: {side} images") for side in ("left", "right")),
               "dense_never_paired": (count(dc1, "left images never paired")
                                      - count(dc0, "left images never paired")),
               # the rectified image's own path: the left image with its camera_info, no right image
               "dense_left_pairs": count(dc1, "left pairs") - count(dc0, "left pairs"),
               "dense_left_refused": count(dc1, "left images refused") - count(dc0, "left images refused"),
               "tracker_bad": (count(tr1, "bad_image") + count(tr1, "size_change")
                               - count(tr0, "bad_image") - count(tr0, "size_change")),
               # (a restarted node numbers from 0 again: no gap there)
               "constraints_lost_in_transport": sum(max(0, b - a - 1) for a, b in zip(seqs, seqs[1:]))}
        acc["processed_constraints_lost"] = processed_constraints_lost(acc)
        a = acc
        lost_in = {  # frames lost at each stage, and how many of them that stage counted
            # the tracker's input is the rectified left image, made from the left image and its
            # camera_info alone: a frame is lost in the dense cloud's left subscriber queue
            # (queue_size), in the left image's pairing with its camera_info, or refused
            "dense cloud subscribers (published, not received)": a["published"] - a["dense_received_left"],
            "left pairing (received, no camera_info of its stamp)":
                a["dense_received_left"] - a["dense_left_pairs"],
            "dense cloud (paired, no rectified image)": a["dense_left_pairs"] - a["rectified_out"],
            "tracker subscriber (rectified, never reached the tracker's mailbox)":
                a["rectified_out"] - a["tracker_received"] - a["tracker_dropped"],
            "tracker mailbox (dropped, newest wins)": a["tracker_dropped"],
            "tracker (processed, no constraint)": a["tracker_received"] - a["answered"],
        }
        counted = {  # by the nodes' own counters (header.seq gaps, the synchronizer's leftovers)
            "dense cloud subscribers (published, not received)": a["dense_lost_before_callback"],
            # ExactTime drops an image whose camera_info never comes, uncounted: the difference is
            # the count, as for the stereo synchronizer's "left images never paired"
            "left pairing (received, no camera_info of its stamp)":
                a["dense_received_left"] - a["dense_left_pairs"],
            "dense cloud (paired, no rectified image)": a["dense_left_refused"],
            "tracker subscriber (rectified, never reached the tracker's mailbox)": a["tracker_lost_in_transport"],
            "tracker mailbox (dropped, newest wins)": a["tracker_dropped"],
            "tracker (processed, no constraint)": a["tracker_bad"] + a["processed_constraints_lost"],
        }
        acc["lost_by_stage"] = lost_in
        # the dense cloud's own books: every synchronized pair was processed or dropped with a reason
        acc["dense_books_difference"] = a["dense_synchronized"] - a["dense_processed"] - (
            a["dense_dropped"] - a["dense_dropped_by_reason"].get("inputs never synchronized", 0))
        acc["unaccounted"] = int(sum(max(0, lost_in[k] - counted[k]) for k in lost_in))

        # newest wins: constraints come in stamp order (no old frame answered after a newer one),
        # and the last frame published is answered
        out_of_order = sum(1 for x, y in zip(answer_order, answer_order[1:]) if y < x)
        unexpected, expected = [], []
        patterns = list(EXPECTED_ERRORS["overload"])
        if faults_done.get("bad_pair"):
            patterns += EXPECTED_ERRORS["bad_pair"]
        for t, node, msg in errors:
            (expected if any(p in msg for p in patterns) else unexpected).append(
                {"t": round(t - self.t0, 2), "node": node, "msg": msg[:300]})
        return {
            "args": {k: v for k, v in vars(args).items() if k != "launch_args"},
            "frames_in_scene": len(self.frames), "published": n, "video_minutes": n / VIDEO_HZ / 60.0,
            "wall_s": wall, "input_hz": (n - 1) / wall if n > 1 else float("nan"),
            "answered_hz": float(answered.sum()) / wall if n > 1 else float("nan"),
            "latency_p50_ms": percentile(lat[answered], 50), "latency_p99_ms": percentile(lat[answered], 99),
            "latency_max_ms": float(np.nanmax(lat)) if answered.any() else float("nan"),
            "tracker_ms_p50": percentile([v[3] for v in answers.values()], 50),
            "tracker_ms_p99": percentile([v[3] for v in answers.values()], 99),
            "first_window": window(first), "last_window": window(last),
            "memory": memory, "dead_nodes": dead, "pids": self.pids, "accounting": acc,
            "answers_out_of_order": out_of_order, "last_frame_answered": bool(n and answered[-1]),
            "faults": faults_done, "diagnostics_seen": diag_names,
            # the watchdog's "lost" messages in an injected pause (up to 0.5 s after it), and others
            "watchdog_lost_in_pauses": sum(1 for p in pauses if any(p[0] <= t <= p[1] + 0.5 for t in lost_times)),
            "watchdog_lost_other": sum(1 for t in lost_times if not any(p[0] <= t <= p[1] + 0.5 for p in pauses)),
            "errors_expected": len(expected), "errors_expected_kinds": kinds(expected),
            "errors_unexpected": unexpected,
            "minutes": rows,
        }

    def write_answers(self, path: Path, stamps, scene_frame, fault, answers, polygons, image_size):
        """One JSON line per published frame: what came back for it, and how good it was."""
        from softtrack.evaluation import metrics
        from softtrack.geometry import polygon_area

        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w") as f:
            for k, (s, i, why) in enumerate(zip(stamps, scene_frame, fault)):
                line = {"k": k, "video_s": round(k / VIDEO_HZ, 2), "scene_frame": i, "fault": why}
                if s in answers:
                    _, valid, phase, ms, reinits, live = answers[s]
                    line.update(phase=phase, valid=valid, ms=round(ms, 1), reinits=reinits, live=live)
                    truth = self.gt.get(i)
                    line["visibility"] = truth.visibility if truth is not None else None
                    if s in polygons:
                        line["ac_kpx"] = round(polygon_area(polygons[s].astype(np.float64)) / 1000.0, 2)
                        if truth is not None and truth.present:
                            line["jaccard"] = round(metrics.jaccard(polygons[s], truth.polygon, image_size), 3)
                f.write(json.dumps(line) + "\n")


# ---------------------------------------------------------------------------------------- verdict
def processed_constraints_lost(acc: dict) -> int:
    """Constraints of processed frames lost between the tracker node and the driver. The
    header.seq gaps count every constraint message lost, the answers of the frames the tracker's
    mailbox dropped too (published back to back with the next frame's answer, they are the likelier
    to overflow the publisher's queue): those are the dropped frames whose answer never came."""
    dropped_unanswered = max(0, acc.get("tracker_dropped", 0)
                             - acc.get("tracker_dropped_answered", acc.get("tracker_dropped", 0)))
    return max(0, acc.get("constraints_lost_in_transport", 0) - dropped_unanswered)


def tracker_books_difference(acc: dict) -> int:
    """Frames the tracker node processed without a constraint reaching the driver, less those
    counted: bad images and their constraints lost in transport (the seq gaps less the dropped
    frames' answers that never came; 0 when the books close)."""
    return (acc["lost_by_stage"]["tracker (processed, no constraint)"] - acc["tracker_bad"]
            - processed_constraints_lost(acc))


#: the last window's valid constraints fail the soak when so few would come this rarely (one-sided
#: binomial probability) had their share of the answers been ``min_valid_ratio`` x the first window's
VALID_DROP_P = 0.01


def binomial_cdf(k: int, n: int, p: float) -> float:
    """P(X <= k) for X ~ Binomial(n, p)."""
    if p <= 0.0:
        return 1.0
    if p >= 1.0:
        return 1.0 if k >= n else 0.0
    return min(1.0, sum(math.exp(math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1)
                                 + i * math.log(p) + (n - i) * math.log1p(-p)) for i in range(0, min(k, n) + 1)))


def too_few_valid(first: dict, last: dict, ratio: float) -> bool:
    """Whether the last window's valid constraints are too few: none at all, or significantly fewer
    (p < VALID_DROP_P) than ``ratio`` x the first window's share of valid answers would give. By
    share of the answers, and as a count test: under 2x overload on a slow host a window has
    50-70 answers and 5-25 valid ones (overload.test, 22 Dec 2026), where a fixed ratio of two such
    counts failed the same code one run in three (valid 1 of 56 after 12 of 59)."""
    if last["valid"] == 0:
        return True  # the AC must be held at some time of a window in which it is visible
    if not first["answered"] or not last["answered"]:
        return False
    share = ratio * first["valid"] / first["answered"]
    return binomial_cdf(last["valid"], last["answered"], share) < VALID_DROP_P


def judge(s: dict, args) -> List[str]:
    """The soak's criteria; each failure is one line.  Bounds are arguments (the CI version relaxes
    them): memory growth, latency p99 and the last window against the first, no unexpected error,
    no dead node, valid constraints in the last window that match the scene's truth, the accounting
    closing up."""
    fails = []
    for name, m in s["memory"].items():
        # a floor of a few MB: small processes' RSS moves by allocator pages, not by leaks
        if m["end_mb"] - m["after_warmup_mb"] > max(args.max_memory_growth / 100.0 * m["after_warmup_mb"],
                                                    args.memory_floor_mb):
            fails.append(f"memory of {name} grew {m['growth_pct']:+.1f} % ({m['after_warmup_mb']:.0f} -> "
                         f"{m['end_mb']:.0f} MB), bound {args.max_memory_growth} %")
    if s["dead_nodes"]:
        fails.append("nodes died: " + ", ".join(s["dead_nodes"]))
    if s["errors_unexpected"]:
        fails.append(f"{len(s['errors_unexpected'])} unexpected ERROR messages, first: "
                     f"{s['errors_unexpected'][0]}")
    f, l = s["first_window"], s["last_window"]
    if not l["answered"] or not (l["latency_p99_ms"] <= args.max_p99_ms):
        fails.append(f"latency p99 of the last window {l['latency_p99_ms']:.0f} ms > {args.max_p99_ms} ms")
    for q, slack in (("latency_p50_ms", args.latency_slack_ms / 2), ("latency_p99_ms", args.latency_slack_ms)):
        if not (l[q] <= args.latency_ratio * f[q] + slack):
            fails.append(f"{q} grew from the first window ({f[q]:.1f}) to the last ({l[q]:.1f}): more than "
                         f"x{args.latency_ratio} + {slack:.0f} ms")
    if f["frames"] and too_few_valid(f, l, args.min_valid_ratio):
        fails.append(f"valid constraints in the last window: {l['valid']} of {l['answered']} answered (first "
                     f"window {f['valid']} of {f['answered']}; bound: not significantly below "
                     f"{args.min_valid_ratio:g}x the first window's share, p < {VALID_DROP_P:g})")
    for name, w in (("first", f), ("last", l)):
        # a valid constraint must be the right one: drift or a wrong re-initialization shows here
        j = w.get("jaccard_mean", float("nan"))
        if args.min_jaccard and math.isfinite(j) and j < args.min_jaccard:
            fails.append(f"mean Jaccard of the valid constraints against the scene's truth in the {name} window: "
                         f"{j:.3f} < {args.min_jaccard} (median AC {w['ac_area_kpx']:.1f} kpx)")
    acc = s["accounting"]
    if acc["unaccounted"] > max(args.max_unaccounted, args.max_unaccounted_pct / 100.0 * acc["published"]):
        fails.append(f"{acc['unaccounted']} of {acc['published']} frames neither answered nor counted as "
                     f"dropped: {acc['lost_by_stage']}")
    if abs(acc["dense_books_difference"]) > 2:
        fails.append(f"the dense cloud's books do not close: synchronized - processed - dropped = "
                     f"{acc['dense_books_difference']}")
    # a frame processed without a constraint is a bad image or a constraint lost on its way here (a
    # rospy publisher queue overflowing while the driver, busy publishing at 80-125 Hz, reads late;
    # a header.seq gap), both counted, or unaccounted
    if abs(tracker_books_difference(acc)) > max(args.max_unaccounted,
                                                args.max_unaccounted_pct / 100.0 * acc["published"]):
        fails.append(f"the tracker node processed {acc['tracker_received']} frames, answered {acc['answered']}"
                     f" and counted {acc['tracker_bad']} bad")
    if s["answers_out_of_order"]:
        fails.append(f"{s['answers_out_of_order']} constraints came for an older frame than the previous one")
    if not s["last_frame_answered"]:
        fails.append("the last frame published was not answered (the newest frame must win)")
    if s["watchdog_lost_in_pauses"] < s["faults"].get("pause", 0):
        fails.append(f"the watchdog marked the constraint lost in {s['watchdog_lost_in_pauses']} of "
                     f"{s['faults']['pause']} input pauses")
    return fails


def print_summary(s: dict, fails: List[str]) -> None:
    f, l, acc = s["first_window"], s["last_window"], s["accounting"]
    print(f"soak: {s['video_minutes']:.1f} min of video ({s['published']} frames of a {s['frames_in_scene']}-frame "
          f"scene, ping-pong) in {s['wall_s'] / 60:.1f} min wall: input {s['input_hz']:.1f} Hz, constraints "
          f"{s['answered_hz']:.1f} Hz")
    print(f"latency, left image published -> ActiveConstraint received: median {s['latency_p50_ms']:.1f} ms, "
          f"p99 {s['latency_p99_ms']:.1f} ms, max {s['latency_max_ms']:.1f} ms; the tracker's own time: median "
          f"{s['tracker_ms_p50']:.1f} ms, p99 {s['tracker_ms_p99']:.1f} ms")
    for name, w in (("first", f), ("last", l)):
        print(f"  {name} window (video min {w['video_min'][0]}-{w['video_min'][1]}): p50 "
              f"{w['latency_p50_ms']:.1f} ms, p99 {w['latency_p99_ms']:.1f} ms, max {w['latency_max_ms']:.1f} ms; "
              f"answered {w['answered']} / {w['frames']}, valid {w['valid']}"
              + (f"; AC {w['ac_area_kpx']:.1f} kpx, mean Jaccard {w['jaccard_mean']:.3f}, valid while "
                 f"absent {w['valid_while_absent']}" if "jaccard_mean" in w else ""))
    print("memory (RSS, 10th percentile of the samples after warm-up -> at the end):")
    for name, m in sorted(s["memory"].items()):
        print(f"  {name:34s} {m['after_warmup_mb']:8.1f} -> {m['end_mb']:8.1f} MB ({m['growth_pct']:+.2f} %)")
    tot0 = sum(m["after_warmup_mb"] for m in s["memory"].values())
    tot1 = sum(m["end_mb"] for m in s["memory"].values())
    if tot0:
        print(f"  {'all nodes':34s} {tot0:8.1f} -> {tot1:8.1f} MB ({100 * (tot1 / tot0 - 1):+.2f} %)")
    print(f"frames: published {acc['published']}, answered {acc['answered']}; dense cloud: received "
          f"{acc['dense_received_left']} left, {acc['dense_received_right']} right, synchronized {acc['dense_synchronized']}, left pairs "
          f"{acc['dense_left_pairs']}, rectified out {acc['rectified_out']} (left refused "
          f"{acc['dense_left_refused']}), pairs dropped {acc['dense_dropped']} {acc['dense_dropped_by_reason']}; tracker: "
          f"received {acc['tracker_received']}, dropped {acc['tracker_dropped']} (answered as dropped "
          f"{acc.get('tracker_dropped_answered', 0)}), bad {acc['tracker_bad']}, "
          f"constraints lost on the way here (header.seq gaps) {acc.get('constraints_lost_in_transport', 0)}")
    for stage, k in acc["lost_by_stage"].items():
        if k:
            print(f"  lost in {stage}: {k}")
    print(f"  unaccounted (neither answered nor counted as dropped): {acc['unaccounted']} "
          f"({100.0 * acc['unaccounted'] / max(1, acc['published']):.1f} %); the dense cloud's books "
          f"(synchronized - processed - dropped): {acc['dense_books_difference']}")
    print(f"faults injected: {s['faults']}; input pauses the watchdog marked lost: {s['watchdog_lost_in_pauses']}; "
          f"watchdog 'lost' messages while input came: {s['watchdog_lost_other']}; ERROR messages:"
          f" {s['errors_expected']} expected (overload/injected), {len(s['errors_unexpected'])} unexpected; "
          f"dead nodes: {s['dead_nodes'] or 'none'}")
    if s["errors_expected_kinds"]:
        print("  expected ERROR messages (logging is throttled: not one per frame): " + "; ".join(
            f"{k} x{v}" for k, v in s["errors_expected_kinds"].items()))
    print("verdict: " + ("PASS" if not fails else "FAIL\n  " + "\n  ".join(fails)))


def print_minutes(s: dict, every: int = 1) -> None:
    """The per-minute rows of a summary as a markdown table (`--table SOAK.json`)."""
    names = sorted(s["memory"])
    short = {n: n.rsplit("/", 1)[-1] for n in names if s["memory"][n]["after_warmup_mb"] > 50}
    print("| video min | input Hz | answered | valid | latency p50 ms | p99 ms | errors | load | "
          + " | ".join(f"{v} MB" for v in short.values())
          + " | tracker CPU % | AC kpx | Jaccard | cloud points | driver CPU % | driver faults/s |")
    print("|" + "---|" * (14 + len(short)))
    for r in s["minutes"]:
        if r["minute"] % every and r["minute"] != len(s["minutes"]) - 1:
            continue
        cpu = r.get("cpu_pct", {}).get("(driver)", float("nan"))
        faults = r.get("minflt_per_s", {}).get("(driver)", float("nan"))
        tracker_cpu = r.get("cpu_pct", {}).get(TRACKER_NODE, float("nan"))
        area, jaccard = r.get("ac_area_kpx", float("nan")), r.get("jaccard_mean", float("nan"))
        print(f"| {r['minute'] + 1} | {r['input_hz']:.1f} | {r['answered']} | {r['valid']} | "
              f"{r['latency_p50_ms']:.1f} | {r['latency_p99_ms']:.0f} | {r['errors']} | {r['load1']:.1f} | "
              + " | ".join(f"{r['rss_mb'].get(n, float('nan')):.0f}" for n in short)
              + f" | {tracker_cpu:.0f} | {area:.1f} | {jaccard:.2f} | {r.get('cloud_points', '')} | "
              f"{cpu:.0f} | {faults:.0f} |")


# ---------------------------------------------------------------------------------------- main
def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default=str(REPO / "build" / "soak" / "exp5_250"),
                    help="a simulator scene folder with scene.bag and polygon.json (made when missing)")
    ap.add_argument("--scenario", default="exp5")
    ap.add_argument("--frames", type=int, default=250, help="frames to simulate when the scene is missing")
    ap.add_argument("--rate", type=float, default=50.0, help="input rate, Hz (video is 25 Hz)")
    ap.add_argument("--right-offset-ms", type=float, default=4.0,
                    help="the right camera's stamp after the left's (4 ms as in the simulator's bags; the "
                         "synchronizer's max_stamp_difference must be at least this and below one period "
                         "minus this, so a faster --rate needs a smaller offset)")
    ap.add_argument("--video-minutes", type=float, default=60.0)
    ap.add_argument("--warmup-minutes", type=float, default=None,
                    help=f"video minutes left out before the first window (default {DEFAULT_WARMUP_MINUTES:g}, "
                         "or half of a shorter run); must be shorter than the run")
    ap.add_argument("--faults", action="store_true", help="inject faults (pause, bad pair, force_reinit)")
    ap.add_argument("--fault-every", type=float, default=60.0, help="video seconds between faults")
    ap.add_argument("--pause-s", type=float, default=1.0)
    ap.add_argument("--drain-s", type=float, default=3.0)
    ap.add_argument("--sample-period", type=float, default=2.0, help="wall seconds between RSS samples")
    ap.add_argument("--memory-window-s", type=float, default=60.0,
                    help="wall seconds of samples for 'after warm-up' and 'at the end' (median)")
    ap.add_argument("--max-memory-growth", type=float, default=5.0, help="percent")
    ap.add_argument("--memory-floor-mb", type=float, default=3.0)
    ap.add_argument("--max-p99-ms", type=float, default=1000.0)
    ap.add_argument("--latency-ratio", type=float, default=1.5)
    ap.add_argument("--latency-slack-ms", type=float, default=40.0)
    ap.add_argument("--min-valid-ratio", type=float, default=0.5)
    ap.add_argument("--min-jaccard", type=float, default=0.7,
                    help="mean Jaccard of the valid constraints against the scene's truth, in the first and "
                         "the last window (0 = no check; ~0.9 on exp5 when tracking is right)")
    ap.add_argument("--max-unaccounted", type=int, default=5,
                    help="frames neither answered nor counted as dropped: at most this many, or")
    ap.add_argument("--max-unaccounted-pct", type=float, default=0.2, help="this percent of those published")
    ap.add_argument("--json", default=None, help="write the summary and per-minute rows here")
    ap.add_argument("--answers", default=None, metavar="ANSWERS.jsonl",
                    help="write one line per published frame here: the constraint that came back for it "
                         "(phase, validity, AC area, Jaccard against the scene's truth)")
    ap.add_argument("--use-running-graph", action="store_true",
                    help="use the master and dvrk.launch already running (rostests)")
    ap.add_argument("--log", default=None, help="roslaunch output (default: next to --json, or build/soak)")
    ap.add_argument("--table", default=None, metavar="SOAK.json",
                    help="print the summary and per-minute table of an earlier run's JSON, and exit")
    ap.add_argument("--table-every", type=int, default=1, help="every n-th minute in --table")
    ap.add_argument("launch_args", nargs="*", help="more dvrk.launch arguments")
    return ap


def resolve_warmup(video_minutes: float, warmup_minutes=None) -> float:
    """The warm-up, in video minutes, of a run of ``video_minutes``: ``warmup_minutes`` when given,
    which must leave part of the run after it (ValueError saying so otherwise); by default
    DEFAULT_WARMUP_MINUTES, or half of a run shorter than twice that.  A run no longer than its
    warm-up has empty windows: `--video-minutes 5` used to run 3 minutes and then fail on them."""
    if not video_minutes > 0:
        raise ValueError(f"--video-minutes must be > 0, not {video_minutes:g}")
    if warmup_minutes is None:
        return min(DEFAULT_WARMUP_MINUTES, video_minutes / 2.0)
    if not 0 <= warmup_minutes < video_minutes:
        raise ValueError(f"--warmup-minutes {warmup_minutes:g} leaves nothing of a {video_minutes:g}-minute "
                         f"run to judge: it must be shorter than --video-minutes")
    return warmup_minutes


def soak(args) -> tuple:
    """Runs one soak with a ROS node already initialized; returns (summary, failures)."""
    args.warmup_minutes = resolve_warmup(args.video_minutes, args.warmup_minutes)
    scene = Path(args.scene).resolve()
    keep_big_buffers_on_the_heap()  # before the frames: they are 2.7 MB buffers too
    frames = load_frames(scene / "scene.bag")
    log(f"{len(frames)} frames of {scene} in memory; {args.video_minutes} min of video at {args.rate} Hz")
    gt = None
    if (scene / "gt.jsonl").exists():  # the simulator's truth: how good the constraints stay
        from softtrack.evaluation.records import load_gt

        gt = load_gt(scene / "gt.jsonl")
    runner = Soak(frames, args, gt)
    summary = runner.run()
    fails = judge(summary, args)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1, default=float))
    return summary, fails


def main(argv=None) -> int:
    args = parser().parse_intermixed_args(argv)
    if args.table:
        summary = json.loads(Path(args.table).read_text())
        print_summary(summary, judge(summary, argparse.Namespace(**{**vars(args), **{
            k: v for k, v in summary["args"].items() if k not in ("table", "table_every")}})))
        print_minutes(summary, args.table_every)
        return 0
    if args.rate <= 0 or not 0 <= args.right_offset_ms < 1000.0 / args.rate:
        print(f"softtrack soak: --rate must be > 0 and --right-offset-ms in [0, one period); got "
              f"{args.rate} Hz and {args.right_offset_ms} ms", file=sys.stderr)
        return 2
    try:  # refused now, not after the run
        args.warmup_minutes = resolve_warmup(args.video_minutes, args.warmup_minutes)
    except ValueError as exc:
        print(f"softtrack soak: {exc}", file=sys.stderr)
        return 2
    for out in (args.json, args.answers):  # refused now, not after half an hour of run
        if out:
            try:
                Path(out).parent.mkdir(parents=True, exist_ok=True)
                Path(out).touch()
            except OSError as exc:
                print(f"softtrack soak: cannot write {out}: {exc.strerror or exc}", file=sys.stderr)
                return 2
    problem = workspace_problem()
    if problem:
        print(f"softtrack soak: {problem}", file=sys.stderr)
        return 2
    scene = Path(args.scene).resolve()
    ensure_scene(scene, args.scenario, args.frames)
    procs = Processes()
    try:
        if not args.use_running_graph:
            meta = json.loads((scene / "scene.json").read_text())
            port = free_port()
            os.environ["ROS_MASTER_URI"] = f"http://localhost:{port}"
            log_path = Path(args.log or (Path(args.json).with_suffix(".roslaunch.log") if args.json
                                         else REPO / "build" / "soak" / "roslaunch.log"))
            log_path.parent.mkdir(parents=True, exist_ok=True)
            launch = ["roslaunch", "softtrack", "dvrk.launch", f"initial_polygon:={scene / 'polygon.json'}",
                      "rectified:=true", "rviz:=false", "respawn:=false",
                      f"camera_frame:={meta['image_frame_ids'][0].lstrip('/')}"] + list(args.launch_args)
            log(f"roslaunch on {os.environ['ROS_MASTER_URI']} (log {log_path})")
            procs.start(launch, env=dict(os.environ), stdout=open(log_path, "w"), stderr=subprocess.STDOUT)
            import rosgraph

            deadline = time.time() + 60
            while not rosgraph.is_master_online() and time.time() < deadline:
                time.sleep(0.5)
        import rospy

        rospy.init_node("softtrack_soak", disable_signals=True)
        summary, fails = soak(args)
        rospy.signal_shutdown("soak over")
    except KeyboardInterrupt:  # Ctrl-C: one line, and the pipeline this run started is stopped
        print("softtrack soak: interrupted; no verdict", file=sys.stderr)
        return 130
    finally:
        procs.stop_all()
    print_summary(summary, fails)
    return 1 if fails else 0


if __name__ == "__main__":
    sys.exit(main())
