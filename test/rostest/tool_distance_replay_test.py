#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: tool distance on a bag replay against the simulator's ground truth (tool_distance_replay.test).

The ground-truth distance of a message is that of the frame of its tip pose (the newest frame at or
before its stamp): the tip's (frames.jsonl) to the AC's true 3D surface points (ac_points.jsonl);
its level comes from the same thresholds as the node's.
- Conservative: no message more than JUDGE_MARGIN from a threshold says a level less severe than
  the truth's (a false-safe level), every message judged, not one per stamp.
- Useful: OK while the tip is far, STOP while it touches, most levels equal to the truth's
  (frames within AGREE_MARGIN of a threshold, where a conservative level may be one step more
  severe, left out).
The measured distance's error against the truth is printed (median/p99/max of measured - true):
the figures ~distance_error (softtrack.tool_distance.DISTANCE_ERROR) is chosen from. With
~dump, each judged message is also written there as a JSON line.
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

JUDGE_MARGIN = 0.001  # as the issue judged it: depth and the AC's sampled surface are good to ~1 mm
AGREE_MARGIN = 0.004  # a conservative level is one step more severe up to ~distance_error beyond a threshold


class ToolDistanceReplayTest(unittest.TestCase):
    def test_levels_follow_the_ground_truth(self):
        rospy.init_node("tool_distance_replay_test")
        scene = Path(rospy.get_param("~scene"))
        dump = rospy.get_param("~dump", "")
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
                truth[s] = (i, float(np.min(np.linalg.norm(pts - np.array(tip), axis=1))))
        lock = threading.Lock()
        got = collections.defaultdict(list)

        def on_distance(m):
            with lock:
                got[m.tool_frame].append(m)

        rospy.Subscriber("/softtrack/tool_distance", ToolDistance, on_distance, queue_size=500)
        last, still = -1, 0
        deadline = time.monotonic() + 200.0  # the 400-frame scene at 0.3x takes ~55 s, plus start-up
        while still < 8 and time.monotonic() < deadline and not rospy.is_shutdown():
            time.sleep(1.0)
            with lock:
                n = len([m for m in got["psm1_tool_tip"] if m.level != UNKNOWN])
            still = still + 1 if n == last and n > 0 else 0
            last = n
        with lock:
            tip1, tip2 = list(got["psm1_tool_tip"]), list(got["psm2_tool_tip"])

        frame_stamps = sorted(stamps)
        judged, agree, compared, seen, errors, false_safe, rows = 0, 0, 0, [], [], [], []
        stop_frames = {s for s, (_, d) in truth.items() if d <= stop - AGREE_MARGIN}
        stop_said = set()
        for m in tip1:
            if m.level == UNKNOWN:
                self.assertTrue(m.reason, "UNKNOWN without a reason")
                self.assertTrue(np.isnan(m.distance))
                continue
            self.assertFalse(np.isnan(m.distance))
            seen.append(m.level)
            # the tip's pose (tf) of the newest frame at or before the message: the truth of that frame
            i = bisect.bisect_right(frame_stamps, m.header.stamp.to_nsec()) - 1
            frame, d = truth.get(frame_stamps[i], (None, None)) if i >= 0 else (None, None)
            if d is None:
                continue
            errors.append(m.distance - d)
            near = min(abs(d - warn), abs(d - stop))
            true_level = level_for(d, warn, stop)
            rows.append({"frame": frame, "true": d, "measured": m.distance, "level": m.level,
                         "true_level": true_level, "points_stamp": m.constraint_stamp.to_sec()})
            if near >= JUDGE_MARGIN:
                judged += 1
                if m.level < true_level:  # OK < WARN < STOP
                    false_safe.append(f"frame {frame}: true {d * 1e3:.1f} mm ({LEVEL_NAMES[true_level]}), "
                                      f"said {m.level_name} at {m.distance * 1e3:.1f} mm")
            if near >= AGREE_MARGIN:
                compared += 1
                agree += m.level == true_level
            if m.level == STOP and frame_stamps[i] in stop_frames:
                stop_said.add(frame_stamps[i])
        if dump:
            with open(dump, "a") as f:
                for r in rows:
                    f.write(json.dumps(r) + "\n")
        firsts = [seen.index(l) if l in seen else None for l in (OK, WARN, STOP)]
        reasons = collections.Counter(m.reason.split(" (")[0][:50] for m in tip1 if m.level == UNKNOWN)
        e = np.array(errors) * 1e3 if errors else np.zeros(1)
        rospy.loginfo("tool distance replay: UNKNOWN reasons %s", dict(reasons))
        rospy.loginfo("tool distance replay: %d tip messages, %d judged (%d false-safe), %d of %d agree; first "
                      "OK/WARN/STOP at %s; STOP said on %d of %d true-STOP frames; measured - true: median "
                      "%.2f mm, p99 %.2f mm, max %.2f mm, min %.2f mm (%d messages)", len(tip1), judged,
                      len(false_safe), agree, compared, firsts, len(stop_said), len(stop_frames),
                      np.median(e), np.percentile(e, 99), e.max(), e.min(), len(errors))
        for line in false_safe:
            rospy.logerr("tool distance replay: false-safe: %s", line)
        # psm2 has no transform in this bag: UNKNOWN with the reason, never anything else
        self.assertTrue(tip2, "no message for psm2_tool_tip")
        self.assertTrue(all(m.level == UNKNOWN for m in tip2))
        self.assertTrue(any("no transform" in m.reason for m in tip2))
        self.assertTrue(all(f is not None for f in firsts), f"levels seen: {set(LEVEL_NAMES[l] for l in seen)}")
        # OK while the tip is far, before the first STOP; WARN may first be seen on the way out when
        # the approach's WARN frames were UNKNOWN (each level is checked against its frame above)
        self.assertLess(firsts[0], firsts[2])
        self.assertEqual(false_safe, [], f"{len(false_safe)} of {judged} judged levels less severe than the truth's")
        # the rest is UNKNOWN (the tracker may lose the AC under the instrument for a long time in
        # this 120-frame scene: a tracker matter, not this node's) or too close to a threshold to call
        self.assertGreaterEqual(compared, 10)
        self.assertGreaterEqual(agree / compared, 0.9, f"{agree} of {compared} levels agree with the truth")
        self.assertGreaterEqual(len(stop_said), 5, "STOP hardly ever said while the tip touches the AC")


if __name__ == "__main__":
    rostest.rosrun("softtrack", "tool_distance_replay", ToolDistanceReplayTest)
