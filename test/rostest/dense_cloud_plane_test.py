#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest for softtrack/DenseCloudNodelet (launched by dense_cloud_plane.test in /stereo).

Publishes a synthetic stereo pair of a textured fronto-parallel plane at a known distance and
checks the cloud's depth, frame id, stamp and resolution; then publishes bad inputs (images of
different sizes, an unsupported encoding, camera_info with zero focal length / zero baseline,
left and right stamps far apart, a right stream that never arrives) and checks that none of them
produce a cloud, that the nodelet still produces the plane afterwards, and that /diagnostics counts
each kind of drop. The rectified left image needs only the left image and its camera_info: it keeps
coming while the right camera is silent.
"""
import copy
import time
import unittest

import numpy as np
import rospy
import rostest
from diagnostic_msgs.msg import DiagnosticArray
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from stereo_msgs.msg import DisparityImage

WIDTH, HEIGHT = 640, 480
FOCAL_PX = 500.0
BASELINE_M = 0.005
DISPARITY_PX = 20  # at full resolution: plane depth = f B / d
PLANE_DEPTH_M = FOCAL_PX * BASELINE_M / DISPARITY_PX  # 0.125 m
FRAME_ID = "/stereo_left_optical"  # dVRK style: the cloud must come without the leading '/'
RIGHT_FRAME_ID = "/stereo_right_optical"  # the dVRK gives each camera its own frame
RATE_HZ = 10.0
NS = "/stereo/"


def textured_plane_pair(seed=1):
    """Left and right BGR images of a textured fronto-parallel plane: right(x) = left(x + d)."""
    rng = np.random.default_rng(seed)
    # Blurred noise (box blur along both axes) gives texture at the scale of a few pixels.
    noise = rng.uniform(0, 255, size=(HEIGHT, WIDTH + DISPARITY_PX + 8)).astype(np.float32)
    kernel = np.ones(3, np.float32) / 3
    noise = np.apply_along_axis(lambda r: np.convolve(r, kernel, "same"), 1, noise)
    noise = np.apply_along_axis(lambda c: np.convolve(c, kernel, "same"), 0, noise)
    noise = (255 * (noise - noise.min()) / (noise.max() - noise.min())).astype(np.uint8)
    left = noise[:, :WIDTH]
    right = noise[:, DISPARITY_PX:DISPARITY_PX + WIDTH]
    as_bgr = lambda gray: np.ascontiguousarray(np.repeat(gray[:, :, None], 3, axis=2))
    return as_bgr(left), as_bgr(right)


def image_msg(array, stamp, encoding="bgr8", frame_id=FRAME_ID):
    msg = Image()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.height, msg.width = array.shape[:2]
    msg.encoding = encoding
    msg.step = array.strides[0]
    msg.data = array.tobytes()
    return msg


def camera_info(stamp, right, focal=FOCAL_PX, baseline=BASELINE_M):
    """An ideal rectified camera (no distortion, R = I) of the pair."""
    msg = CameraInfo()
    msg.header.stamp = stamp
    msg.header.frame_id = RIGHT_FRAME_ID if right else FRAME_ID
    msg.width, msg.height = WIDTH, HEIGHT
    msg.distortion_model = "plumb_bob"
    msg.D = [0.0] * 5
    cx, cy = (WIDTH - 1) / 2.0, (HEIGHT - 1) / 2.0
    msg.K = [focal, 0, cx, 0, focal, cy, 0, 0, 1]
    msg.R = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    msg.P = [focal, 0, cx, -focal * baseline if right else 0.0, 0, focal, cy, 0, 0, 0, 1, 0]
    return msg


def cloud_depth(cloud):
    """The organized cloud's z channel as a (height, width) float array."""
    offsets = {f.name: f.offset for f in cloud.fields}
    raw = np.frombuffer(cloud.data, dtype=np.uint8).reshape(cloud.height, cloud.width, cloud.point_step)
    return raw[:, :, offsets["z"]:offsets["z"] + 4].copy().view(np.float32)[:, :, 0]


