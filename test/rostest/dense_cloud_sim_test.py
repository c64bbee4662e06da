#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: softtrack/DenseCloudNodelet with its defaults on simulator frames (dense_cloud_sim.test).

Renders a few frames of the simulator's exp1 scene (camera motion over textured tissue, ground-truth
depth of the left view), publishes them as the dVRK does (raw topics, camera_info, separate stamps
and frame ids), and compares each cloud's depth with the ground truth at the cloud's resolution,
the way tools/eval_dense_cloud.py does (same functions): median absolute error <= 1 mm and >= 90 %
valid matchable pixels, over pixels 50-150 mm away.
"""
import os
import sys
import time
import unittest

import numpy as np
import rospy
import rostest
from sensor_msgs.msg import CameraInfo, Image, PointCloud2

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tools"))
from eval_dense_cloud import block_mean_depth, evaluate_frame  # noqa: E402
from softtrack.sim.bag import camera_info_msg  # noqa: E402

NS = "/jhu_daVinci/"
FRAMES = (0, 5, 11)  # of a 12-frame exp1: start, mid-pan, zoomed
FACTOR = 2  # the nodelet's default
NUM_DISPARITIES = 48  # the nodelet's default (cfg/DenseCloud.cfg)


def camera_info(rig, right, stamp, frame_id):
    return camera_info_msg(rig, right, frame_id, stamp)


def image(bgr, stamp, frame_id):
    msg = Image()
    msg.header.stamp, msg.header.frame_id = stamp, frame_id
    msg.height, msg.width = bgr.shape[:2]
    msg.encoding, msg.step = "bgr8", bgr.shape[1] * 3
    msg.data = np.ascontiguousarray(bgr).tobytes()
    return msg


def cloud_depth_mm(cloud):
    offset = {f.name: f.offset for f in cloud.fields}["z"]
    raw = np.frombuffer(cloud.data, dtype=np.uint8).reshape(cloud.height, cloud.width, cloud.point_step)
    return 1000.0 * raw[:, :, offset:offset + 4].copy().view(np.float32)[:, :, 0].astype(np.float64)


class DenseCloudSimTest(unittest.TestCase):
    def test_depth_accuracy_on_simulated_tissue(self):
        from softtrack.sim.scene import Scene

        clouds = {}
        rospy.Subscriber(NS + "points2", PointCloud2, lambda c: clouds.__setitem__(c.header.stamp, c),
                         queue_size=10, buff_size=2**26)
        pubs = [rospy.Publisher(NS + t, cls, queue_size=2) for t, cls in
                (("left/camera_info", CameraInfo), ("right/camera_info", CameraInfo),
                 ("left/image_raw", Image), ("right/image_raw", Image))]
        deadline = time.time() + 20.0
        while time.time() < deadline and not all(p.get_num_connections() for p in pubs):
            time.sleep(0.1)
        self.assertTrue(all(p.get_num_connections() for p in pubs), "the nodelet never subscribed")

        scene = Scene("exp1", seed=0, frames=12)
        rig = scene.rig
        totals = {"matchable": 0, "valid_matchable": 0}
        errors = []
        try:
            for index in FRAMES:
                frame = scene.render(index)
                # Repeat the frame with fresh stamps until its cloud comes (the first pairs warm up).
                for attempt in range(20):
                    stamp = rospy.Time.now()
                    right_stamp = stamp + rospy.Duration.from_sec(0.004)  # the dVRK's separate stamps
                    for pub, msg in zip(pubs, (
                            camera_info(rig, False, stamp, "/jhu_daVinci_left"),
                            camera_info(rig, True, right_stamp, "/jhu_daVinci_right"),
                            image(frame.left, stamp, "/jhu_daVinci_left"),
                            image(frame.right, right_stamp, "/jhu_daVinci_right"))):
                        pub.publish(msg)
                    wait_until = time.time() + 0.5
                    while time.time() < wait_until and stamp not in clouds:
                        time.sleep(0.02)
                    if stamp in clouds:
                        break
                self.assertIn(stamp, clouds, "no cloud for simulator frame %d" % index)
                estimate = cloud_depth_mm(clouds[stamp])
                truth = block_mean_depth(frame.depth_mm.astype(np.float64), FACTOR)
                self.assertEqual(estimate.shape, truth.shape)
                r = evaluate_frame(estimate, truth, rig.focal_px / FACTOR, rig.baseline_mm, NUM_DISPARITIES,
                                   50.0, 150.0)
                self.assertGreater(r["counted"], 0.5 * truth.size, "frame %d: too little tissue in 50-150 mm" % index)
                totals["matchable"] += r["matchable"]
                totals["valid_matchable"] += r["valid_matchable"]
                errors.append(r["errors"])
        finally:
            scene.close()
        errors = np.concatenate(errors)
        median = float(np.median(errors))
        valid = totals["valid_matchable"] / totals["matchable"]
        print("[dense cloud on simulator exp1 frames %s] median |dz| %.3f mm, valid %.1f %%"
              % (FRAMES, median, 100 * valid))
        self.assertLessEqual(median, 1.0)
        self.assertGreaterEqual(valid, 0.9)


if __name__ == "__main__":
    rospy.init_node("dense_cloud_sim_test")
    rostest.rosrun("softtrack", "dense_cloud_sim", DenseCloudSimTest)
