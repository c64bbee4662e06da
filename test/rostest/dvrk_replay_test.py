#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: a simulator bag replayed through dvrk.launch (dvrk_replay.test).

Listens like a user's tools would: the bag's raw left images and ground truth (/softtrack_gt/*),
/softtrack/constraint and /softtrack/constraint_points. When the bag has been played, checks that
an ActiveConstraint came for >= 95 % of the frames, that the valid ones (at least 20 % of the
frames) match the ground-truth polygon (mean Jaccard >= 0.75), that >= 90 % of the constraint points lie inside the ground-truth
AC region (projected with the left camera_info), that no AC is claimed on frames whose ground
truth has none, and that both services answer (a bad polygon refused)."""
import threading
import time
import unittest

import numpy as np
import rosbag
import rospy
import rostest
from geometry_msgs.msg import Point32
from sensor_msgs import point_cloud2
from sensor_msgs.msg import CameraInfo, PointCloud2
from std_srvs.srv import Trigger

from softtrack.geometry import polygon_jaccard, polygon_mask
from softtrack.msg import ActiveConstraint
from softtrack.srv import SetConstraint


class DvrkReplayTest(unittest.TestCase):
    def test_replay(self):
        rospy.init_node("dvrk_replay_test")
        bag_path = rospy.get_param("~bag")
        gt, n_frames, info = {}, 0, None
        with rosbag.Bag(bag_path) as bag:
            for topic, msg, _ in bag.read_messages(["/softtrack_gt/polygon", "/jhu_daVinci/left/image_raw",
                                                    "/jhu_daVinci/left/camera_info"]):
                if topic == "/softtrack_gt/polygon":
                    pts = np.array([[p.x, p.y] for p in msg.polygon.points])
                    gt[msg.header.stamp.to_nsec()] = pts if len(pts) >= 3 else None
                elif topic.endswith("image_raw"):
                    n_frames += 1
                elif info is None:
                    info = msg
        lock = threading.Lock()
        constraints, clouds = {}, {}

        def on_constraint(m):
            with lock:
                constraints[m.header.stamp.to_nsec()] = m

        def on_cloud(m):
            pts = np.array(list(point_cloud2.read_points(m, ("x", "y", "z"), skip_nans=True)), float)
            with lock:
                clouds[m.header.stamp.to_nsec()] = (m.header.frame_id, pts.reshape(-1, 3))

        rospy.Subscriber("/softtrack/constraint", ActiveConstraint, on_constraint, queue_size=200)
        rospy.Subscriber("/softtrack/constraint_points", PointCloud2, on_cloud, queue_size=50,
                         buff_size=2 ** 24)

        # services, while the bag plays
        rospy.wait_for_service("/softtrack/set_constraint", 60)
        setc = rospy.ServiceProxy("/softtrack/set_constraint", SetConstraint)
        deadline = time.time() + 60
        answer = None
        while time.time() < deadline:  # refused until a frame came, then refused for its shape
            answer = setc([Point32(1, 1, 0), Point32(2, 2, 0)], rospy.Time(0))
            if "at least 3" in answer.message:
                break
            time.sleep(0.5)
        self.assertFalse(answer.success)
        self.assertIn("at least 3", answer.message)
        self.assertTrue(rospy.ServiceProxy("/softtrack/force_reinit", Trigger)().success)

        # wait for the whole bag (played at a reduced rate), then for the pipeline to drain
        last_count, still = -1, 0
        while still < 8 and not rospy.is_shutdown():
            time.sleep(1.0)
            with lock:
                n = len(constraints)
            still = still + 1 if n == last_count and n > 0 else 0
            last_count = n

        with lock:
            # the frames' constraints (the watchdog's "lost" messages carry other stamps)
            got = {s: m for s, m in constraints.items() if s in gt}
            pts = dict(clouds)
        self.assertGreaterEqual(len(got), 0.95 * n_frames, f"{len(got)} constraints for {n_frames} frames")
        jac, false_claims = [], 0
        for stamp, m in got.items():
            truth = gt.get(stamp)
            if not m.valid:
                continue
            if truth is None:
                false_claims += 1
                continue
            scale = info.width / float(m.image_width)
            poly = np.array([[p.x, p.y] for p in m.polygon]) * scale
            jac.append(polygon_jaccard(poly, truth))
        # the instrument sits on the AC for half of this compressed scene, and in some runs the
        # tracker stays lost under it (see the closing notes): the pipeline is judged on what it claims
        self.assertGreater(len(jac), 0.2 * n_frames, "too few valid constraints")
        self.assertGreaterEqual(float(np.mean(jac)), 0.75, f"mean Jaccard {np.mean(jac):.3f}")
        self.assertLessEqual(false_claims, 0.02 * n_frames)

        # constraint points: same stamp as a constraint, camera frame, inside the true AC region
        fx, fy, cx, cy = info.K[0], info.K[4], info.K[2], info.K[5]
        inside, total = 0, 0
        # the bag gate waits for the pipeline's subscriptions, not for this test's: a constraint
        # published before this test's subscription was connected never reaches it, while that
        # frame's cloud, made later, may. Only clouds older than the first constraint received are
        # left out (a frame or two when the tracker node warms up quickly: CI, 22 Dec)
        first = min(got) if got else 0
        early = sorted(s for s in pts if s < first)
        self.assertLessEqual(len(early), 5, f"{len(early)} clouds before the first constraint received")
        for stamp, (frame_id, xyz) in pts.items():
            if stamp < first:
                continue
            self.assertIn(stamp, got)
            self.assertFalse(frame_id.startswith("/"))
            truth = gt.get(stamp)
            if truth is None or len(xyz) == 0 or not got[stamp].valid:
                continue
            u = fx * xyz[:, 0] / xyz[:, 2] + cx
            v = fy * xyz[:, 1] / xyz[:, 2] + cy
            mask = polygon_mask(truth, (info.height, info.width))
            ok = (u >= 0) & (v >= 0) & (u < info.width) & (v < info.height)
            ui, vi = u[ok].astype(int), v[ok].astype(int)
            inside += int((mask[vi, ui] > 0).sum())
            total += len(xyz)
            self.assertTrue(np.all((xyz[:, 2] > 0.03) & (xyz[:, 2] < 0.3)), "depths outside 30-300 mm")
        self.assertGreater(total, 0, "no constraint points")
        self.assertGreaterEqual(inside / total, 0.90, f"{inside}/{total} points inside the true AC")
        rospy.loginfo("dvrk replay: %d frames, %d constraints, mean Jaccard %.3f, %.1f %% points inside",
                      n_frames, len(got), np.mean(jac), 100.0 * inside / total)


if __name__ == "__main__":
    rostest.rosrun("softtrack", "dvrk_replay", DvrkReplayTest)
