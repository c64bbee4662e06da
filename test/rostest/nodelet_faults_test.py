#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: malformed input on every topic of softtrack's nodelets (nodelet_faults.test).

Both nodelets run in one real nodelet manager (/stereo_manager). For each case the test publishes a
few malformed messages (images, camera_info, constraints or clouds), then valid ones, and checks:
the case is counted in /diagnostics under its reason (or, for input that is only unusual, that it
still gives a cloud), a valid pair gives a cloud again, and the manager is the same live process
(its PID from the master). Time: stamps that go back reset the synchronizer and the caches, and the
pipeline goes on from the new stamps.
"""
import os
import signal
import subprocess
import sys
import threading
import time
import unittest

import numpy as np
import rospy
import rostest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point32
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField

from softtrack.msg import ActiveConstraint
from softtrack.ros.graph import node_pid

NS = "/stereo/"
MANAGER = "/stereo_manager"
FOCAL_PX, BASELINE_M, DISPARITY_PX = 500.0, 0.005, 20
RATE_HZ = 10.0
BAD_SETS = 4  # malformed sets per case: enough to be counted, few enough to keep the test short
NAN = float("nan")


def plane_pair(width, height, seed=1):
    """Left and right BGR images of a textured fronto-parallel plane: right(x) = left(x + d)."""
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 255, size=(height, width + DISPARITY_PX + 8)).astype(np.float32)
    noise = (noise + np.roll(noise, 1, 0) + np.roll(noise, 1, 1) + np.roll(noise, (1, 1), (0, 1))) / 4
    gray = np.clip(noise, 0, 255).astype(np.uint8)
    bgr = lambda g: np.ascontiguousarray(np.repeat(g[:, :, None], 3, axis=2))
    return bgr(gray[:, :width]), bgr(gray[:, DISPARITY_PX:DISPARITY_PX + width])


def image_msg(array, stamp, encoding="bgr8", frame_id="stereo_left"):
    msg = Image()
    msg.header.stamp, msg.header.frame_id = stamp, frame_id
    msg.height, msg.width = array.shape[:2]
    msg.encoding = encoding
    msg.step = array.strides[0]
    msg.data = array.tobytes()
    return msg


def info_msg(stamp, right, width, height, frame_id=None):
    """An ideal calibrated camera of a rectified pair (no distortion, R = I)."""
    msg = CameraInfo()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id or ("stereo_right" if right else "stereo_left")
    msg.width, msg.height = width, height
    msg.distortion_model = "plumb_bob"
    msg.D = [0.0] * 5
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    msg.K = [FOCAL_PX, 0, cx, 0, FOCAL_PX, cy, 0, 0, 1]
    msg.R = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    msg.P = [FOCAL_PX, 0, cx, -FOCAL_PX * BASELINE_M if right else 0.0, 0, FOCAL_PX, cy, 0, 0, 0, 1, 0]
    return msg


def constraint_msg(stamp, polygon, width=320, height=240, valid=True):
    msg = ActiveConstraint()
    msg.header.stamp, msg.header.frame_id = stamp, "stereo_left"
    msg.polygon = [Point32(x, y, 0) for x, y in polygon]
    msg.phase = "tracking"
    msg.valid = valid
    msg.image_width, msg.image_height = width, height
    return msg


def cloud_msg(stamp, width, height, fields=("x", "y", "z"), point_step=16, offsets=None):
    """A cloud of zeros (points at the origin) with the given layout."""
    msg = PointCloud2()
    msg.header.stamp, msg.header.frame_id = stamp, "stereo_left"
    msg.width, msg.height = width, height
    offsets = offsets or [4 * i for i in range(len(fields))]
    msg.fields = [PointField(name, offset, PointField.FLOAT32, 1) for name, offset in zip(fields, offsets)]
    msg.point_step = point_step
    msg.row_step = point_step * width
    msg.data = bytes(msg.row_step * height)
    return msg


def thread_policy(pid, tid):
    """The scheduling policy of a thread (field 41 of /proc/PID/task/TID/stat; None if it is gone)."""
    try:
        with open("/proc/%d/task/%s/stat" % (pid, tid)) as f:
            return int(f.read().rsplit(")", 1)[1].split()[38])
    except (OSError, IndexError, ValueError):
        return None


class NodeletFaultsTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rospy.init_node("nodelet_faults_test")
        cls.lock = threading.Lock()
        cls.clouds, cls.constraint_points = {}, {}  # stamp (ns) -> message
        cls.diagnostics = {}  # status name suffix -> {key: value}
        cls.pub = {
            "left": rospy.Publisher(NS + "left/image_raw", Image, queue_size=10),
            "right": rospy.Publisher(NS + "right/image_raw", Image, queue_size=10),
            "left_info": rospy.Publisher(NS + "left/camera_info", CameraInfo, queue_size=10),
            "right_info": rospy.Publisher(NS + "right/camera_info", CameraInfo, queue_size=10),
            "constraint": rospy.Publisher(NS + "constraint", ActiveConstraint, queue_size=10),
            "cloud": rospy.Publisher(NS + "points2", PointCloud2, queue_size=10),
        }
        rospy.Subscriber("/diagnostics", DiagnosticArray, cls.on_diagnostics, queue_size=50)
        rospy.Subscriber(NS + "points2", PointCloud2, cls.keep(cls.clouds), queue_size=20, buff_size=2 ** 24)
        rospy.Subscriber(NS + "constraint_points", PointCloud2, cls.keep(cls.constraint_points),
                         queue_size=20, buff_size=2 ** 24)
        cls.rect_stamps = set()  # stamps (ns) of the rectified left images (the images not kept)
        rospy.Subscriber(NS + "left/image_rect_color", Image,
                         lambda m: cls.rect_stamps.add(m.header.stamp.to_nsec()), queue_size=20, buff_size=2 ** 24)
        deadline = time.time() + 30.0
        while time.time() < deadline and not (
                all(p.get_num_connections() for name, p in cls.pub.items())
                and {"dense cloud", "constraint cloud"} <= set(cls.diagnostics)):
            time.sleep(0.1)
        cls.manager_pid = node_pid(MANAGER)
        cls.left, cls.right = plane_pair(640, 480)
        cls.size = (640, 480)

    @classmethod
    def keep(cls, store):
        def callback(msg):
            with cls.lock:
                store[msg.header.stamp.to_nsec()] = msg
        return callback

    @classmethod
    def on_diagnostics(cls, msg):
        with cls.lock:
            for status in msg.status:
                for suffix in ("dense cloud", "constraint cloud"):
                    if status.name.endswith(suffix) and "stereo/" in status.name:  # not /exact's
                        cls.diagnostics[suffix] = {kv.key: kv.value for kv in status.values}

    def counter(self, status, key):
        with self.lock:
            return int(self.diagnostics.get(status, {}).get(key, 0))

    # ---- publishing -------------------------------------------------------------------------------
    def publish_set(self, stamp, left=None, right=None, left_info=None, right_info=None):
        """One stereo set; any of the four messages may be replaced by a malformed one."""
        w, h = self.size
        self.pub["left_info"].publish(left_info or info_msg(stamp, False, w, h))
        self.pub["right_info"].publish(right_info or info_msg(stamp, True, w, h))
        self.pub["left"].publish(left or image_msg(self.left, stamp))
        self.pub["right"].publish(right or image_msg(self.right, stamp, frame_id="stereo_right"))

    def publish_bad(self, make_set, count=BAD_SETS):
        """`count` sets from make_set(stamp) -> kwargs of publish_set; returns their stamps."""
        stamps = []
        for _ in range(count):
            stamp = rospy.Time.now()
            self.publish_set(stamp, **make_set(stamp))
            stamps.append(stamp.to_nsec())
            time.sleep(1.0 / RATE_HZ)
        return stamps

    def good_cloud(self, seconds=15.0, stamp_offset=0.0):
        """Valid sets at RATE_HZ until one of them gives a cloud; that cloud (or None)."""
        deadline = time.time() + seconds
        sent = set()
        while time.time() < deadline:
            stamp = rospy.Time.now() + rospy.Duration.from_sec(stamp_offset)
            self.publish_set(stamp)
            sent.add(stamp.to_nsec())
            time.sleep(1.0 / RATE_HZ)
            with self.lock:
                got = [self.clouds[s] for s in sent if s in self.clouds]
            if got:
                return got[0]
        return None

    def wait_counter(self, status, key, above, seconds=6.0):
        """The counter once it exceeds `above` (diagnostics come once a second), else its value."""
        deadline = time.time() + seconds
        while time.time() < deadline:
            value = self.counter(status, key)
            if value > above:
                return value
            time.sleep(0.1)
        return self.counter(status, key)

    def assert_manager_alive(self, case):
        pid = node_pid(MANAGER)
        self.assertIsNotNone(pid, "%s: the nodelet manager is gone from the master" % case)
        self.assertEqual(pid, self.manager_pid, "%s: the nodelet manager was restarted" % case)
        os.kill(pid, 0)  # raises if the process is dead

    # ---- dense cloud ------------------------------------------------------------------------------
    def test_1_dense_cloud_malformed_inputs(self):
        self.assertIsNotNone(self.manager_pid, "no PID for %s" % MANAGER)
        self.assertIsNotNone(self.good_cloud(30.0), "no cloud for the valid plane")
        w, h = self.size
        left, right = self.left, self.right

        def info(stamp, right_side=False, **changes):
            msg = info_msg(stamp, right_side, w, h)
            for key, value in changes.items():
                if key in ("K", "D", "R", "P") and isinstance(value, dict):  # {index: value}
                    values = list(getattr(msg, key))
                    for i, v in value.items():
                        values[i] = v
                    setattr(msg, key, values)
                else:
                    setattr(msg, key, value)
            return msg

        def raw(stamp, width, height, encoding, step, data):
            msg = Image()
            msg.header.stamp, msg.header.frame_id = stamp, "stereo_left"
            msg.width, msg.height, msg.encoding, msg.step, msg.data = width, height, encoding, step, data
            return msg

        lbytes = left.tobytes()
        cases = [  # (name, make_set, reason)
            ("mono16 images", lambda s: dict(left=image_msg(np.zeros((h, w), np.uint16), s, "mono16"),
                                             right=image_msg(np.zeros((h, w), np.uint16), s, "mono16")),
             "unsupported encoding"),
            ("bgra8 right image", lambda s: dict(right=image_msg(np.zeros((h, w, 4), np.uint8), s, "bgra8")),
             "unsupported encoding"),
            ("an encoding nobody knows", lambda s: dict(left=raw(s, w, h, "no_such_encoding", 3 * w, lbytes)),
             "unsupported encoding"),
            ("0x0 images", lambda s: dict(left=raw(s, 0, 0, "bgr8", 0, b""), right=raw(s, 0, 0, "bgr8", 0, b"")),
             "image size mismatch"),
            ("left and right sizes differ",
             lambda s: dict(right=image_msg(np.ascontiguousarray(right[:, :w - 16]), s)), "image size mismatch"),
            ("step shorter than a row", lambda s: dict(left=raw(s, w, h, "bgr8", 3 * w - 1, lbytes)),
             "malformed image"),
            ("data shorter than step x height", lambda s: dict(left=raw(s, w, h, "bgr8", 3 * w, lbytes[:-1])),
             "malformed image"),
            ("step far larger than the data", lambda s: dict(right=raw(s, w, h, "bgr8", 2 ** 31, lbytes)),
             "malformed image"),
            ("16x16 images and camera_info", lambda s: dict(
                left=image_msg(np.ascontiguousarray(left[:16, :16]), s),
                right=image_msg(np.ascontiguousarray(right[:16, :16]), s, frame_id="stereo_right"),
                left_info=info_msg(s, False, 16, 16), right_info=info_msg(s, True, 16, 16)), "image too small"),
            ("camera_info 0x0", lambda s: dict(left_info=info(s, width=0, height=0),
                                               right_info=info(s, True, width=0, height=0)),
             "image size mismatch"),
            ("camera_info of another size", lambda s: dict(left_info=info(s, width=320, height=240),
                                                           right_info=info(s, True, width=320, height=240)),
             "image size mismatch"),
            ("NaN in K", lambda s: dict(left_info=info(s, K={0: NAN})), "invalid camera_info"),
            ("NaN in D", lambda s: dict(right_info=info(s, True, D={1: NAN})), "invalid camera_info"),
            ("Inf in R", lambda s: dict(left_info=info(s, R={4: float("inf")})), "invalid camera_info"),
            ("NaN in P (both)", lambda s: dict(left_info=info(s, P={0: NAN}), right_info=info(s, True, P={0: NAN})),
             "invalid camera_info"),
            ("zero P", lambda s: dict(left_info=info(s, P={i: 0.0 for i in range(12)}),
                                      right_info=info(s, True, P={i: 0.0 for i in range(12)})),
             "invalid camera_info"),
            ("zero K", lambda s: dict(right_info=info(s, True, K={i: 0.0 for i in range(9)})), "invalid camera_info"),
            ("zero R", lambda s: dict(left_info=info(s, R={i: 0.0 for i in range(9)})), "invalid camera_info"),
            ("3 distortion coefficients", lambda s: dict(left_info=info(s, D=[0.1, 0.0, 0.0])),
             "invalid camera_info"),
            ("unknown distortion model", lambda s: dict(left_info=info(s, D={0: 0.1}, distortion_model="fisheye9")),
             "invalid camera_info"),
            ("binning", lambda s: dict(left_info=info(s, binning_x=2), right_info=info(s, True, binning_x=2)),
             "invalid camera_info"),
            ("left and right fy differ", lambda s: dict(right_info=info(s, True, P={5: 2 * FOCAL_PX})),
             "invalid camera_info"),
            ("zero baseline", lambda s: dict(right_info=info(s, True, P={3: 0.0})), "invalid camera_info"),
            ("right image 0.05 s after the left", lambda s: dict(
                right=image_msg(right, s + rospy.Duration(0.05), frame_id="stereo_right"),
                right_info=info(s + rospy.Duration(0.05), True)), ("not synchronized", "inputs never synchronized")),
            ("left camera_info 2 s older than its image", lambda s: dict(left_info=info(s - rospy.Duration(2.0))),
             ("not synchronized", "inputs never synchronized")),
        ]
        failures, counted = [], {}
        for name, make_set, reasons in cases:
            # Far-apart stamps are either paired (and refused) or never paired (the watchdog).
            keys = ["dropped: " + r for r in ((reasons,) if isinstance(reasons, str) else reasons)]
            before = sum(self.counter("dense cloud", k) for k in keys)
            bad = self.publish_bad(make_set)
            cloud = self.good_cloud()
            deadline = time.time() + 6.0
            while time.time() < deadline and sum(self.counter("dense cloud", k) for k in keys) <= before:
                time.sleep(0.1)
            after = sum(self.counter("dense cloud", k) for k in keys)
            with self.lock:
                leaked = [s for s in bad if s in self.clouds]
            counted[name] = after - before
            if after <= before:
                failures.append("%s: not counted under %s (%s)" % (name, keys, self.diagnostics["dense cloud"]))
            if leaked:
                failures.append("%s: gave %d clouds" % (name, len(leaked)))
            if cloud is None:
                failures.append("%s: no cloud from the valid pairs after it" % name)
            self.assert_manager_alive(name)
        rospy.loginfo("nodelet faults: %d dense cloud cases, drops counted per case: %s", len(cases), counted)
        self.assertFalse(failures, "\n".join(failures))

    def test_2_dense_cloud_unusual_but_valid_inputs(self):
        self.assertIsNotNone(self.good_cloud(30.0), "no cloud for the valid plane")
        # the stereo matcher runs where it cannot delay the rectified image: SCHED_IDLE (5); the
        # manager's other threads keep the normal policy (0)
        policies = [thread_policy(self.manager_pid, tid) for tid in os.listdir("/proc/%d/task" % self.manager_pid)]
        self.assertIn(5, policies, "no SCHED_IDLE thread in the manager: %s" % policies)
        self.assertIn(0, policies)
        failures = []
        # Left and right camera_info (and images) with their own frame ids, as the dVRK has them:
        # accepted, the cloud in the left image's frame (leading '/' removed).
        w, h = self.size
        stamps = self.publish_bad(lambda s: dict(
            left=image_msg(self.left, s, frame_id="/dvrk_left"),
            left_info=info_msg(s, False, w, h, frame_id="/dvrk_left"),
            right_info=info_msg(s, True, w, h, frame_id="/dvrk_right")), count=6)
        time.sleep(1.0)
        with self.lock:
            got = [self.clouds[s] for s in stamps if s in self.clouds]
        if not got:
            failures.append("different left/right frame ids: no cloud")
        elif got[-1].header.frame_id != "dvrk_left":
            failures.append("different frame ids: cloud in frame '%s'" % got[-1].header.frame_id)
        # Odd sizes at downsampling factor 2, and the size changing mid-stream (and back).
        for width, height in ((641, 481), (480, 360), (640, 480)):
            self.left, self.right = plane_pair(width, height)
            self.size = (width, height)
            cloud = self.good_cloud()
            if cloud is None:
                failures.append("%dx%d: no cloud" % (width, height))
            elif (cloud.width, cloud.height) != (width // 2, height // 2):
                failures.append("%dx%d: cloud %dx%d" % (width, height, cloud.width, cloud.height))
            self.assert_manager_alive("%dx%d" % (width, height))
        self.assertFalse(failures, "\n".join(failures))

    # ---- constraint cloud -------------------------------------------------------------------------
    def constraint_case(self, make_constraint, cloud_of_stamp=None):
        """A valid pair and `make_constraint(stamp)` of the same stamp (and optionally a cloud of ours
        on points2 first); the constraint_points of that stamp, or None."""
        stamp = rospy.Time.now()
        if cloud_of_stamp is not None:
            self.pub["cloud"].publish(cloud_of_stamp(stamp))
        self.publish_set(stamp)
        self.pub["constraint"].publish(make_constraint(stamp))
        deadline = time.time() + 5.0
        while time.time() < deadline:
            with self.lock:
                if stamp.to_nsec() in self.constraint_points:
                    return self.constraint_points[stamp.to_nsec()]
            time.sleep(0.05)
        return None

    def test_3_constraint_cloud_malformed_inputs(self):
        self.assertIsNotNone(self.good_cloud(30.0), "no cloud for the valid plane")
        square = [(100, 60), (260, 60), (260, 200), (100, 200)]  # in the 320x240 cloud, right of column 40
        failures = []
        good = self.constraint_case(lambda s: constraint_msg(s, square))
        self.assertIsNotNone(good, "no constraint_points for a valid constraint")
        self.assertGreater(good.width, 1000, "too few constraint points for a valid constraint")
        full = self.constraint_case(lambda s: constraint_msg(s, [(2 * x, 2 * y) for x, y in square], 640, 480))
        self.assertTrue(full is not None and full.width > 1000,
                        "a constraint on the full-size image (same view) selected no points")

        cases = [  # (name, constraint, reason); each is answered with empty constraint points
            ("a NaN vertex", lambda s: constraint_msg(s, square[:3] + [(NAN, 100)]), "invalid polygon"),
            ("2 vertices", lambda s: constraint_msg(s, square[:2]), "invalid polygon"),
            ("no vertices", lambda s: constraint_msg(s, []), "invalid polygon"),
            ("a vertex at 1e30", lambda s: constraint_msg(s, square[:3] + [(1e30, 100)]), "invalid polygon"),
            ("image size 0", lambda s: constraint_msg(s, square, 0, 0), "constraint size mismatch"),
            ("image of another aspect", lambda s: constraint_msg(s, square, 320, 180), "constraint size mismatch"),
        ]
        counted = {}
        for name, make_constraint, reason in cases:
            key = "dropped: " + reason
            before = self.counter("constraint cloud", key)
            points = self.constraint_case(make_constraint)
            after = self.wait_counter("constraint cloud", key, before)
            counted[name] = after - before
            if points is None:
                failures.append("%s: no constraint_points at all" % name)
            elif points.width != 0:
                failures.append("%s: %d constraint points" % (name, points.width))
            if after <= before:
                failures.append("%s: not counted under '%s'" % (name, key))
            again = self.constraint_case(lambda s: constraint_msg(s, square))
            if again is None or again.width == 0:
                failures.append("%s: no constraint points for a valid constraint after it" % name)
            self.assert_manager_alive(name)

        # Malformed clouds on points2 (ours, of the constraint's stamp; the nodelet's own cloud of
        # that stamp comes later and must still be the one used).
        clouds = [
            ("an unorganized cloud", lambda s: cloud_msg(s, 320 * 240, 1)),
            ("a cloud without z", lambda s: cloud_msg(s, 320, 240, fields=("x", "y"))),
            ("a field outside the point", lambda s: cloud_msg(s, 320, 240, offsets=[0, 4, 4000])),
            ("a truncated cloud", lambda s: (lambda m: (setattr(m, "data", m.data[:100]), m)[1])(
                cloud_msg(s, 320, 240))),
        ]
        for name, make_cloud in clouds:
            before = self.counter("constraint cloud", "dropped: malformed cloud")
            points = self.constraint_case(lambda s: constraint_msg(s, square), cloud_of_stamp=make_cloud)
            after = self.wait_counter("constraint cloud", "dropped: malformed cloud", before)
            counted[name] = after - before
            if after <= before:
                failures.append("%s: not counted as a malformed cloud" % name)
            if points is None or points.width == 0:
                failures.append("%s: the dense cloud's own cloud was not used after it" % name)
            self.assert_manager_alive(name)
        rospy.loginfo("nodelet faults: %d constraint cases, %d cloud cases, counted: %s",
                      len(cases), len(clouds), counted)
        self.assertFalse(failures, "\n".join(failures))

    # ---- time -------------------------------------------------------------------------------------
    def test_4_stamps_going_back(self):
        """As a bag played with --loop: stamps jump back 60 s, then go on from there."""
        self.assertIsNotNone(self.good_cloud(30.0), "no cloud before the jump")
        square = [(100, 60), (260, 60), (260, 200), (100, 200)]
        resets = self.counter("dense cloud", "synchronizer resets (stamps went back)")
        cache_resets = self.counter("constraint cloud", "cache resets (stamps went back)")
        # A few sets with half of their messages back in time first: the synchronizer holds a mix.
        for _ in range(3):
            now = rospy.Time.now()
            back = now - rospy.Duration(60.0)
            self.publish_set(now, right=image_msg(self.right, back, frame_id="stereo_right"),
                             right_info=info_msg(back, True, *self.size))
            time.sleep(1.0 / RATE_HZ)
        cloud = self.good_cloud(stamp_offset=-60.0)
        self.assertIsNotNone(cloud, "no cloud after the stamps went back")
        self.assertGreater(self.wait_counter("dense cloud", "synchronizer resets (stamps went back)", resets),
                           resets, "the jump back was not counted as a synchronizer reset")
        # The constraint cloud pairs by stamp: it must match the new, older stamps.
        stamp = rospy.Time.now() - rospy.Duration(59.0)
        self.publish_set(stamp)
        self.pub["constraint"].publish(constraint_msg(stamp, square))
        deadline = time.time() + 5.0
        while time.time() < deadline and stamp.to_nsec() not in self.constraint_points:
            time.sleep(0.05)
        self.assertIn(stamp.to_nsec(), self.constraint_points, "no constraint points after the jump back")
        self.assertGreater(self.wait_counter("constraint cloud", "cache resets (stamps went back)", cache_resets),
                           cache_resets, "the jump back was not counted as a cache reset")
        # And forward again to the current time (a bag's next loop starting, a live camera).
        self.assertIsNotNone(self.good_cloud(), "no cloud after the stamps came forward again")
        self.assert_manager_alive("stamps going back")

    def test_5_exact_sync_after_stamps_go_back(self):
        """ExactTime (the /exact nodelet): unfinished sets at the current time, then a valid stream
        60 s back in time, as a camera driver restarting with an older clock."""
        w, h = self.size
        pub = {name: rospy.Publisher("/exact/" + name, cls, queue_size=20) for name, cls in (
            ("left/image_raw", Image), ("right/image_raw", Image), ("left/camera_info", CameraInfo),
            ("right/camera_info", CameraInfo))}
        clouds = {}
        sub = rospy.Subscriber("/exact/points2", PointCloud2, lambda m: clouds.setdefault(m.header.stamp.to_nsec(), m),
                               queue_size=5, buff_size=2 ** 24)
        deadline = time.time() + 20.0
        while time.time() < deadline and not all(p.get_num_connections() for p in pub.values()):
            time.sleep(0.1)

        def publish(stamp, right=True):
            pub["left/camera_info"].publish(info_msg(stamp, False, w, h))
            pub["left/image_raw"].publish(image_msg(self.left, stamp))
            if right:
                pub["right/camera_info"].publish(info_msg(stamp, True, w, h))
                pub["right/image_raw"].publish(image_msg(self.right, stamp, frame_id="stereo_right"))

        for _ in range(3):  # the nodelet works
            publish(rospy.Time.now())
            time.sleep(1.0 / RATE_HZ)
        deadline = time.time() + 10.0
        while time.time() < deadline and not clouds:
            time.sleep(0.1)
        self.assertTrue(clouds, "no cloud from the ExactTime nodelet")
        for _ in range(15):  # more unfinished sets than its queue (10) holds: the right camera stops
            publish(rospy.Time.now(), right=False)
            time.sleep(1.0 / RATE_HZ)
        back = []
        deadline = time.time() + 10.0
        while time.time() < deadline and not any(s in clouds for s in back):
            stamp = rospy.Time.now() - rospy.Duration(60.0)
            publish(stamp)
            back.append(stamp.to_nsec())
            time.sleep(1.0 / RATE_HZ)
        sub.unregister()
        self.assertTrue(any(s in clouds for s in back), "ExactTime gave no cloud after the stamps went back")
        self.assert_manager_alive("exact sync after stamps going back")

    def test_6_matching_process_killed(self):
        """Stereo matching runs in softtrack_stereo_matcher, a child of the manager that leads a
        session (an autogroup) of its own at ~matching_nice (13 in nodelet_faults.test), in
        SCHED_IDLE; killed, it costs a pair and is started again, and the manager goes on."""
        self.assertIsNotNone(self.good_cloud(30.0), "no cloud for the valid plane")
        pid = int(self.wait_counter("dense cloud", "matching process", 0))
        self.assertGreater(pid, 0, "no matching process: %s" % self.diagnostics["dense cloud"])
        with open("/proc/%d/stat" % pid) as f:
            stat = f.read()
        self.assertIn("(softtrack_stere", stat)  # the kernel keeps 15 characters of the name
        self.assertEqual(int(stat.rsplit(")", 1)[1].split()[1]), self.manager_pid, "not the manager's child")
        self.assertEqual(os.getsid(pid), pid, "the matcher does not lead a session of its own")
        self.assertEqual(thread_policy(pid, pid), 5, "the matcher is not SCHED_IDLE")
        if os.path.exists("/proc/%d/autogroup" % pid):
            with open("/proc/%d/autogroup" % pid) as f:
                self.assertIn("nice 13", f.read())
        starts = self.counter("dense cloud", "matching process starts")
        failed = self.counter("dense cloud", "dropped: matching failed")
        os.kill(pid, signal.SIGKILL)
        self.assertIsNotNone(self.good_cloud(), "no cloud after the matching process was killed")
        self.assertGreater(self.wait_counter("dense cloud", "dropped: matching failed", failed), failed,
                           "the pair the dead matcher could not match was not counted")
        self.assertGreater(self.wait_counter("dense cloud", "matching process starts", starts), starts)
        new_pid = int(self.wait_counter("dense cloud", "matching process", 0))
        self.assertNotIn(new_pid, (0, pid))
        self.assert_manager_alive("matching process killed")

    def test_7_projection_that_is_no_camera(self):
        """A camera_info whose P is no camera (fx = fy = 0, a negative fx, the principal point outside
        the image) is refused as a zero K is: counted, no cloud, no rectified left image (fx = fy =
        0 used to give an all-black one, a negative fx a mirrored one)."""
        self.assertIsNotNone(self.good_cloud(30.0), "no cloud for the valid plane")
        w, h = self.size

        def with_p(stamp, right, changes):
            msg = info_msg(stamp, right, w, h)
            values = list(msg.P)
            for i, v in changes.items():
                values[i] = v
            msg.P = values
            return msg

        cases = [  # P = [fx 0 cx Tx; 0 fy cy Ty; 0 0 1 0]
            ("fx = fy = 0", {0: 0.0, 5: 0.0}),
            ("negative fx", {0: -FOCAL_PX}),
            ("cx outside the image", {2: float(w) + 10.0}),
            ("cy outside the image", {6: -1.0}),
        ]
        failures = []
        for name, changes in cases:
            dropped = self.counter("dense cloud", "dropped: invalid camera_info")
            refused = self.counter("dense cloud", "left image refused: invalid camera_info")
            bad = self.publish_bad(lambda s: dict(left_info=with_p(s, False, changes),
                                                  right_info=with_p(s, True, changes)))
            cloud = self.good_cloud()
            if self.wait_counter("dense cloud", "dropped: invalid camera_info", dropped) <= dropped:
                failures.append("%s: no pair counted under 'dropped: invalid camera_info'" % name)
            if self.wait_counter("dense cloud", "left image refused: invalid camera_info", refused) <= refused:
                failures.append("%s: no left image counted as refused" % name)
            with self.lock:
                leaked_clouds = [s for s in bad if s in self.clouds]
                leaked_images = [s for s in bad if s in self.rect_stamps]
            if leaked_clouds or leaked_images:
                failures.append("%s: gave %d clouds and %d rectified left images"
                                % (name, len(leaked_clouds), len(leaked_images)))
            if cloud is None:
                failures.append("%s: no cloud from the valid pairs after it" % name)
            elif cloud.header.stamp.to_nsec() not in self.rect_stamps:  # else the check above sees nothing
                failures.append("%s: no rectified left image for a valid pair after it" % name)
            self.assert_manager_alive(name)
        self.assertFalse(failures, "\n".join(failures))

    def test_8_second_publisher_loses_nothing(self):
        """Another node publishing on the left image topic (its own header.seq from 0, interleaved
        with the camera's) is no loss: 'lost before the callback' counted 990 from about 45 such
        messages when the numbers of both publishers were read as one sequence."""
        self.assertIsNotNone(self.good_cloud(30.0), "no cloud for the valid plane")
        key = "lost before the callback: left images"
        time.sleep(1.5)  # the diagnostics of what came before
        before = self.counter("dense cloud", key)
        injected = 45
        intruder = subprocess.Popen([sys.executable, "-c", SECOND_PUBLISHER, NS + "left/image_raw", str(injected)])
        try:
            self.good_cloud(seconds=1.0)  # the camera goes on meanwhile
            deadline = time.time() + 20.0
            while intruder.poll() is None and time.time() < deadline:
                self.publish_set(rospy.Time.now())
                time.sleep(1.0 / RATE_HZ)
            self.assertEqual(intruder.wait(timeout=10.0), 0, "the second publisher failed")
            self.assertIsNotNone(self.good_cloud(), "no cloud after the second publisher")
        finally:
            if intruder.poll() is None:
                intruder.kill()
        time.sleep(2.5)  # two diagnostics periods
        lost = self.counter("dense cloud", key) - before
        rospy.loginfo("nodelet faults: %d messages of a second publisher: %d counted as lost", injected, lost)
        # a few may really be lost on a loaded machine (queues of 5); the interleaving gave hundreds
        self.assertLessEqual(lost, 5, "%d of the camera's left images counted lost after %d messages of a "
                                      "second publisher" % (lost, injected))
        self.assert_manager_alive("a second publisher")


#: a second node on a topic: argv topic, count; empty images (their own seq from 0) at 20 Hz
SECOND_PUBLISHER = """
import sys, time
import rospy
from sensor_msgs.msg import Image
rospy.init_node("second_publisher", anonymous=True, disable_signals=True)
pub = rospy.Publisher(sys.argv[1], Image, queue_size=50)
deadline = time.time() + 10.0
while pub.get_num_connections() == 0 and time.time() < deadline:
    time.sleep(0.05)
time.sleep(0.5)
for _ in range(int(sys.argv[2])):
    msg = Image()
    msg.header.stamp, msg.header.frame_id, msg.encoding = rospy.Time.now(), "intruder", "bgr8"
    pub.publish(msg)
    time.sleep(0.05)
time.sleep(0.5)
"""


if __name__ == "__main__":
    rostest.rosrun("softtrack", "nodelet_faults", NodeletFaultsTest)