class DenseCloudPlaneTest(unittest.TestCase):
    def setUp(self):
        self.clouds = []  # (receipt order) PointCloud2
        self.rect_images = []
        self.disparities, self.rect_infos = [], []
        self.diagnostics = None
        self.pub = {
            "left": rospy.Publisher(NS + "left/image_raw", Image, queue_size=5),
            "right": rospy.Publisher(NS + "right/image_raw", Image, queue_size=5),
            "left_info": rospy.Publisher(NS + "left/camera_info", CameraInfo, queue_size=5),
            "right_info": rospy.Publisher(NS + "right/camera_info", CameraInfo, queue_size=5),
        }
        rospy.Subscriber("/diagnostics", DiagnosticArray, self.on_diagnostics, queue_size=50)
        # dense_cloud_exact.test: ExactTime (~approximate_sync false) on ~rectified input.
        self.exact = rospy.get_param("~exact_sync", False)
        self.left, self.right = textured_plane_pair()

        # Lazy: the nodelet is up (its diagnostics arrive) but nobody listens, so it must not subscribe.
        self.wait_for(lambda: self.diagnostics is not None, 20.0, "no dense cloud status on /diagnostics")
        time.sleep(1.0)
        self.assertFalse(any(p.get_num_connections() for p in self.pub.values()),
                         "the nodelet subscribed to its inputs with nobody listening")
        self.outputs = [
            rospy.Subscriber(NS + "points2", PointCloud2, self.clouds.append, queue_size=50),
            rospy.Subscriber(NS + "left/image_rect_color", Image, self.rect_images.append, queue_size=50),
            rospy.Subscriber(NS + "disparity", DisparityImage, self.disparities.append, queue_size=50),
            rospy.Subscriber(NS + "left/camera_info_rect", CameraInfo, self.rect_infos.append, queue_size=50),
        ]
        self.wait_for(lambda: all(p.get_num_connections() for p in self.pub.values()), 20.0,
                      "the nodelet never subscribed to its four inputs")

    def wait_for(self, condition, seconds, message):
        deadline = time.time() + seconds
        while time.time() < deadline and not condition():
            time.sleep(0.1)
        self.assertTrue(condition(), message)

    def on_diagnostics(self, msg):
        for status in msg.status:
            if status.name.endswith("dense cloud"):
                self.diagnostics = {kv.key: kv.value for kv in status.values}

    def publish_phase(self, seconds, left=None, right=None, left_info=None, right_info=None,
                      right_offset=0.0, encoding="bgr8", publish_right=True, truncate_right=False,
                      left_info_offset=0.0):
        """Publish pairs at RATE_HZ for `seconds`; returns the left stamps used."""
        left = self.left if left is None else left
        right = self.right if right is None else right
        stamps = []
        rate = rospy.Rate(RATE_HZ)
        end = time.time() + seconds
        # stamps on a fixed grid one period apart, whatever the publishing delays (rospy.Rate
        # catching up after a stall of a loaded machine would otherwise bring two sets closer than
        # max_stamp_difference + the offset, and "half a frame apart" would really be in sync)
        if getattr(self, "next_stamp", None) is None or self.next_stamp < rospy.Time.now() - rospy.Duration(1.0):
            self.next_stamp = rospy.Time.now()
        while time.time() < end and not rospy.is_shutdown():
            stamp = self.next_stamp
            self.next_stamp = stamp + rospy.Duration.from_sec(1.0 / RATE_HZ)
            right_stamp = stamp + rospy.Duration.from_sec(right_offset)
            li = copy.deepcopy(left_info or camera_info(stamp, right=False))
            ri = copy.deepcopy(right_info or camera_info(right_stamp, right=True))
            li.header.stamp, ri.header.stamp = stamp + rospy.Duration.from_sec(left_info_offset), right_stamp
            self.pub["left_info"].publish(li)
            self.pub["right_info"].publish(ri)
            self.pub["left"].publish(image_msg(left, stamp, encoding))
            if publish_right:
                msg = image_msg(right, right_stamp, encoding, RIGHT_FRAME_ID)
                if truncate_right:  # header says 640x480, data holds half of it
                    msg.data = msg.data[:len(msg.data) // 2]
                self.pub["right"].publish(msg)
            stamps.append(stamp)
            rate.sleep()
        time.sleep(0.3)  # let the last pair through before the next phase
        return stamps

    def clouds_with(self, stamps):
        wanted = set(s.to_nsec() for s in stamps)
        return [c for c in self.clouds if c.header.stamp.to_nsec() in wanted]

    def assert_plane(self, cloud):
        self.assertEqual(cloud.header.frame_id, FRAME_ID.lstrip("/"))
        self.assertEqual((cloud.width, cloud.height), (WIDTH // 2, HEIGHT // 2))  # default: half
        depth = cloud_depth(cloud)
        # Columns left of the disparity range have no match by construction of block matching.
        usable = depth[:, 40:]
        valid = np.isfinite(usable)
        self.assertGreater(valid.mean(), 0.9, "too few valid points on a textured plane")
        median = float(np.median(usable[valid]))
        self.assertAlmostEqual(median, PLANE_DEPTH_M, delta=0.01 * PLANE_DEPTH_M)

    def test_plane_then_bad_inputs_then_plane(self):
        good = self.publish_phase(1.5)
        got = self.clouds_with(good)
        self.assertTrue(got, "no cloud for the synthetic plane")
        self.assert_plane(got[-1])
        rect = [m for m in self.rect_images if m.header.stamp == got[-1].header.stamp]
        self.assertTrue(rect, "no left/image_rect_color for the cloud's pair")
        self.assertEqual((rect[0].width, rect[0].height), (got[-1].width, got[-1].height))
        # The camera_info of that image describes the half-resolution rectified camera.
        info = [m for m in self.rect_infos if m.header.stamp == got[-1].header.stamp]
        self.assertTrue(info, "no left/camera_info_rect for the cloud's pair")
        self.assertEqual((info[0].width, info[0].height), (WIDTH // 2, HEIGHT // 2))
        self.assertAlmostEqual(info[0].P[0], FOCAL_PX / 2)
        self.assertAlmostEqual(info[0].P[2], ((WIDTH - 1) / 2.0 + 0.5) / 2 - 0.5)
        disparity = [m for m in self.disparities if m.header.stamp == got[-1].header.stamp]
        self.assertTrue(disparity, "no disparity image for the cloud's pair")
        d = disparity[0]
        values = np.frombuffer(d.image.data, np.float32).reshape(d.image.height, d.image.width)[:, 40:]
        self.assertAlmostEqual(float(np.median(values[values >= d.min_disparity])), DISPARITY_PX / 2.0,
                               delta=0.1)
        self.assertAlmostEqual(d.f * d.T / (DISPARITY_PX / 2.0), PLANE_DEPTH_M, places=6)

        if not self.exact:
            # A driver that stamps camera_info a little apart from its image: the left image's own
            # path (ExactTime) never pairs them, the stereo set does, and publishes the image itself.
            late_info = self.publish_phase(1.5, left_info_offset=0.002)
            self.assertTrue(self.clouds_with(late_info), "no cloud with the left camera_info 2 ms late")
            wanted = set(s.to_nsec() for s in late_info)
            late_rect = [m for m in self.rect_images if m.header.stamp.to_nsec() in wanted]
            self.assertGreaterEqual(len(late_rect), len(late_info) // 2,
                                    "%d rectified images for %d frames with the left camera_info 2 ms late"
                                    % (len(late_rect), len(late_info)))

        narrow = np.ascontiguousarray(self.right[:, :WIDTH - 16])
        gray16 = np.zeros((HEIGHT, WIDTH), np.uint16)
        phases = {
            "images of different sizes": dict(right=narrow),
            "unsupported encoding": dict(left=gray16, right=gray16, encoding="mono16"),
            "truncated image data": dict(truncate_right=True),
            "zero focal length": dict(
                left_info=camera_info(rospy.Time(), right=False, focal=0.0),
                right_info=camera_info(rospy.Time(), right=True, focal=0.0)),
            "zero baseline": dict(right_info=camera_info(rospy.Time(), right=True, baseline=0.0)),
            "left and right focal lengths differ": dict(
                right_info=camera_info(rospy.Time(), right=True, focal=1.5 * FOCAL_PX)),
            # Half a frame period: no right stamp is ever within max_stamp_difference of a left one.
            "stamps half a frame apart": dict(right_offset=0.5 / RATE_HZ),
        }
        expected = ["dropped: image size mismatch", "dropped: unsupported encoding", "dropped: malformed image",
                    "dropped: invalid camera_info", "dropped: not synchronized",
                    "dropped: inputs never synchronized",
                    # the left image's own path refuses what concerns it
                    "left image refused: unsupported encoding", "left image refused: invalid camera_info"]
        if self.exact:  # ExactTime never pairs unequal stamps: the watchdog reports them
            phases = {"stamps half a frame apart": phases["stamps half a frame apart"]}
            expected = ["dropped: inputs never synchronized"]
        bad = []
        for name, inputs in phases.items():
            stamps = self.publish_phase(1.0, **inputs)
            self.assertEqual(len(self.clouds_with(stamps)), 0, "%s produced a cloud" % name)
            bad += stamps
        stamps = self.publish_phase(2.5, publish_right=False)  # right camera silent
        self.assertEqual(len(self.clouds_with(stamps)), 0, "left images alone produced a cloud")
        # ... but the tracker's input goes on: the rectified left image needs only the left camera
        silent = set(s.to_nsec() for s in stamps)
        rect_alone = [m for m in self.rect_images if m.header.stamp.to_nsec() in silent]
        self.assertGreaterEqual(len(rect_alone), len(stamps) // 2,
                                "%d rectified images for %d left images with the right camera silent"
                                % (len(rect_alone), len(stamps)))
        self.assertEqual((rect_alone[-1].width, rect_alone[-1].height), (WIDTH // 2, HEIGHT // 2))
        self.assertEqual(rect_alone[-1].header.frame_id, FRAME_ID.lstrip("/"))
        bad += stamps

        good_again = self.publish_phase(1.5)
        got = self.clouds_with(good_again)
        self.assertTrue(got, "no cloud after the bad inputs: nodelet dead or stuck")
        self.assert_plane(got[-1])

        if not self.exact:
            # dynamic_reconfigure: full resolution from the next pair on (disparity range 32 covers 20 px).
            import dynamic_reconfigure.client
            client = dynamic_reconfigure.client.Client(NS + "dense_cloud", timeout=10.0)
            client.update_configuration({"downsampling_factor": 1})
            full_resolution = self.publish_phase(1.0)
            full = self.clouds_with(full_resolution)
            self.assertTrue(full, "no cloud after reconfiguring")
            self.assertEqual((full[-1].width, full[-1].height), (WIDTH, HEIGHT))
            depth = cloud_depth(full[-1])[:, 80:]
            self.assertAlmostEqual(float(np.nanmedian(depth)), PLANE_DEPTH_M, delta=0.01 * PLANE_DEPTH_M)
            good_again += full_resolution

        # Diagnostics count each kind of drop (published about once a second).
        good_clouds = len(self.clouds_with(good + good_again))
        deadline = time.time() + 5.0
        while time.time() < deadline:
            d = self.diagnostics or {}
            # (the status is a snapshot of up to a second ago: wait for one that counts what came)
            if (all(int(d.get(k, 0)) >= 1 for k in expected)
                    and int(d.get("processed pairs", 0)) >= good_clouds
                    and int(d.get("rectified left images", 0)) >= len(self.rect_images) - 2):
                break
            time.sleep(0.2)
        d = self.diagnostics
        self.assertIsNotNone(d, "no dense cloud status on /diagnostics")
        for key in expected:
            self.assertGreaterEqual(int(d.get(key, 0)), 1, "%s not counted: %s" % (key, d))
        if not self.exact:  # zero focal length, zero baseline, unequal focal lengths
            self.assertGreaterEqual(int(d["dropped: invalid camera_info"]), 3)
        self.assertGreaterEqual(int(d["rectified left images"]), len(self.rect_images) - 2)  # (in flight)
        # images leave in stamp order, whichever callback thread finished first
        rect_stamps = [m.header.stamp.to_nsec() for m in self.rect_images]
        self.assertEqual(rect_stamps, sorted(rect_stamps), "rectified images out of stamp order")

        # Lazy again: once the last output subscriber leaves, the nodelet unsubscribes its inputs.
        for subscriber in self.outputs:
            subscriber.unregister()
        self.wait_for(lambda: not any(p.get_num_connections() for p in self.pub.values()), 10.0,
                      "the nodelet kept its inputs with nobody listening")
        self.assertGreaterEqual(int(d["processed pairs"]), good_clouds)


if __name__ == "__main__":
    rospy.init_node("dense_cloud_plane_test")
    rostest.rosrun("softtrack", "dense_cloud_plane", DenseCloudPlaneTest)
