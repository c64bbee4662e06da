#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest of the tracker node (tracker_node.test): a real in-vivo frame under a known motion is
published as the rectified left image (640x360, dVRK-style frame id with a leading '/'); every
ActiveConstraint is checked against the true polygon; then the services and malformed images."""
import subprocess
import threading
import time
import unittest

import cv2
import numpy as np
import rospy
import rostest
from cv_bridge import CvBridge
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import Point32
from sensor_msgs.msg import Image
from std_srvs.srv import Trigger

from softtrack.geometry import polygon_jaccard
from softtrack.msg import ActiveConstraint
from softtrack.srv import SetConstraint, SetConstraintRequest
from softtrack.synthetic import Motion, make_sequence

FRAME_ID = "/left_frame"
RATE = 10.0  # frames a second: CI shares two cores with the test itself


class TrackerNodeTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        rospy.init_node("tracker_node_test")
        full = make_sequence(75, Motion(pan=(2.0, 1.0)))
        cls.frames = [cv2.resize(f, (640, 360), interpolation=cv2.INTER_AREA) for f in full.frames]
        cls.truth = [t * 0.5 for t in full.truth]
        cls.bridge = CvBridge()
        cls.pub = rospy.Publisher("/camera/image_rect_color", Image, queue_size=5)
        cls.received = {}
        cls.lock = threading.Lock()
        cls.diag = []
        rospy.Subscriber("/softtrack/constraint", ActiveConstraint, cls.on_constraint, queue_size=100)
        rospy.Subscriber("/diagnostics", DiagnosticArray, cls.diag.append, queue_size=10)
        deadline = time.time() + 30
        while cls.pub.get_num_connections() == 0 and time.time() < deadline:
            time.sleep(0.1)
        cls.stamps = {}

    @classmethod
    def on_constraint(cls, msg):
        with cls.lock:
            cls.received[msg.header.stamp.to_nsec()] = msg

    def publish(self, frame, stamp=None, encoding="bgr8"):
        msg = self.bridge.cv2_to_imgmsg(frame, encoding=encoding)
        msg.header.stamp = stamp or rospy.Time.now()
        msg.header.frame_id = FRAME_ID
        self.pub.publish(msg)
        return msg.header.stamp

    def stream(self, indices):
        rate = rospy.Rate(RATE)
        sent = []
        for i in indices:
            sent.append((i, self.publish(self.frames[i])))
            rate.sleep()
        time.sleep(1.0)
        return sent

    def node_stats(self):
        for d in reversed(self.diag):
            for st in d.status:
                if st.name.endswith("softtrack: tracker"):
                    return {kv.key: kv.value for kv in st.values}
        return {}

    def test_1_tracks_real_tissue_with_the_true_polygon(self):
        sent = self.stream(range(len(self.frames)))
        with self.lock:
            got = {i: self.received.get(s.to_nsec()) for i, s in sent}
        answered = [i for i, m in got.items() if m is not None]
        self.assertGreaterEqual(len(answered), 0.95 * len(sent), "constraints for too few frames")
        valid = [i for i in answered if got[i].valid]
        self.assertGreaterEqual(len(valid), 0.95 * len(sent))
        jac = [polygon_jaccard(np.array([[p.x, p.y] for p in got[i].polygon]), self.truth[i]) for i in valid]
        self.assertGreaterEqual(min(jac), 0.85, f"worst Jaccard {min(jac):.3f}")
        m = got[valid[-1]]
        self.assertEqual(m.header.frame_id, "left_frame")  # no leading slash
        self.assertEqual((m.image_width, m.image_height), (640, 360))
        self.assertTrue(m.phase in ("init", "tracking"))
        self.assertGreater(m.live_trackers, 10)
        # no instrument in these frames: the share of the AC instruments cover is known and small
        self.assertTrue(all(0.0 <= got[i].occluded_fraction <= 0.2 for i in valid))
        self.__class__.stamps = dict(sent)

    def test_2_services_refuse_bad_polygons_and_accept_good_ones(self):
        rospy.wait_for_service("/softtrack/set_constraint", 10)
        setc = rospy.ServiceProxy("/softtrack/set_constraint", SetConstraint)
        P = lambda pts: [Point32(x, y, 0) for x, y in pts]
        zero = rospy.Time(0)
        cases = [
            (P([(10, 10), (50, 50)]), zero, "at least 3"),
            (P([(10, 10), (900, 10), (10, 50)]), zero, "outside"),
            (P([(10, 10), (60, 50), (60, 10), (10, 40)]), zero, "self-intersecting"),
            (P([(10, 10), (float("nan"), 10), (10, 50)]), zero, "non-finite"),
            (P([(100 + 50 * np.cos(t), 100 + 50 * np.sin(t)) for t in np.linspace(0, 6.2, 300)]), zero,
             "at most"),
            (P([(200, 100), (400, 100), (300, 250)]), rospy.Time(12345, 0), "unknown stamp"),
        ]
        for polygon, stamp, words in cases:
            answer = setc(polygon, stamp)
            self.assertFalse(answer.success, words)
            self.assertIn(words, answer.message)
        # a good polygon on a frame it still has (the last one streamed), then tracked onwards
        pts = self.truth[5]
        stamp = self.publish(self.frames[5])
        time.sleep(0.5)
        answer = setc(P(pts), stamp)
        self.assertTrue(answer.success, answer.message)
        sent = self.stream(range(6, 30))
        with self.lock:
            last = self.received.get(sent[-1][1].to_nsec())
        self.assertIsNotNone(last)
        self.assertTrue(last.valid)
        self.assertGreaterEqual(polygon_jaccard(np.array([[p.x, p.y] for p in last.polygon]),
                                                self.truth[29]), 0.85)
        # the surgeon's switch: the next frame is a re-initialization with no AC claimed
        force = rospy.ServiceProxy("/softtrack/force_reinit", Trigger)
        self.assertTrue(force().success)
        s = self.publish(self.frames[30])
        time.sleep(0.5)
        with self.lock:
            m = self.received.get(s.to_nsec())
        self.assertIsNotNone(m)
        self.assertEqual(m.phase, "reinit")
        self.assertFalse(m.valid)
        self.assertEqual(len(m.polygon), 0)
        self.stream(range(31, 45))  # the worker re-finds it

    def still_frames_valid(self, index, count):
        """Streams frame ``index`` ``count`` times (a still camera); the Jaccard indices of the
        answers with the true polygon (0 for an answer that is not valid), one per frame."""
        sent = self.stream([index] * count)
        with self.lock:
            got = [self.received.get(s.to_nsec()) for _, s in sent]
        return [polygon_jaccard(np.array([[p.x, p.y] for p in m.polygon]), self.truth[index])
                if m is not None and m.valid else 0.0 for m in got]

    def test_2b_a_definition_the_tracker_refuses_is_refused_and_the_ac_kept(self):
        """A 2 px^2 triangle passes the polygon checks but has no trackable points: the service
        must say so, and the AC defined before stays valid."""
        before = self.still_frames_valid(44, 5)
        self.assertGreaterEqual(before[-1], 0.85, f"no good AC before the test: {before}")
        setc = rospy.ServiceProxy("/softtrack/set_constraint", SetConstraint)
        answer = setc([Point32(300, 150, 0), Point32(302, 150, 0), Point32(300, 152, 0)], rospy.Time(0))
        self.assertFalse(answer.success, answer.message)
        self.assertIn("trackable points", answer.message)
        after = self.still_frames_valid(44, 8)
        self.assertGreaterEqual(min(after), 0.85, f"the AC defined before was not kept: Jaccard {after}")

    def test_2c_a_stamp_newer_than_the_newest_image_is_refused(self):
        stamp = self.publish(self.frames[44])
        time.sleep(0.5)
        setc = rospy.ServiceProxy("/softtrack/set_constraint", SetConstraint)
        answer = setc([Point32(x, y, 0) for x, y in self.truth[44]], stamp + rospy.Duration(0.5))
        self.assertFalse(answer.success, answer.message)
        self.assertIn("newer than the newest image", answer.message)
        after = self.still_frames_valid(44, 5)
        self.assertGreaterEqual(min(after), 0.85, f"the AC defined before was not kept: Jaccard {after}")

    def test_2d_a_million_vertices_are_refused_without_reading_them(self):
        """The node's request type reads the polygon's length before its vertices; a call with a
        million vertices is refused by that count (its time is printed, not asserted)."""
        import io

        from softtrack.ros.constraint_request import BoundedSetConstraintRequest

        big = [Point32(float(i % 600), float(i % 300), 0.0) for i in range(1_000_000)]
        wire = io.BytesIO()
        SetConstraintRequest(big, rospy.Time(12, 34)).serialize(wire)
        req = BoundedSetConstraintRequest().deserialize(wire.getvalue())
        self.assertEqual((req.vertices_given, len(req.polygon), req.stamp), (1_000_000, 0, rospy.Time(12, 34)))
        small = io.BytesIO()
        SetConstraintRequest(big[:5], rospy.Time(5, 6)).serialize(small)
        req = BoundedSetConstraintRequest().deserialize(small.getvalue())
        self.assertEqual((req.vertices_given, len(req.polygon), req.polygon[3].x), (5, 5, 3.0))

        setc = rospy.ServiceProxy("/softtrack/set_constraint", SetConstraint)
        t0 = time.monotonic()
        answer = setc(big, rospy.Time(0))
        rospy.loginfo("tracker_node_test: 1,000,000 vertices refused in %.2f s (call and transfer "
                      "included)", time.monotonic() - t0)
        self.assertFalse(answer.success)
        self.assertIn("1000000 vertices", answer.message)
        after = self.still_frames_valid(44, 3)
        self.assertGreaterEqual(min(after), 0.85, f"the AC defined before was not kept: Jaccard {after}")

    def test_3_survives_malformed_images(self):
        before = self.node_stats()
        bad = []
        # wrong encodings
        bad.append(self.bridge.cv2_to_imgmsg(np.zeros((360, 640), np.uint16), encoding="mono16"))
        bad.append(self.bridge.cv2_to_imgmsg(np.zeros((360, 640), np.float32), encoding="32FC1"))
        bad.append(self.bridge.cv2_to_imgmsg(np.zeros((360, 640), np.uint8), encoding="mono8"))
        # zero size
        z = Image(height=0, width=0, encoding="bgr8", step=0, data=b"")
        bad.append(z)
        # a step / data length that does not match
        short = self.bridge.cv2_to_imgmsg(self.frames[0], encoding="bgr8")
        short.data = short.data[: len(short.data) // 2]
        bad.append(short)
        # a size change (a few frames: not yet a new camera mode)
        bad.append(self.bridge.cv2_to_imgmsg(cv2.resize(self.frames[0], (320, 180)), encoding="bgr8"))
        for msg in bad:
            msg.header.stamp = rospy.Time.now()
            msg.header.frame_id = FRAME_ID
            self.pub.publish(msg)
            time.sleep(0.15)
        sent = self.stream(range(45, 75))
        with self.lock:
            got = [self.received.get(s.to_nsec()) for _, s in sent]
        self.assertGreaterEqual(sum(1 for m in got if m is not None and m.valid), 0.8 * len(sent),
                                "valid output did not resume after malformed images")
        time.sleep(1.5)  # one diagnostics period
        after = self.node_stats()
        bad_count = int(after.get("bad_image", 0)) - int(before.get("bad_image", 0))
        size_count = int(after.get("size_change", 0)) - int(before.get("size_change", 0))
        self.assertEqual(bad_count, 5, after)
        self.assertEqual(size_count, 1, after)

    def test_4_watchdog_marks_the_constraint_lost_when_input_stops(self):
        sent = self.stream(range(40, 50))  # stream() waits 1 s after the last frame
        last = sent[-1][1].to_nsec()
        with self.lock:
            later = [m for s, m in self.received.items() if s > last]
        self.assertTrue(later, "no ActiveConstraint after the input stopped")
        self.assertTrue(all(not m.valid for m in later))
        self.assertTrue(all(np.isnan(m.occluded_fraction) for m in later))
        self.assertIn("lost", [m.phase for m in later])

    def test_5_a_bad_parameter_is_one_fatal_line_and_exit_code_2(self):
        """A second tracker node on this master, started as a user would with a bad parameter; and
        the tool distance node, which reads ~heap_trim_period with the same check."""
        for node, param, value in (("tracker_node", "opencv_threads", "many"),
                                   ("tracker_node", "gil_switch_interval", "0"),
                                   ("tracker_node", "heap_trim_period", "soon"),
                                   ("tracker_node", "warm_up_size", "[0, 1]"),
                                   ("tracker_node", "yield_to_reinit", "-1"),
                                   ("tool_distance_node", "heap_trim_period", "soon")):
            self.assert_one_line_exit(["rosrun", "softtrack", node, "__name:=softtrack_bad_param",
                                       f"_{param}:={value}"], 2, "FATAL", "bad parameter")

    def assert_one_line_exit(self, command, status, level, words):
        """``command`` exits with ``status`` and says ``words`` in exactly one line of ``level``
        (FATAL, ERROR), without a traceback; returns that line."""
        out = subprocess.run(command, capture_output=True, text=True, timeout=60)
        text = out.stdout + out.stderr
        self.assertEqual(out.returncode, status, text)
        self.assertNotIn("Traceback", text)
        lines = [line for line in text.splitlines() if level in line]
        self.assertEqual(len(lines), 1, text)
        self.assertIn(words, lines[0])
        return lines[0]

    def test_5b_bag_gate_bad_parameters_and_timeout_are_one_line_each(self):
        """The bag gate as a user would start it by hand: a bad parameter is one fatal line and exit
        status 2; what it waits for never connecting is one error line after ~timeout and exit
        status 1, the bag left paused (here: no bag at all)."""
        base = ["rosrun", "softtrack", "bag_gate", "__name:=softtrack_bag_gate_check"]
        for args, words in ((["_timeout:=soon", "_player:=/bag_player"], "bad parameter"),
                            (["_wait_for:=nonsense", "_player:=/bag_player"], "bad parameter"),
                            (["_timeout:=1"], "bad parameter")):  # no ~player
            self.assert_one_line_exit(base + args, 2, "FATAL", words)
        t0 = time.time()
        error = self.assert_one_line_exit(base + ["_player:=/no_such_player", "_timeout:=1.0",
                                                  "_wait_for:=['/no_such_topic /no_such_node']"],
                                          1, "ERROR", "gave up after 1 s")
        self.assertIn("/no_such_topic", error)
        self.assertLess(time.time() - t0, 30.0)

    def test_6_a_new_camera_size_refinds_the_drawn_ac_not_the_last_place(self):
        """The camera comes back at another size (960x540 for 25+ frames: a new camera mode) with
        the view moved (the clip from its start: the last AC's place is frame 74's). The skipped
        frames are answered, none valid; then the AC defined by set_constraint (test_2, persisted)
        is rescaled and re-found: every valid AC is where the tissue is, never the last polygon
        rescaled onto a frame whose tissue has moved."""
        self.stream(range(50, 75))  # the AC tracked to the clip's end (test_4 left it at frame 49)
        full = make_sequence(75, Motion(pan=(2.0, 1.0)))
        big = [cv2.resize(f, (960, 540), interpolation=cv2.INTER_AREA) for f in full.frames]
        truth = [t * 0.75 for t in full.truth]
        rate = rospy.Rate(RATE)
        sent = []
        for i in range(len(big)):
            sent.append((i, self.publish(big[i])))
            rate.sleep()
        # re-finding races the frames on a loaded machine (CI once saw none within the clip's 50
        # frames): the camera then holds still on the clip's last frame for up to 30 s
        last = len(big) - 1
        deadline = time.time() + 30.0
        while time.time() < deadline:
            with self.lock:
                if any(m.valid for m in self.received.values() if m.image_width == 960):
                    break
            sent.append((last, self.publish(big[last])))
            rate.sleep()
        time.sleep(1.0)
        with self.lock:
            got = [(i, self.received.get(s.to_nsec())) for i, s in sent]
        answered = [(i, m) for i, m in got if m is not None]
        self.assertGreaterEqual(len(answered), 0.9 * len(sent), "frames of the new size not answered")
        valid = [(i, m) for i, m in answered if m.valid]
        self.assertTrue(valid, "the AC was never re-found at the new size; phases: "
                        + ", ".join(sorted({m.phase for _, m in answered})))
        self.assertGreaterEqual(valid[0][0], 24, "a valid AC among the skipped frames")
        jac = [polygon_jaccard(np.array([[p.x, p.y] for p in m.polygon]), truth[i]) for i, m in valid]
        rospy.loginfo("size change: first valid AC at frame %d of the new size, Jaccard min %.3f mean %.3f",
                      valid[0][0], min(jac), float(np.mean(jac)))
        self.assertGreaterEqual(min(jac), 0.8, f"a valid AC off the tissue at the new size: {jac[:5]}")
        self.assertEqual((valid[-1][1].image_width, valid[-1][1].image_height), (960, 540))


if __name__ == "__main__":
    rostest.rosrun("softtrack", "tracker_node", TrackerNodeTest)
