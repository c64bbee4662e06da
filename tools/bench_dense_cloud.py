#!/usr/bin/python3
# Run with the venv's python in the workspace's ROS environment (make bench-cloud does both).
"""Benchmark: the same stereo bag through softtrack/DenseCloudNodelet and through stereo_image_proc.

In one run, on its own ROS master (a free port; nothing else is touched), for each pipeline in turn:
a fresh nodelet manager loads the pipeline, this process plays the bag's pairs with fresh stamps at
the bag rate (x --speed) and subscribes to the pipeline's points2; it prints throughput (clouds per
second at the subscriber), latency (cloud arrival - left image stamp: median, p99), pairs without
a cloud, and the manager's CPU use.

Pipelines:
- softtrack/DenseCloudNodelet with its defaults (raw input: it rectifies; half resolution; SGBM 3-way);
- equal matcher settings at full resolution on rectified input, for BM and for SGBM (5-direction,
  as stereo_image_proc's SGBM with fullDP false): softtrack (~rectified, downsampling_factor 1) vs
  stereo_image_proc/disparity + stereo_image_proc/point_cloud2.

On a machine shared with other work, --autogroup-nice -10 gives the pipelines and the player the same
raised scheduling priority (Linux autogroups: plain `nice` has no effect across sessions).

The bag comes from tools/make_stereo_bag.py (its pairs are rectified, so image_raw can be fed to
stereo_image_proc as image_rect).
"""
import argparse
import os
import signal
import socket
import struct
import subprocess
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_BAG = os.path.join(REPO, "build", "bench", "stereo_1280x720.bag")
NS = "/jhu_daVinci"
WARMUP_PAIRS = 25  # first second: matcher allocation, remap tables, connections
PRIORITY = [0]  # --autogroup-nice

# Equal settings for both implementations, at full resolution of 1280x720 (disparities up to ~95 px).
EQUAL_BM = dict(block=15, disparities=128, uniqueness=15, texture=10, speckle_size=100, speckle_range=4,
                prefilter_size=9, prefilter_cap=31)
EQUAL_SGBM = dict(block=5, disparities=128, uniqueness=10, speckle_size=100, speckle_range=2,
                  prefilter_cap=31, p1=200, p2=800, disp12=1)


def softtrack_params(algorithm, s, factor):
    """DenseCloud.cfg parameters for the equal-settings runs."""
    params = {"rectified": True, "downsampling_factor": factor, "disparity_range": s["disparities"],
              "block_size": s["block"], "uniqueness_ratio": s["uniqueness"],
              "speckle_size": s["speckle_size"], "speckle_range": s["speckle_range"],
              "prefilter_cap": s["prefilter_cap"]}
    if algorithm == "bm":
        params.update(stereo_algorithm=0, texture_threshold=s["texture"],
                      prefilter_size=s["prefilter_size"], disp12_max_diff=-1)
    else:
        params.update(stereo_algorithm=1, sgbm_mode=0, P1=s["p1"], P2=s["p2"], disp12_max_diff=s["disp12"])
    return params


def stereo_image_proc_params(algorithm, s):
    """stereo_image_proc Disparity.cfg parameters for the same settings."""
    params = {"approximate_sync": True, "queue_size": 5, "disparity_range": s["disparities"],
              "correlation_window_size": s["block"], "uniqueness_ratio": float(s["uniqueness"]),
              "speckle_size": s["speckle_size"], "speckle_range": s["speckle_range"],
              "prefilter_cap": s["prefilter_cap"], "min_disparity": 0}
    if algorithm == "bm":
        params.update(stereo_algorithm=0, texture_threshold=s["texture"], prefilter_size=s["prefilter_size"])
    else:
        params.update(stereo_algorithm=1, fullDP=False, P1=float(s["p1"]), P2=float(s["p2"]),
                      disp12MaxDiff=s["disp12"])
    return params


INPUT_REMAPS = ["left/camera_info:=%s/left/camera_info" % NS, "right/camera_info:=%s/right/camera_info" % NS]


