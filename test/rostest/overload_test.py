#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: the whole pipeline (dvrk.launch, included by overload.test and soak_short.test) under input
at more than twice the rate it answers at, driven by softtrack.drivers.soak: a simulator scene's stereo
frames published ping-pong at the test's rate (125 Hz in overload.test, 50 Hz in soak_short.test;
1280x720) with fresh stamps, camera_infos and the tool tip's tf.

Asserts the soak's criteria (softtrack.drivers.soak.judge) with the bounds given as the test's private
parameters, and that the overload was real and handled: fewer constraints than inputs, the frames
not processed counted as dropped by the tracker node (newest wins) and the dense cloud ("busy"),
every constraint for a newer frame than the previous one, and the last frame answered."""
import unittest

import rospy
import rostest

from softtrack.drivers import soak

#: test parameter -> soak option; their values are in the .test files, with the reasons
OPTIONS = ("rate", "right_offset_ms", "video_minutes", "warmup_minutes", "fault_every", "memory_window_s", "max_memory_growth",
           "memory_floor_mb", "max_p99_ms", "latency_ratio", "latency_slack_ms", "min_valid_ratio",
           "min_jaccard", "max_unaccounted", "max_unaccounted_pct")


class OverloadTest(unittest.TestCase):
    def test_overload(self):
        rospy.init_node("softtrack_soak")
        argv = ["--scene", rospy.get_param("~scene"), "--use-running-graph"]
        for name in OPTIONS:
            if rospy.has_param("~" + name):
                argv += ["--" + name.replace("_", "-"), str(rospy.get_param("~" + name))]
        if rospy.get_param("~faults", False):
            argv.append("--faults")
        args = soak.parser().parse_args(argv)
        summary, fails = soak.soak(args)
        soak.print_summary(summary, fails)
        self.assertEqual(fails, [], "\n".join(fails))

        acc = summary["accounting"]
        # the input really was more than the pipeline processes, and what it skipped was counted.
        # The driver shares the two cores with the pipeline it overloads: it published 93-99 Hz of
        # the 125 asked in two runs (CI and here, 17 Dec 2026). What the test is about is the ratio
        # of input to answers (min_overload, below); this only says the driver ran at all.
        self.assertGreater(summary["input_hz"], 0.5 * args.rate, "the driver did not reach half its rate")
        # (on CI's two cores the stereo matcher alone cannot keep up with 50 Hz; a machine that
        # answers every frame needs a higher rate for this test to mean anything)
        self.assertLess(acc["answered"], acc["published"], "no overload: every frame was answered")
        # overload.test asks for input at twice the rate the pipeline answers at (~min_overload)
        overload = float(rospy.get_param("~min_overload", 0.0))
        self.assertGreaterEqual(summary["input_hz"], overload * summary["answered_hz"],
                                f"input not {overload}x the rate the pipeline answers at")
        self.assertGreater(acc["tracker_dropped"], 0)
        self.assertGreater(acc["dense_dropped_by_reason"].get("busy", 0), 0)
        # the tracker's own books: what reached its mailbox was processed or dropped, and what it
        # processed was answered, counted as a bad image, or lost on its way to this busy driver
        # (a gap in the constraints' header.seq, see soak.judge)
        self.assertLessEqual(abs(soak.tracker_books_difference(acc)), 2)
        if args.faults:
            self.assertGreater(sum(summary["faults"].values()), 0)
            self.assertEqual(summary["watchdog_lost_in_pauses"], summary["faults"]["pause"])
            # a malformed pair may be replaced ("busy") before it is checked: at least one is refused
            # for what it is, and none reaches the tracker (it would count a bad image)
            self.assertGreater(acc["dense_dropped_by_reason"].get("image size mismatch", 0), 0)
            self.assertLessEqual(acc["dense_dropped_by_reason"].get("image size mismatch", 0),
                                 summary["faults"]["bad_pair"])
            self.assertEqual(acc["tracker_bad"], 0)


if __name__ == "__main__":
    rostest.rosrun("softtrack", "overload", OverloadTest)
