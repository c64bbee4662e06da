"""Replays a simulator bag through ``dvrk.launch`` and records what a user sees: `make demo` and the
end-to-end latency benchmark.

    python -m softtrack.drivers.replay demo  [--scene DIR] [--out demo] [--rate R]
    python -m softtrack.drivers.replay bench [--scene DIR] [--rate 1.0]

Run inside the catkin workspace's environment (`source build/catkin_ws/devel/setup.bash`); the
Makefile targets do that.  It starts its own ROS master (roslaunch on a private port) and, when no
display is set, its own Xvfb; it stops exactly the processes it started.

Outputs of ``demo`` in OUT: ``constraint.bag`` (the recorded /softtrack/constraint topic),
``constraint.jsonl`` (the same in `softtrack track`'s format, polygons in full-resolution pixels,
one line per bag frame: frames without an ActiveConstraint are written as phase "dropped"),
``report/`` (`softtrack evaluate` against the bag's ground truth), ``overlay.mp4`` (the surgeon's
overlay as published) and ``rviz.png`` (a screenshot of rviz).  ``bench`` prints the latency from
a raw left image's arrival to its ActiveConstraint (wall clock, median and p99) and the rate of
constraint messages against input frames, and writes ``latency.jsonl`` in OUT: one line per input
frame in arrival order (``stamp_ns``, ``arrival_s`` from the first frame, ``rectified_ms`` and
``latency_ms`` from its arrival, or null when there was none, ``phase``, ``tracker_ms``), to see
where in the bag a run's slowest frames were.  Before it starts anything, ``bench`` reads the bag
once into the page cache (when it fits in half the available memory), so that the disk is not part
of what it measures.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from softtrack.bench import host_line, host_reference_ms
from softtrack.ros.graph import workspace_problem
from softtrack.ros.xvfb import start_xvfb

REPO = Path(__file__).resolve().parents[3]


def log(msg: str) -> None:
    print(f"[softtrack replay] {msg}", file=sys.stderr, flush=True)


def ensure_scene(scene: Path, scenario: str, frames) -> None:
    if (scene / "scene.bag").exists() and (scene / "gt.jsonl").exists():
        return
    log(f"simulating {scenario} into {scene} (once)")
    cmd = [sys.executable, "-m", "softtrack", "simulate", scenario, "--out", str(scene), "--bag"]
    if frames:
        cmd += ["--frames", str(frames)]
    subprocess.run(cmd, check=True)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Processes:
    """The processes this run started, each stopped by its own PID (process group) at the end."""

    def __init__(self):
        self.procs = []

    def start(self, cmd, **kw):
        return self.adopt(subprocess.Popen(cmd, start_new_session=True, **kw))

    def adopt(self, p):
        """Stop ``p`` (started in a session of its own) with the others."""
        self.procs.append(p)
        return p

    def stop_all(self):
        for p in reversed(self.procs):
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGINT)
                except ProcessLookupError:
                    continue
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)
                    p.wait(5)


def available_memory_bytes() -> int:
    """MemAvailable of /proc/meminfo (0 where there is none)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def read_into_page_cache(path: Path, available_bytes=None, max_share: float = 0.5):
    """Reads ``path`` once so that its pages are in the page cache; returns the seconds it took,
    or None (nothing read) when the file is larger than ``max_share`` of the available memory
    (``available_bytes``, default MemAvailable): the cache could not keep it anyway.

    A bag read from disk while it plays costs the machine the benchmark measures CPU time (page
    cache fills, block interrupts) on the side of the camera, not of the pipeline: on 14 Dec 2026,
    with the caches dropped first, one run's p99 was 66.9 ms against 28.5-30.3 ms warm."""
    size = path.stat().st_size
    available = available_memory_bytes() if available_bytes is None else available_bytes
    if size > max_share * available:
        return None
    t0 = time.perf_counter()
    with open(path, "rb", buffering=0) as f:
        buf = bytearray(8 << 20)
        while f.readinto(buf):
            pass
    return time.perf_counter() - t0


#: a run ends when no frame has played this long after it started: the bag gate (softtrack.ros.
#: bag_gate) gives up after its ~timeout, 120 s, and keeps the bag paused
NOT_PLAYED_S = 150.0


def screenshot_is_not_blank(path: Path) -> bool:
    import cv2

    img = cv2.imread(str(path))
    return img is not None and float(img.std()) > 5.0