def pipelines():
    """(label, [(nodelet type, name, remaps, params)]) in run order; names are absolute."""
    softtrack_raw = INPUT_REMAPS + ["left/image_raw:=%s/left/image_raw" % NS,
                                    "right/image_raw:=%s/right/image_raw" % NS]
    sip_remaps = INPUT_REMAPS + ["left/image_rect:=%s/left/image_raw" % NS,
                                 "right/image_rect:=%s/right/image_raw" % NS,
                                 "left/image_rect_color:=%s/left/image_raw" % NS]
    runs = [("softtrack defaults (raw input, half resolution 640x360, SGBM 3-way, 48 disp)",
             [("softtrack/DenseCloudNodelet", "/st_default/dense_cloud", softtrack_raw, {})])]
    for algorithm, settings in (("bm", EQUAL_BM), ("sgbm", EQUAL_SGBM)):
        label = "%s full 1280x720, %d disp" % (algorithm.upper(), settings["disparities"])
        runs.append(("softtrack equal settings: " + label,
                     [("softtrack/DenseCloudNodelet", "/st_%s/dense_cloud" % algorithm, softtrack_raw,
                       softtrack_params(algorithm, settings, 1))]))
        # stereo_image_proc (image_geometry's StereoCameraModel) aborts unless both cameras share one
        # frame id; the dVRK-style bag gives each its own, so its runs get the left id on the right.
        sip = stereo_image_proc_params(algorithm, settings)
        runs.append(("stereo_image_proc equal settings: " + label,
                     [("stereo_image_proc/disparity", "/sip_%s/disparity_node" % algorithm, sip_remaps, sip),
                      ("stereo_image_proc/point_cloud2", "/sip_%s/point_cloud_node" % algorithm, sip_remaps,
                       # A long queue: point_cloud2 pairs each disparity with its left image, and a
                       # slow disparity would otherwise find that image gone from a short queue.
                       {"approximate_sync": True, "queue_size": 100})]))
    return runs


def set_autogroup_nice(pid, nice):
    """Scheduling weight of a process's autogroup (Linux: plain `nice` does not count across
    sessions, and every process here has its own session). Needs root for negative values."""
    with open("/proc/%s/autogroup" % pid, "w") as f:
        f.write(str(nice))


