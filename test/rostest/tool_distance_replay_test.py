#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: tool distance on a bag replay against the simulator's ground truth (tool_distance_replay.test).

The ground-truth distance of a frame is the tip's (frames.jsonl) to the AC's true 3D surface points
(ac_points.jsonl); its level comes from the same thresholds as the node's. Frames within 2 mm of a
threshold are not judged (stereo depth and the AC's sampled surface are good to about a millimetre).
"""
import bisect
import collections
import json
import threading
import time
import unittest
from pathlib import Path

import numpy as np
import rosbag
import rospy
import rostest

from softtrack.msg import ToolDistance
from softtrack.tool_distance import LEVEL_NAMES, OK, STOP, UNKNOWN, WARN, level_for

MARGIN = 0.002


class ToolDistanceReplayTest(unittest.TestCase):
    def test_levels_follow_the_ground_truth(self):
        rospy.init_node("tool_distance_replay_test")
        scene = Path(rospy.get_param("~scene"))
        warn = rospy.get_param("/softtrack_tool_distance/warn_distance")
        stop = rospy.get_param("/softtrack_tool_distance/stop_distance")
        frames = [json.loads(l) for l in (scene / "frames.jsonl").read_text().splitlines() if l.strip()]
        ac = [json.loads(l) for l in (scene / "ac_points.jsonl").read_text().splitlines() if l.strip()]
        with rosbag.Bag(str(scene / "scene.bag")) as bag:
            stamps = [m.header.stamp.to_nsec() for _, m, _ in bag.read_messages(["/softtrack_gt/polygon"])]
        truth = {}
        for i, s in enumerate(stamps):
            tip = frames[i]["tool_tip_left_m"]
            pts = np.array(ac[i]["boundary"] + ac[i]["interior"])
            if tip is not None and len(pts):
                truth[s] = float(np.min(np.linalg.norm(pts - np.array(tip), axis=1)))
        lock = threading.Lock()
        got = {}

        def on_distance(m):
            with lock:
                got.setdefault(m.tool_frame, {})[m.header.stamp.to_nsec()] = m

        rospy.Subscriber("/softtrack/tool_distance", ToolDistance, on_distance, queue_size=500)
        last, still = -1, 0
        while still < 8 and not rospy.is_shutdown():
            time.sleep(1.0)
            with lock:
                n = len(got.get("psm1_tool_tip", {}))
            still = still + 1 if n == last and n > 0 else 0
            last = n
        with lock:
            tip1 = dict(got.get("psm1_tool_tip", {}))
            tip2 = dict(got.get("psm2_tool_tip", {}))

        # psm2 has no transform in this bag: UNKNOWN with the reason, never anything else
        self.assertTrue(tip2, "no message for psm2_tool_tip")
        self.assertTrue(all(m.level == UNKNOWN for m in tip2.values()))
        self.assertTrue(any("no transform" in m.reason for m in tip2.values()))

        judged, agree, seen = 0, 0, []
        frame_stamps = sorted(stamps)
        stop_frames = [s for s, d in truth.items() if d <= stop - MARGIN]
        stop_said = 0
        for s in sorted(tip1):
            m = tip1[s]
            if m.level == UNKNOWN:
                self.assertTrue(m.reason, "UNKNOWN without a reason")
                self.assertTrue(np.isnan(m.distance))
                continue
            self.assertFalse(np.isnan(m.distance))
            seen.append(m.level)
            # the tip's pose (tf) of the newest frame at or before the message: the truth of that frame
            i = bisect.bisect_right(frame_stamps, s) - 1
            d = truth.get(frame_stamps[i]) if i >= 0 else None
            if d is None or min(abs(d - warn), abs(d - stop)) < MARGIN:
                continue
            judged += 1
            agree += m.level == level_for(d, warn, stop)
            stop_said += m.level == STOP and d <= stop - MARGIN
        firsts = [seen.index(l) if l in seen else None for l in (OK, WARN, STOP)]
        reasons = collections.Counter(m.reason.split(" (")[0][:50] for m in tip1.values() if m.level == UNKNOWN)
        rospy.loginfo("tool distance replay: UNKNOWN reasons %s", dict(reasons))
        rospy.loginfo("tool distance replay: %d tip messages, %d judged, %d agree; first OK/WARN/STOP at %s; "
                      "STOP said on %d of %d true-STOP frames", len(tip1), judged, agree, firsts, stop_said,
                      len(stop_frames))
        self.assertTrue(all(f is not None for f in firsts), f"levels seen: {set(LEVEL_NAMES[l] for l in seen)}")
        # OK while the tip is far, before the first STOP; WARN may first be seen on the way out when
        # the approach's WARN frames were UNKNOWN (each level is checked against its frame above)
        self.assertLess(firsts[0], firsts[2])
        # the rest is UNKNOWN (the tracker may lose the AC under the instrument for a long time in
        # this 120-frame scene: a tracker matter, not this node's) or too close to a threshold to call
        self.assertGreaterEqual(judged, 10)
        self.assertGreaterEqual(agree / judged, 0.9, f"{agree} of {judged} levels agree with the truth")
        self.assertGreaterEqual(stop_said, 5, "STOP hardly ever said while the tip touches the AC")


if __name__ == "__main__":
    rostest.rosrun("softtrack", "tool_distance_replay", ToolDistanceReplayTest)
