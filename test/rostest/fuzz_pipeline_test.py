#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: random malformed input on every subscribed topic of dvrk.launch (fuzz_pipeline.test).

The test is the camera: it publishes the first frames of the simulator's test bag (exp2, before the
instrument comes near the AC; forward and back) as /jhu_daVinci/{left,right}/{image_raw,camera_info}
at 5 Hz with current stamps, until the tracker claims a valid AC. Then, while the camera goes on,
it publishes FUZZ_MESSAGES random malformed messages (~seed, printed, replays the sequence of
mutations) on the pipeline's inputs: the four camera topics (half of them inside stereo sets of one
stamp, so that the synchronizer pairs them), the dense cloud's points2 and /softtrack/constraint
(the constraint cloud's inputs; most constraints carry the stamp of a new camera frame), the
rectified image (the tracker's) and /softtrack/constraint_points (the tool distance node's): wrong
and unknown encodings, zero, odd and mismatched sizes, steps that do not match the data, truncated
data, NaN/Inf/zero calibrations, binning, ROI, mismatched frame ids, clouds that are unorganized or
lack fields, constraints with NaN, far or too few vertices or a wrong image size, and stamps that
are current, zero, far ahead or far back. Then the camera pauses for 2 s (as a paused bag) and
resumes, and the test asserts: every node is alive with the PID it had before the fuzz, no
malformed left image gave a cloud, points2 resumes, a valid ActiveConstraint that overlaps the
ground truth resumes, and constraint points resume. It logs what was sent (by topic and kind) and
what the nodelets' diagnostics counted.
"""
import collections
import copy
import os
import threading
import time
import unittest

import numpy as np
import rosbag
import rospy
import rostest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point32
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField

from softtrack.geometry import polygon_jaccard
from softtrack.msg import ActiveConstraint
from softtrack.ros.graph import node_pid

RIG = "/jhu_daVinci/"
NODES = [RIG + "softtrack_manager", RIG + "dense_cloud", RIG + "constraint_cloud", "/softtrack",
         "/softtrack_tool_distance"]
FRAMES = 9  # exp2 frames 0-8 of 120: the instrument is still 70 mm from the AC
CAMERA_HZ = 5.0  # CI's two cores also run this test and the tracker
FUZZ_MESSAGES = 400
FUZZ_PERIOD = 0.02  # s between fuzz messages
DOWNSAMPLING = 2  # dvrk.launch's default: the AC is in pixels of the half-resolution image
# Topic -> weight of the fuzz messages it gets.
FUZZ_TOPICS = {
    RIG + "left/image_raw": 3, RIG + "right/image_raw": 3, RIG + "left/camera_info": 3,
    RIG + "right/camera_info": 3, RIG + "points2": 2, "/softtrack/constraint": 2,
    RIG + "left/image_rect_color": 2, "/softtrack/constraint_points": 2,
}


class Fuzzer:
    """Random malformed messages from valid templates; counts what it made by (topic, kind)."""

    ENCODINGS = ["mono16", "bgra8", "32FC1", "yuv422", "", "no_such_encoding", "16UC3", "8UC3",
                 "bayer_rggb8", "rgb8", "mono8"]
    # Encodings the tracker cannot take either (the rectified image's fuzz must be malformed for it
    # too: a convertible image of noise would only be a strange frame, not a fault).
    UNREADABLE = ["", "no_such_encoding", "bayer_foo", "8UC9"]
    SIZES = [0, 1, 2, 3, 17, 320, 641, 719, 1279, 1281, 1600]

    def __init__(self, seed, left_image, left_info, right_info):
        self.rng = np.random.default_rng(seed)
        self.left_image, self.left_info, self.right_info = left_image, left_info, right_info
        self.pool = self.rng.integers(0, 256, 1600 * 1281 * 4, dtype=np.uint8).tobytes()
        self.sent = collections.Counter()
        self.left_image_stamps = set()

    def choice(self, items):
        return items[int(self.rng.integers(len(items)))]

    def stamp(self):
        now = rospy.Time.now()
        kind = self.choice(["now", "now", "back", "ahead", "zero", "jitter"])
        if kind == "zero":
            return rospy.Time(0)
        if kind == "back":
            return now - rospy.Duration.from_sec(float(self.rng.uniform(0.1, 100.0)))
        if kind == "ahead":
            return now + rospy.Duration.from_sec(float(self.rng.uniform(0.1, 100.0)))
        if kind == "jitter":
            return now + rospy.Duration.from_sec(float(self.rng.uniform(-0.5, 0.5)))
        return now

    def frame_id(self, default):
        return default if self.rng.random() < 0.5 else self.choice(["", "/", "other_frame", "/right_frame",
                                                                     "x" * 300])

    def image(self, topic, readable_encodings=True):
        msg = copy.copy(self.left_image)
        msg.header = copy.deepcopy(self.left_image.header)
        msg.header.stamp = self.stamp()
        msg.header.frame_id = self.frame_id(msg.header.frame_id)
        kinds = ["encoding", "size", "step", "truncated", "zero size"] if readable_encodings else \
            ["encoding", "step", "truncated", "zero size"]
        kind = self.choice(kinds)
        width, height, channels = msg.width, msg.height, 3
        if kind == "encoding":
            msg.encoding = self.choice(self.ENCODINGS[:9] if readable_encodings else self.UNREADABLE)
        elif kind == "size":  # an image of its own size: not the camera_info's
            width, height = self.choice(self.SIZES[1:]), self.choice(self.SIZES[1:])
            msg.encoding = self.choice(["bgr8", "rgb8", "mono8"])
            channels = 1 if msg.encoding == "mono8" else 3
        elif kind == "zero size":
            width, height = (0, self.choice(self.SIZES)) if self.rng.random() < 0.5 else (self.choice(self.SIZES), 0)
        msg.width, msg.height = width, height
        msg.step = width * channels
        size = msg.step * height
        if kind == "step":
            msg.step = self.choice([0, max(0, width * channels - int(self.rng.integers(1, 8))), 2 ** 32 - 1,
                                    width * channels + 64])
            size = min(len(self.pool), width * channels * height)
        elif kind == "truncated":
            size = int(self.rng.integers(0, max(1, size)))
        msg.data = self.pool[:min(size, len(self.pool))]
        if topic == RIG + "left/image_raw":
            self.left_image_stamps.add(msg.header.stamp.to_nsec())
        return msg, kind

    def camera_info(self, template):
        msg = copy.deepcopy(template)
        msg.header.stamp = self.stamp()
        msg.header.frame_id = self.frame_id(msg.header.frame_id)
        kind = self.choice(["non-finite", "zero matrix", "size", "distortion", "binning", "roi",
                            "not a rectified pair"])
        if kind == "non-finite":
            name = self.choice(["K", "D", "R", "P"])
            values = list(getattr(msg, name)) or [0.0] * 5
            values[int(self.rng.integers(len(values)))] = self.choice([float("nan"), float("inf"), -float("inf")])
            setattr(msg, name, values)
        elif kind == "zero matrix":
            name = self.choice(["K", "R", "P"])
            setattr(msg, name, [0.0] * len(getattr(msg, name)))
        elif kind == "size":
            msg.width, msg.height = self.choice(self.SIZES), self.choice(self.SIZES)
        elif kind == "distortion":
            msg.distortion_model = self.choice(["equidistant", "", "plumb_bob", "weird"])
            msg.D = list(self.rng.uniform(-1, 1, int(self.rng.integers(1, 20))))
        elif kind == "binning":
            msg.binning_x, msg.binning_y = int(self.rng.integers(2, 5)), int(self.rng.integers(0, 5))
        elif kind == "roi":
            msg.roi.x_offset, msg.roi.width = int(self.rng.integers(1, 100)), int(self.rng.integers(0, 2000))
        else:
            values = list(msg.P)
            values[self.choice([0, 5, 6])] *= float(self.rng.uniform(1.1, 3.0))
            msg.P = values
        return msg, kind

    def cloud(self):
        msg = PointCloud2()
        msg.header.stamp = self.stamp()
        msg.header.frame_id = self.frame_id("left_frame")
        width, height = self.choice([1, 2, 17, 320, 640]), self.choice([1, 2, 17, 240, 360])
        fields = ["x", "y", "z"]
        offsets = [0, 4, 8]
        point_step = 16
        kind = self.choice(["unorganized", "missing field", "field outside the point", "truncated",
                            "row step short", "big-endian", "integer fields"])
        datatype = PointField.FLOAT32
        if kind == "unorganized":
            width, height = width * height, 1
        elif kind == "missing field":
            del fields[int(self.rng.integers(3))], offsets[0]
        elif kind == "field outside the point":
            offsets[int(self.rng.integers(3))] = int(self.rng.integers(13, 100000))
        elif kind == "integer fields":
            datatype = PointField.INT32
        msg.width, msg.height = width, height
        msg.fields = [PointField(n, o, datatype, 1) for n, o in zip(fields, offsets)]
        msg.point_step = point_step
        msg.row_step = point_step * width - (int(self.rng.integers(1, 16)) if kind == "row step short" else 0)
        msg.is_bigendian = kind == "big-endian"
        size = msg.row_step * height
        if kind == "truncated":
            size = int(self.rng.integers(0, max(1, size)))
        msg.data = self.pool[:min(size, len(self.pool))]
        return msg, kind

    def constraint(self):
        msg = ActiveConstraint()
        msg.header.stamp = self.stamp()
        msg.header.frame_id = self.frame_id("left_frame")
        n = int(self.rng.integers(3, 12))
        polygon = self.rng.uniform(0, 640, (n, 2))
        msg.image_width, msg.image_height = 640, 360
        msg.valid = True
        msg.phase = "tracking"
        kind = self.choice(["NaN vertex", "too few vertices", "image size zero", "image of another aspect",
                            "vertex far away", "not valid with garbage"])
        if kind == "NaN vertex":
            polygon[int(self.rng.integers(n)), int(self.rng.integers(2))] = self.choice([float("nan"), float("inf")])
        elif kind == "too few vertices":
            polygon = polygon[:int(self.rng.integers(0, 3))]
        elif kind == "image size zero":
            msg.image_width, msg.image_height = self.choice([(0, 0), (0, 360), (640, 0)])
        elif kind == "image of another aspect":
            msg.image_width, msg.image_height = self.choice([(640, 480), (100, 1000), (1, 1)])
        elif kind == "vertex far away":
            polygon[int(self.rng.integers(n))] = (1e30, -1e30)
        else:
            msg.valid = False
            polygon[0] = (float("nan"), 1e30)
            msg.reliability = float("nan")
        msg.polygon = [Point32(float(x), float(y), 0.0) for x, y in polygon]
        return msg, kind

    def message(self, topic):
        if topic.endswith("image_raw"):
            msg, kind = self.image(topic)
        elif topic.endswith("image_rect_color"):
            msg, kind = self.image(topic, readable_encodings=False)
        elif topic.endswith("left/camera_info"):
            msg, kind = self.camera_info(self.left_info)
        elif topic.endswith("right/camera_info"):
            msg, kind = self.camera_info(self.right_info)
        elif topic == "/softtrack/constraint":
            msg, kind = self.constraint()
        else:
            msg, kind = self.cloud()
        self.sent[(topic, kind)] += 1
        return msg


class FuzzPipelineTest(unittest.TestCase):
    def setUp(self):
        rospy.init_node("fuzz_pipeline_test")
        self.seed = int(rospy.get_param("~seed"))
        self.messages = int(rospy.get_param("~messages", FUZZ_MESSAGES))
        self.lock = threading.Lock()
        self.frames, self.truth = self.load_frames(rospy.get_param("~bag"))
        self.sent = {}  # camera stamp (ns) -> frame index
        self.clouds, self.constraints, self.points = {}, {}, {}
        self.diagnostics = {}
        self.camera_on = threading.Event()
        self.last_camera_stamp = rospy.Time(0)
        self.camera_pub = {name: rospy.Publisher(RIG + name, cls, queue_size=5) for name, cls in (
            ("left/image_raw", Image), ("right/image_raw", Image), ("left/camera_info", CameraInfo),
            ("right/camera_info", CameraInfo))}
        self.fuzz_pub = {topic: rospy.Publisher(topic, self.type_of(topic), queue_size=20) for topic in FUZZ_TOPICS}
        rospy.Subscriber(RIG + "points2", PointCloud2, self.keep(self.clouds), queue_size=5, buff_size=2 ** 25)
        rospy.Subscriber("/softtrack/constraint", ActiveConstraint, self.keep(self.constraints), queue_size=50)
        rospy.Subscriber("/softtrack/constraint_points", PointCloud2, self.keep(self.points), queue_size=10,
                         buff_size=2 ** 25)
        rospy.Subscriber("/diagnostics", DiagnosticArray, self.on_diagnostics, queue_size=50)
        threading.Thread(target=self.camera, daemon=True).start()

    @staticmethod
    def type_of(topic):
        if topic.endswith("camera_info"):
            return CameraInfo
        if "image" in topic:
            return Image
        return ActiveConstraint if topic == "/softtrack/constraint" else PointCloud2

    def load_frames(self, bag_path):
        """The first FRAMES sets of the bag (left image, right image, left info, right info) and the
        ground-truth AC polygon of each (full-resolution pixels)."""
        names = ["left/image_raw", "right/image_raw", "left/camera_info", "right/camera_info"]
        streams = {name: [] for name in names}
        truth = []
        with rosbag.Bag(bag_path) as bag:
            for topic, msg, _ in bag.read_messages([RIG + n for n in names] + ["/softtrack_gt/polygon"]):
                if topic == "/softtrack_gt/polygon":
                    truth.append(np.array([[p.x, p.y] for p in msg.polygon.points]))
                else:
                    streams[topic[len(RIG):]].append(msg)
                if min(len(s) for s in streams.values()) >= FRAMES and len(truth) >= FRAMES:
                    break
        return list(zip(*[streams[n][:FRAMES] for n in names])), truth[:FRAMES]

    def keep(self, store):
        def callback(msg):
            if msg._connection_header.get("callerid") == rospy.get_name():
                return  # the fuzz's own points2 and constraint messages: not the pipeline's output
            with self.lock:
                store[msg.header.stamp.to_nsec()] = msg
        return callback

    def on_diagnostics(self, msg):
        with self.lock:
            for status in msg.status:
                for suffix in ("dense cloud", "constraint cloud"):
                    if status.name.endswith(suffix):
                        self.diagnostics[suffix] = {kv.key: kv.value for kv in status.values}

    def camera(self):
        """The live camera: frames 0..FRAMES-1 and back, with current stamps, while camera_on."""
        index, direction = 0, 1
        while not rospy.is_shutdown():
            if self.camera_on.is_set():
                stamp = rospy.Time.now()
                for name, msg in zip(("left/image_raw", "right/image_raw", "left/camera_info",
                                      "right/camera_info"), self.frames[index]):
                    msg.header.stamp = stamp
                    self.camera_pub[name].publish(msg)
                with self.lock:
                    self.sent[stamp.to_nsec()] = index
                    self.last_camera_stamp = stamp
                if not 0 <= index + direction < FRAMES:
                    direction = -direction
                index += direction
            time.sleep(1.0 / CAMERA_HZ)

    def wait_for(self, condition, seconds):
        deadline = time.time() + seconds
        while time.time() < deadline and not rospy.is_shutdown():
            with self.lock:
                if condition():
                    return True
            time.sleep(0.2)
        with self.lock:
            return condition()

    def valid_constraints_after(self, t0):
        return [(self.sent[s], m) for s, m in self.constraints.items()
                if s in self.sent and s >= t0 and m.valid and len(m.polygon) >= 3]

    def test_fuzz_then_valid_stream(self):
        rospy.loginfo("fuzz pipeline: seed %d (replay: SOFTTRACK_FUZZ_SEED=%d rostest softtrack "
                      "fuzz_pipeline.test scene:=...)", self.seed, self.seed)
        self.assertEqual(len(self.frames), FRAMES, "the test bag has fewer frames than the test uses")
        for pub in list(self.camera_pub.values()) + list(self.fuzz_pub.values()):
            self.assertTrue(self.wait_for(lambda: pub.get_num_connections() > 0, 60.0),
                            "nobody subscribes %s" % pub.name)
        # ---- before: the camera until the tracker claims the AC --------------------------------
        self.camera_on.set()
        start = rospy.Time.now().to_nsec()
        self.assertTrue(self.wait_for(lambda: self.valid_constraints_after(start), 120.0),
                        "no valid ActiveConstraint before the fuzz")
        pids = {node: node_pid(node) for node in NODES}
        self.assertTrue(all(pids.values()), "a node has no PID: %s" % pids)

        # ---- the fuzz, while the camera goes on ---------------------------------------------------
        # Half of the steps are stereo sets of one stamp with one or more malformed messages in them
        # (so that the synchronizer pairs them and the dense cloud's checks see them), half single
        # malformed messages on a random input.
        fuzzer = Fuzzer(self.seed, self.frames[0][0], self.frames[0][2], self.frames[0][3])
        topics = list(FUZZ_TOPICS)
        weights = np.array([FUZZ_TOPICS[t] for t in topics], float)
        stereo = [RIG + n for n in ("left/image_raw", "right/image_raw", "left/camera_info", "right/camera_info")]
        fuzz_start, malformed, in_sets, sets = time.time(), 0, 0, 0
        used_camera_stamp = rospy.Time(0)
        while malformed < self.messages:
            with self.lock:
                camera_stamp = self.last_camera_stamp
            if camera_stamp != used_camera_stamp and fuzzer.rng.random() < 0.7:
                # A malformed constraint of a real frame, ahead of the tracker's: the constraint
                # cloud pairs it with that frame's cloud and must refuse it.
                used_camera_stamp = camera_stamp
                msg = fuzzer.message("/softtrack/constraint")
                msg.header.stamp = camera_stamp
                self.fuzz_pub["/softtrack/constraint"].publish(msg)
                malformed += 1
            elif fuzzer.rng.random() < 0.5:
                stamp = rospy.Time.now()
                bad = [t for t in stereo if fuzzer.rng.random() < 0.3] or [fuzzer.choice(stereo)]
                for topic, template in zip(stereo, self.frames[int(fuzzer.rng.integers(FRAMES))]):
                    msg = fuzzer.message(topic) if topic in bad else copy.deepcopy(template)
                    if topic not in bad or fuzzer.rng.random() < 0.8:
                        msg.header.stamp = stamp
                        if topic == stereo[0] and topic in bad:
                            fuzzer.left_image_stamps.add(stamp.to_nsec())
                    self.fuzz_pub[topic].publish(msg)
                malformed += len(bad)
                in_sets += len(bad)
                sets += 1
            else:
                topic = topics[int(fuzzer.rng.choice(len(topics), p=weights / weights.sum()))]
                self.fuzz_pub[topic].publish(fuzzer.message(topic))
                malformed += 1
            time.sleep(FUZZ_PERIOD)
        rospy.loginfo("fuzz pipeline: %d malformed messages (%d of them in %d stereo sets) in %.1f s; by topic "
                      "and kind: %s", malformed, in_sets, sets, time.time() - fuzz_start,
                      ", ".join("%s %s: %d" % (t, k, n) for (t, k), n in sorted(fuzzer.sent.items())))
        by_topic = collections.Counter()
        for (topic, _), n in fuzzer.sent.items():
            by_topic[topic] += n
        rospy.loginfo("fuzz pipeline: by topic: %s", dict(by_topic))
        # A pause (as a paused bag): the tracker's watchdog says lost, then the camera resumes.
        self.camera_on.clear()
        time.sleep(2.0)

        # ---- after: the camera again; everything resumes -----------------------------------------
        resume = rospy.Time.now().to_nsec()
        self.camera_on.set()
        self.assertTrue(self.wait_for(lambda: any(s in self.sent and s >= resume for s in self.clouds), 60.0),
                        "points2 did not resume after the fuzz")
        self.assertTrue(self.wait_for(lambda: self.valid_constraints_after(resume), 120.0),
                        "no valid ActiveConstraint after the fuzz")
        self.assertTrue(self.wait_for(lambda: any(s >= resume and s in self.constraints and self.constraints[s].valid
                                                  and m.width > 0 for s, m in self.points.items()), 60.0),
                        "no constraint points after the fuzz")
        time.sleep(2.0)  # a few more frames, and a fresh diagnostics message
        self.camera_on.clear()
        with self.lock:
            leaked = fuzzer.left_image_stamps & set(self.clouds)
            after = self.valid_constraints_after(resume)
            diagnostics = copy.deepcopy(self.diagnostics)
        self.assertFalse(leaked, "malformed left images gave %d clouds" % len(leaked))
        # The AC found again is the AC: it overlaps the ground truth of its frame.
        jaccard = [polygon_jaccard(np.array([[p.x, p.y] for p in m.polygon]) * DOWNSAMPLING, self.truth[i])
                   for i, m in after]
        self.assertGreaterEqual(float(np.median(jaccard)), 0.6,
                                "the ACs after the fuzz miss the ground truth: Jaccard %s" % jaccard)
        now_pids = {node: node_pid(node) for node in NODES}
        self.assertEqual(now_pids, pids, "a node died or was restarted during the fuzz")
        for node, pid in now_pids.items():
            os.kill(pid, 0)  # raises if the process is gone
        for status in ("dense cloud", "constraint cloud"):
            rospy.loginfo("fuzz pipeline: %s diagnostics after the fuzz: %s", status,
                          {k: v for k, v in diagnostics.get(status, {}).items()
                           if k.startswith(("dropped", "processed", "received", "published", "synchronized",
                                            "synchronizer", "cache"))})
        rospy.loginfo("fuzz pipeline: after the fuzz %d valid ACs, median Jaccard %.3f", len(after),
                      float(np.median(jaccard)))
        self.assertGreater(int(diagnostics["dense cloud"].get("dropped pairs", 0)), 0,
                           "the dense cloud counted no dropped pair")
        self.assertGreater(int(diagnostics["constraint cloud"].get("dropped", 0)), 0,
                           "the constraint cloud counted no drop")


if __name__ == "__main__":
    rostest.rosrun("softtrack", "fuzz_pipeline", FuzzPipelineTest)