def free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def start_master():
    port = free_port()
    os.environ["ROS_MASTER_URI"] = "http://localhost:%d" % port
    master = subprocess.Popen(["rosmaster", "--core", "-p", str(port)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    import rosgraph

    deadline = time.time() + 20
    while time.time() < deadline:
        if rosgraph.is_master_online():
            return master
        time.sleep(0.2)
    stop(master)
    raise RuntimeError("rosmaster did not come up on port %d" % port)


def stop(process):
    """Stop one process that this script started (its own session), by its id."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGINT)
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def cpu_seconds(pid):
    with open("/proc/%d/stat" % pid) as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def load_bag(path):
    """The bag's frames: [([left image, right image, left info, right info], stamp offsets from the
    left image in s)]."""
    import rosbag

    by_seq = {}
    order = {"%s/left/image_raw" % NS: 0, "%s/right/image_raw" % NS: 1,
             "%s/left/camera_info" % NS: 2, "%s/right/camera_info" % NS: 3}
    with rosbag.Bag(path) as bag:
        for topic, msg, _ in bag.read_messages(topics=list(order)):
            by_seq.setdefault(msg.header.seq, [None] * 4)[order[topic]] = msg
    frames = [(by_seq[k], [(m.header.stamp - by_seq[k][0].header.stamp).to_sec() for m in by_seq[k]])
              for k in sorted(by_seq) if all(m is not None for m in by_seq[k])]
    if len(frames) < 2 * WARMUP_PAIRS:
        raise RuntimeError("%s has only %d complete stereo frames" % (path, len(frames)))
    return frames


def set_right_frame_ids(frames, frame_id):
    """Give the right image and camera_info of every frame `frame_id`; returns the previous ids."""
    previous = [(frame[1].header.frame_id, frame[3].header.frame_id) for frame, _ in frames]
    for frame, _ in frames:
        frame[1].header.frame_id = frame[3].header.frame_id = frame_id
    return previous


def run_pipeline(label, nodelets, frames, rate_hz, speed):
    import rospy
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import CameraInfo, Image

    manager_name = "/bench_manager"
    log = open(os.path.join(os.path.dirname(DEFAULT_BAG), "bench_manager.log"), "a")
    manager = subprocess.Popen(["rosrun", "nodelet", "nodelet", "manager", "__name:=" + manager_name.lstrip("/")],
                               stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    loaders = []
    if PRIORITY[0]:
        set_autogroup_nice(manager.pid, PRIORITY[0])
    try:
        for nodelet_type, name, remaps, params in nodelets:
            for key, value in params.items():
                rospy.set_param(name + "/" + key, value)
            namespace, node = name.rsplit("/", 1)
            loaders.append(subprocess.Popen(
                ["rosrun", "nodelet", "nodelet", "load", nodelet_type, manager_name, "__name:=" + node,
                 "__ns:=" + namespace] + remaps,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
        output = nodelets[-1][1].rsplit("/", 1)[0] + "/points2"

        arrivals = []  # (arrival wall time, stamp in ns)

        def on_cloud(msg):
            now = time.time()
            _, secs, nsecs = struct.unpack("<III", msg._buff[:12])  # Header: seq, stamp
            arrivals.append((now, secs * 10**9 + nsecs))

        diagnostics = {}

        def on_diagnostics(msg):
            for status in msg.status:
                if status.name.endswith("dense cloud"):
                    diagnostics.update((kv.key, kv.value) for kv in status.values)

        diagnostics_subscriber = rospy.Subscriber("/diagnostics", DiagnosticArray, on_diagnostics)
        subscriber = rospy.Subscriber(output, rospy.AnyMsg, on_cloud, queue_size=100, buff_size=2**26,
                                      tcp_nodelay=True)
        publishers = [rospy.Publisher(NS + topic, cls, queue_size=5, tcp_nodelay=True)
                      for topic, cls in (("/left/image_raw", Image), ("/right/image_raw", Image),
                                         ("/left/camera_info", CameraInfo), ("/right/camera_info", CameraInfo))]
        deadline = time.time() + 30
        while time.time() < deadline and not (subscriber.get_num_connections() > 0 and
                                              all(p.get_num_connections() > 0 for p in publishers)):
            time.sleep(0.1)
        if not all(p.get_num_connections() > 0 for p in publishers):
            raise RuntimeError("%s never subscribed to the bag topics" % label)
        time.sleep(0.5)

        cpu_start = None
        period = 1.0 / (rate_hz * speed)
        start = time.time() + 0.2
        stamps = []
        for i, (frame, offsets) in enumerate(frames):
            if i == WARMUP_PAIRS:
                cpu_start = (time.time(), cpu_seconds(manager.pid))
                player_start = time.process_time()
            due = start + i * period
            time.sleep(max(0.0, due - time.time()))
            # Stamped at the due time, as a camera stamps at capture: a late publish counts as latency.
            now = rospy.Time.from_sec(due)
            for msg, offset in zip(frame, offsets):  # fresh stamps, the bag's left/right difference
                msg.header.stamp = now + rospy.Duration.from_sec(offset)
            stamps.append(now.to_nsec())
            for publisher, msg in zip(publishers, frame):
                publisher.publish(msg)
        time.sleep(2.0)  # let the last clouds arrive
        cpu_end = (time.time(), cpu_seconds(manager.pid))
        player_end = time.process_time()
        subscriber.unregister()
        diagnostics_subscriber.unregister()
        for p in publishers:
            p.unregister()
    finally:
        for process in loaders + [manager]:
            stop(process)
        for _, name, _, params in nodelets:
            try:
                rospy.delete_param(name)
            except KeyError:
                pass

    log.close()
    measured = set(stamps[WARMUP_PAIRS:])
    arrivals = [(t, s) for t, s in arrivals if s in measured]
    result = {"label": label, "pairs": len(measured), "clouds": len(arrivals)}
    if len(arrivals) >= 2:
        times = np.array([t for t, _ in arrivals])
        latency_ms = np.array([(t - s / 1e9) * 1000 for t, s in arrivals])
        result.update(hz=(len(times) - 1) / (times[-1] - times[0]),
                      latency_median_ms=float(np.median(latency_ms)),
                      latency_p99_ms=float(np.percentile(latency_ms, 99)))
    result["cpu_percent"] = 100.0 * (cpu_end[1] - cpu_start[1]) / (cpu_end[0] - cpu_start[0])
    # CPU time per cloud varies much less with other work on the machine than Hz and latency do.
    result["cpu_ms_per_cloud"] = 1000.0 * (cpu_end[1] - cpu_start[1]) / max(len(arrivals), 1)
    result["player_cpu_percent"] = 100.0 * (player_end - player_start) / (cpu_end[0] - cpu_start[0])
    result["diagnostics"] = diagnostics
    result["load_average"] = os.getloadavg()[0]  # other work on the machine skews the figures
    return result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bag", default=DEFAULT_BAG)
    parser.add_argument("--speed", type=float, default=1.0, help="play the bag this many times faster")
    parser.add_argument("--only", default="", help="run only pipelines whose label contains this text")
    parser.add_argument("--autogroup-nice", type=int, default=0,
                        help="on a shared machine: scheduling priority (-20..19, Linux autogroup) of the "
                             "pipelines and the player, the same for every pipeline (default 0: unchanged)")
    args = parser.parse_args(argv)
    if args.autogroup_nice:
        try:
            set_autogroup_nice("self", args.autogroup_nice)
        except OSError as error:
            print("bench_dense_cloud: error: cannot set the autogroup priority (%s)" % error, file=sys.stderr)
            return 2
        PRIORITY[0] = args.autogroup_nice
    if not os.path.isfile(args.bag):
        print("bench_dense_cloud: error: no bag %s (make it with tools/make_stereo_bag.py)" % args.bag,
              file=sys.stderr)
        return 2
    frames = load_bag(args.bag)
    span = (frames[-1][0][0].header.stamp - frames[0][0][0].header.stamp).to_sec()
    rate_hz = (len(frames) - 1) / span

    master = start_master()
    try:
        import rospy

        rospy.init_node("bench_dense_cloud", disable_signals=True)
        print("bench_dense_cloud: %d pairs %dx%d at %.1f Hz x %.1f, %d warm-up pairs not counted; host %s, "
              "%d cores, autogroup nice %d" % (len(frames), frames[0][0][0].width, frames[0][0][0].height,
                                               rate_hz, args.speed, WARMUP_PAIRS, socket.gethostname(),
                                               os.cpu_count(), args.autogroup_nice))
        results = []
        for label, nodelets in pipelines():
            if args.only and args.only not in label:
                continue
            needs_one_frame = any(t.startswith("stereo_image_proc/") for t, _, _, _ in nodelets)
            previous = set_right_frame_ids(frames, frames[0][0][0].header.frame_id) if needs_one_frame else None
            try:
                r = run_pipeline(label, nodelets, frames, rate_hz, args.speed)
            finally:
                if previous is not None:
                    for (frame, _), (image_id, info_id) in zip(frames, previous):
                        frame[1].header.frame_id, frame[3].header.frame_id = image_id, info_id
            results.append(r)
            if "hz" in r:
                print("%-80s %6.1f Hz  latency median %6.1f ms  p99 %6.1f ms  clouds %d/%d  CPU %3.0f %% "
                      "= %4.0f ms/cloud (player %3.0f %%)  load %.1f"
                      % (label, r["hz"], r["latency_median_ms"], r["latency_p99_ms"], r["clouds"], r["pairs"],
                         r["cpu_percent"], r["cpu_ms_per_cloud"], r["player_cpu_percent"], r["load_average"]),
                      flush=True)
            else:
                print("%-80s no clouds (%d/%d)" % (label, r["clouds"], r["pairs"]), flush=True)
            if r["diagnostics"]:
                print("    nodelet diagnostics: %s" % ", ".join(
                    "%s %s" % kv for kv in sorted(r["diagnostics"].items())), flush=True)
        rospy.signal_shutdown("done")
    finally:
        stop(master)
    return 0 if results and all("hz" in r for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())