def file_answer(store: dict, stamp_ns: int, received: float, m) -> None:
    """Keeps one ActiveConstraint ``m`` (received at ``received``, perf_counter s) in ``store``, a
    dict of dicts by stamp: ``answers``, the tracker node's answer to its image; ``dropped``, its
    answer to an image it had no time for (never valid: not an answer of the tracker's, kept apart
    from the latency figures); ``watchdog``, the watchdog's "lost", about no image. The watchdog
    stamps ROS time now, which a bag the gate holds paused keeps at a frame's stamp: filed with the
    answers, it replaced frame 0's "init" (make demo, 22 Dec, a host 4x slower than usual)."""
    kind = {"dropped": "dropped", "lost": "watchdog"}.get(m.phase, "answers")
    store[kind][stamp_ns] = (received, m)


def run(args) -> int:
    scene = Path(args.scene).resolve()
    ensure_scene(scene, args.scenario, args.frames)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    meta = json.loads((scene / "scene.json").read_text())
    camera_frame = meta["image_frame_ids"][0].lstrip("/")
    gt = [json.loads(l) for l in (scene / "gt.jsonl").read_text().splitlines() if l.strip()]

    env = dict(os.environ)
    env["ROS_MASTER_URI"] = f"http://localhost:{free_port()}"
    os.environ["ROS_MASTER_URI"] = env["ROS_MASTER_URI"]
    procs = Processes()
    want_rviz = args.command == "demo"
    if not want_rviz:
        bag = scene / "scene.bag"
        took = read_into_page_cache(bag)
        log(f"{bag.name} ({bag.stat().st_size / 1e9:.2f} GB) read into the page cache in {took:.1f} s, so "
            "that playing it does not read the disk" if took is not None else
            f"{bag.name} is larger than half the available memory: not read ahead, so the disk reads of "
            "its playback are part of what is measured")
    reference_before = None if want_rviz else host_reference_ms()  # before anything is started
    try:
        if want_rviz and not env.get("DISPLAY"):
            try:
                xvfb, env["DISPLAY"] = start_xvfb()  # a free display, ready when this returns
            except RuntimeError as e:
                print(f"softtrack {args.command}: {e}", file=sys.stderr)
                return 2
            procs.adopt(xvfb)
        launch = ["roslaunch", "softtrack", "dvrk.launch", f"bag:={scene / 'scene.bag'}",
                  f"initial_polygon:={scene / 'polygon.json'}", "rectified:=true",
                  f"rviz:={'true' if want_rviz else 'false'}", f"camera_frame:={camera_frame}",
                  f"bag_rate:={args.rate}", "respawn:=false",
                  "rviz_args:=--opengl 210"] + list(args.launch_args)
        log(f"roslaunch on {env['ROS_MASTER_URI']}" + (f", DISPLAY={env.get('DISPLAY')}" if want_rviz else ""))
        procs.start(launch, env=env, stdout=open(out / "roslaunch.log", "w"), stderr=subprocess.STDOUT)
        if want_rviz:
            procs.start(["rosbag", "record", "-O", str(out / "constraint.bag"), "/softtrack/constraint"],
                        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        figures = record(out, gt, env, want_rviz, args)
    finally:
        procs.stop_all()
    if want_rviz:
        return score(out, scene, figures)
    # "after" is taken right after the launched processes were stopped (on 14 Dec 2026 it read
    # higher than "before" in 14 of 21 runs): "before" is the one to compare runs by
    print(f"{host_line(reference_before)} before the run, {host_reference_ms():.2f} ms after it")
    print_latency(figures)
    rows = out / "latency.jsonl"
    rows.write_text("".join(json.dumps(r) + "\n" for r in latency_rows(figures)))
    print(f"per-frame latency: {rows}")
    return 0


def latency_rows(figures) -> list:
    """One dict per input frame, in arrival order: its stamp, arrival (s from the first), the
    latency to its rectified image and to its ActiveConstraint (ms, None when none came), and its
    answer's phase ("dropped" for a frame the tracker node had no time for, None when no answer)."""
    arrivals, answers, rect = figures["arrivals"], figures["answers"], figures.get("rectified", {})
    dropped = figures.get("dropped", {})  # answered by the tracker node as "dropped": no latency
    if not arrivals:
        return []
    t0 = min(arrivals.values())
    rows = []
    for stamp, t_in in sorted(arrivals.items(), key=lambda kv: kv[1]):
        answer = answers.get(stamp)
        rows.append({
            "stamp_ns": stamp, "arrival_s": round(t_in - t0, 4),
            "rectified_ms": round((rect[stamp] - t_in) * 1000.0, 2) if stamp in rect else None,
            "latency_ms": round((answer[0] - t_in) * 1000.0, 2) if answer else None,
            "phase": answer[1].phase if answer else ("dropped" if stamp in dropped else None),
            "tracker_ms": round(float(answer[1].processing_ms), 2) if answer else None})
    return rows


def right_camera_lag_ms(left_arrivals: dict, right_arrivals: dict, max_apart_ns: int = 20_000_000) -> list:
    """For each left camera_info (stamp ns -> arrival s), how much later (ms) the right camera's
    camera_info of the same frame arrived: the one whose stamp is nearest, within ``max_apart_ns``
    (the dVRK, and softtrack's simulator bags, stamp the two cameras apart). Frames with no such
    right message are left out."""
    right = np.array(sorted(right_arrivals), dtype=np.int64)
    lags = []
    if len(right) == 0:
        return lags
    for stamp, t_left in sorted(left_arrivals.items()):
        i = int(np.searchsorted(right, stamp))
        near = [j for j in (i - 1, i) if 0 <= j < len(right)]
        j = min(near, key=lambda k: abs(int(right[k]) - stamp))
        if abs(int(right[j]) - stamp) <= max_apart_ns:
            lags.append((right_arrivals[int(right[j])] - t_left) * 1000.0)
    return lags


def record(out: Path, gt, env, want_rviz: bool, args):
    """Listens until the bag is over; returns per-stamp arrival times and constraints."""
    import rospy
    from cv_bridge import CvBridge
    from sensor_msgs.msg import Image

    from softtrack.msg import ActiveConstraint

    rospy.init_node("softtrack_replay", anonymous=True, disable_signals=True)
    lock = threading.Lock()
    store = {"answers": {}, "dropped": {}, "watchdog": {}}
    arrivals, answers, overlay = {}, store["answers"], []
    bridge = CvBridge()
    writer = {"w": None}

    def on_image(m):
        with lock:
            arrivals[m.header.stamp.to_nsec()] = time.perf_counter()

    def on_constraint(m):
        now = time.perf_counter()
        with lock:
            file_answer(store, m.header.stamp.to_nsec(), now, m)

    def on_overlay(m):
        import cv2

        img = bridge.imgmsg_to_cv2(m, "bgr8")
        if writer["w"] is None:
            writer["w"] = cv2.VideoWriter(str(out / "overlay.mp4"), cv2.VideoWriter_fourcc(*"mp4v"),
                                          25.0, (img.shape[1], img.shape[0]))
        writer["w"].write(img)

    # arrival time of each frame: its left camera_info, which the bag publishes with the image (same
    # stamp, next in the bag); subscribing to the 2.7 MB images themselves would load the machine
    # the benchmark measures
    from sensor_msgs.msg import CameraInfo

    rospy.Subscriber("/jhu_daVinci/left/camera_info", CameraInfo, on_image, queue_size=50,
                     tcp_nodelay=True)
    rectified = {}

    def on_rectified(m):  # published by the dense cloud with each rectified image: the split point
        with lock:
            rectified[m.header.stamp.to_nsec()] = time.perf_counter()

    right = {}

    def on_right(m):  # how much later the right camera's frame comes: what the tracker no longer waits for
        with lock:
            right[m.header.stamp.to_nsec()] = time.perf_counter()

    rospy.Subscriber("/jhu_daVinci/right/camera_info", CameraInfo, on_right, queue_size=50, tcp_nodelay=True)
    rospy.Subscriber("/jhu_daVinci/left/camera_info_rect", CameraInfo, on_rectified, queue_size=50,
                     tcp_nodelay=True)
    rospy.Subscriber("/softtrack/constraint", ActiveConstraint, on_constraint, queue_size=200,
                     tcp_nodelay=True)
    diagnostics = {}

    def on_diagnostics(m):
        for st in m.status:
            with lock:
                diagnostics[st.name] = {kv.key: kv.value for kv in st.values}

    from diagnostic_msgs.msg import DiagnosticArray

    rospy.Subscriber("/diagnostics", DiagnosticArray, on_diagnostics, queue_size=20)
    if want_rviz:
        rospy.Subscriber("/softtrack/overlay", Image, on_overlay, queue_size=5, buff_size=2 ** 24)
    start = time.time()
    shot_taken = False

    def take_screenshot() -> bool:
        shot = out / "rviz.png"
        subprocess.run(["import", "-window", "root", str(shot)], env=env, check=False)
        taken = screenshot_is_not_blank(shot)
        log(f"rviz screenshot {'taken' if taken else 'blank, retrying'}: {shot}")
        return taken

    last, still = -1, 0
    while time.time() - start < args.timeout:
        time.sleep(1.0)
        with lock:
            n = len(answers)
            played = len(arrivals)
        if want_rviz and not shot_taken and n > 0.4 * len(gt):
            shot_taken = take_screenshot()
        # answers have stopped coming only once the bag plays: before that (the gate keeps it
        # paused while the tracker node warms up: 10.4 s on a host 4x slower than usual) the one
        # answer may be the watchdog's "lost", and the run ended before the first frame was played
        still = still + 1 if n == last and n > 0 and played > 0 else 0
        last = n
        if not played and time.time() - start > NOT_PLAYED_S:
            log(f"the bag has not played in {NOT_PLAYED_S:.0f} s (the pipeline never became ready: see the "
                "bag gate's error above); ending the run")
            break
        if still >= 10:
            break
    if want_rviz and not shot_taken and last > 0:
        # fewer answers than the trigger above (a slow host: 12 of 40 at host_reference_ms 17,
        # 22 Dec): rviz still shows the last overlay
        shot_taken = take_screenshot()
    if writer["w"] is not None:
        writer["w"].release()
    rospy.signal_shutdown("replay over")
    with lock:
        return {"arrivals": dict(arrivals), "answers": dict(answers), "frames": len(gt),
                "screenshot": shot_taken, "diagnostics": dict(diagnostics), "rectified": dict(rectified),
                "right": dict(right), "dropped": dict(store["dropped"]),
                "watchdog": dict(store["watchdog"])}


def score(out: Path, scene: Path, figures) -> int:
    """constraint.jsonl in the tracker's format (full-resolution pixels), then `softtrack evaluate`."""
    meta = json.loads((scene / "scene.json").read_text())
    import rosbag

    with rosbag.Bag(str(scene / "scene.bag")) as bag:  # the frames' stamps, in order
        stamps = [m.header.stamp.to_nsec() for _, m, _ in bag.read_messages(["/softtrack_gt/polygon"])]
    answers = figures["answers"]
    with open(out / "constraint.jsonl", "w") as f:
        for i, s in enumerate(stamps):
            got = answers.get(s)
            if got is None:
                line = {"frame": i, "phase": "dropped", "polygon": None, "reliability": None,
                        "tracker_reliability": None, "trackers": 0, "ms": 0.0}
            else:
                m = got[1]
                k = meta["width"] / float(m.image_width or meta["width"])
                line = {"frame": i, "phase": m.phase,
                        "polygon": [[p.x * k, p.y * k] for p in m.polygon] if m.valid else None,
                        "reliability": m.reliability if m.valid else None,
                        "tracker_reliability": m.tracker_reliability if m.valid else None,
                        "trackers": m.live_trackers, "ms": m.processing_ms}
            f.write(json.dumps(line) + "\n")
    subprocess.run([sys.executable, "-m", "softtrack", "evaluate", str(out / "constraint.jsonl"),
                    "--gt", str(scene / "gt.jsonl"), "--report", str(out / "report")], check=False)
    print_latency(figures)
    log(f"demo outputs in {out}: constraint.bag, constraint.jsonl, report/, overlay.mp4, rviz.png"
        f" (screenshot {'ok' if figures['screenshot'] else 'BLANK'})")
    return 0 if figures["screenshot"] else 1


def print_latency(figures) -> None:
    lat = [(t_ans - figures["arrivals"][s]) * 1000.0 for s, (t_ans, _) in figures["answers"].items()
           if s in figures["arrivals"]]
    n_in, n_out = len(figures["arrivals"]), len(figures["answers"])
    if not lat:
        print("no ActiveConstraint matched an input image")
        return
    lat = np.array(lat)
    proc = np.array([m.processing_ms for _, m in figures["answers"].values()])
    print(f"latency p50/p90/p95/p99: {np.percentile(lat, 50):.1f} / {np.percentile(lat, 90):.1f} / "
          f"{np.percentile(lat, 95):.1f} / {np.percentile(lat, 99):.1f} ms; the tracker's own time per "
          f"frame: median {np.median(proc):.1f} ms, p99 {np.percentile(proc, 99):.1f} ms")
    print(f"end-to-end latency, left image (its camera_info) published -> ActiveConstraint received "
          f"(wall clock): "
          f"median {np.median(lat):.1f} ms, p99 {np.percentile(lat, 99):.1f} ms, max {lat.max():.1f} ms "
          f"over {len(lat)} frames")
    extra = n_out - len(lat)  # answers that match no input frame's stamp
    watchdog = len(figures.get("watchdog", {}))  # its "lost" while no image came, e.g. once the bag is over
    print(f"constraint messages: {len(lat)} for {n_in} input frames ({100.0 * len(lat) / max(1, n_in):.1f} %)"
          + (f", {extra} for no input frame" if extra else "")
          + (f", and {watchdog} from the watchdog (no image came)" if watchdog else ""))
    dropped = [s for s in figures.get("dropped", {}) if s in figures["arrivals"] and s not in figures["answers"]]
    print(f"  frames the tracker node had no time for (answered as dropped, not valid): {len(dropped)}; "
          f"answered either way: {100.0 * (len(lat) + len(dropped)) / max(1, n_in):.1f} % of the input frames")
    rect = figures.get("rectified", {})
    split = [((rect[s] - figures["arrivals"][s]) * 1000.0, (t_ans - rect[s]) * 1000.0)
             for s, (t_ans, _) in figures["answers"].items() if s in figures["arrivals"] and s in rect]
    if split:
        a = np.array(split)
        print(f"  input -> rectified image (bag player, synchronizer, rectification): median "
              f"{np.median(a[:, 0]):.1f} / p99 {np.percentile(a[:, 0], 99):.1f} ms; rectified image -> "
              f"ActiveConstraint (tracker node): median {np.median(a[:, 1]):.1f} / p99 "
              f"{np.percentile(a[:, 1], 99):.1f} ms")
    lag = right_camera_lag_ms(figures["arrivals"], figures.get("right", {}))
    if lag:
        print(f"  right camera_info after the left one (the rectified left image does not wait for it): "
              f"median {np.median(lag):.1f} / p99 {np.percentile(lag, 99):.1f} ms over {len(lag)} frames")
    for name, values in sorted(figures.get("diagnostics", {}).items()):
        if "dense" in name or "tracker" in name:
            keep = {k: v for k, v in values.items() if k in (
                "processed pairs", "dropped pairs", "dropped: busy", "mean matching ms", "received",
                "processed", "dropped", "synchronized sets")}
            print(f"  diagnostics {name}: {keep}")
    by_phase = {}
    for s, (t_ans, m) in figures["answers"].items():
        if s in figures["arrivals"]:
            by_phase.setdefault(m.phase, []).append(((t_ans - figures["arrivals"][s]) * 1000.0,
                                                    m.processing_ms))
    for phase, rows in sorted(by_phase.items()):
        a = np.array(rows)
        print(f"  {phase:>10}: {len(a):4d} frames, latency median {np.median(a[:, 0]):.1f} / p99 "
              f"{np.percentile(a[:, 0], 99):.1f} ms, tracker median {np.median(a[:, 1]):.1f} / p99 "
              f"{np.percentile(a[:, 1], 99):.1f} ms")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=("demo", "bench"))
    ap.add_argument("--scene", default=str(REPO / "demo" / "exp5"))
    ap.add_argument("--scenario", default="exp5")
    ap.add_argument("--frames", type=int, default=None, help="frames to simulate (default: the scenario's)")
    ap.add_argument("--out", default=str(REPO / "demo"))
    ap.add_argument("--rate", type=float, default=None, help="bag rate (demo: 0.5, bench: 1.0)")
    ap.add_argument("--timeout", type=float, default=900.0)
    ap.add_argument("launch_args", nargs="*", help="more dvrk.launch arguments, e.g. tool_distance:=false")
    args = ap.parse_intermixed_args(argv)
    if args.rate is None:
        args.rate = 0.5 if args.command == "demo" else 1.0
    problem = workspace_problem()
    if problem:
        print(f"softtrack {args.command}: {problem}", file=sys.stderr)
        return 2
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
