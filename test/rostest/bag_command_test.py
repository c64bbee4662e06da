#!/usr/bin/python3
# (Run through the devel-space relay that catkin_install_python writes, i.e. with the venv's python.)
"""rostest: the README's bag command as typed (bag_command.test).

``roslaunch softtrack dvrk.launch bag:=B initial_polygon:=ac.json`` (with rectified:=true, as
simulator bags need) on a panning 1280x720 simulator bag played at 1x, with no --delay: the
polygon drawn on the bag's first image must be placed on that image (its ActiveConstraint valid,
Jaccard >= FIRST_FRAME_JACCARD against the truth), and every frame must be answered by an
ActiveConstraint stamped with it, valid or not (>= ANSWERED_SHARE of the frames). Without the
launch holding the bag until the pipeline is ready, the polygon went to whatever frame the tracker
got first (frame 36 or 45, valid and 61 px off) and 88-94 % of the frames were answered."""
import json
import os
import shutil
import threading
import time
import unittest

import numpy as np
import rosbag
import rospy
import rostest
from diagnostic_msgs.msg import DiagnosticArray

from softtrack.geometry import polygon_jaccard
from softtrack.msg import ActiveConstraint

FIRST_FRAME_JACCARD = 0.95
ANSWERED_SHARE = 0.99
#: the bag is over once no constraint came for this long (s, wall clock) after the first one
QUIET_S = 10.0


def is_watchdog(m) -> bool:
    """The tracker node's watchdog's "lost" (no image came): stamped with ROS time, which a paused
    bag holds at its first image's stamp, so it is told apart by what it is, not by its stamp."""
    return m.phase == "lost" and not m.valid and m.processing_ms == 0.0


def polygon_of(m, width):
    """An ActiveConstraint's polygon in the bag's full-resolution pixels."""
    return np.array([[p.x, p.y] for p in m.polygon]) * (width / float(m.image_width))


def read_truth(bag_path):
    """The bag's frames in order: [(stamp ns, true polygon or None)], and the left image count."""
    frames = []
    with rosbag.Bag(bag_path) as bag:
        images = bag.get_message_count("/jhu_daVinci/left/image_raw")
        for _, msg, _ in bag.read_messages(["/softtrack_gt/polygon"]):
            pts = np.array([[p.x, p.y] for p in msg.polygon.points], float)
            frames.append((msg.header.stamp.to_nsec(), pts if len(pts) >= 3 else None))
    return frames, images


class BagCommandTest(unittest.TestCase):
    def test_bag_command(self):
        rospy.init_node("bag_command_test")
        lock = threading.Lock()
        constraints, diagnostics = {}, {}

        def on_constraint(m):
            if not is_watchdog(m):
                with lock:
                    constraints.setdefault(m.header.stamp.to_nsec(), []).append(m)

        def on_diagnostics(m):
            with lock:
                for st in m.status:
                    diagnostics[st.name] = {kv.key: kv.value for kv in st.values}

        # subscribed first: this node starts with the launch, seconds before the tracker is warm
        rospy.Subscriber("/softtrack/constraint", ActiveConstraint, on_constraint, queue_size=500)
        rospy.Subscriber("/diagnostics", DiagnosticArray, on_diagnostics, queue_size=50)
        scene = rospy.get_param("~scene")
        self.addCleanup(shutil.rmtree, rospy.get_param("~state_dir"), True)
        width = json.load(open(os.path.join(scene, "scene.json")))["width"]
        frames, images = read_truth(os.path.join(scene, "scene.bag"))
        self.assertEqual(len(frames), images)
        stamps = [s for s, _ in frames]

        deadline = time.time() + 240.0
        last_n, last_change = 0, time.time()
        while time.time() < deadline and not rospy.is_shutdown():
            time.sleep(0.5)
            with lock:
                n = len(constraints)
                done = stamps[-1] in constraints
            if n != last_n:
                last_n, last_change = n, time.time()
            if done or (n > 0 and time.time() - last_change > QUIET_S):
                break
        time.sleep(1.0)  # the last frames' answers
        with lock:
            got = dict(constraints)
            diag = dict(diagnostics)
        answered = [i for i, s in enumerate(stamps) if s in got]
        missing = [i for i, s in enumerate(stamps) if s not in got]
        for name, values in sorted(diag.items()):
            rospy.loginfo("bag command: diagnostics %s: %s", name, values)
        rospy.loginfo("bag command: %d of %d frames answered; missing frames: %s", len(answered),
                      len(stamps), missing[:50])
        phases = {}
        for msgs in got.values():
            phases[msgs[0].phase] = phases.get(msgs[0].phase, 0) + 1
        scores = []  # reported: the issue saw 0.45-0.64 on such a bag, 0.87 for `softtrack track`
        for s, truth in frames:
            if s in got and got[s][0].valid and truth is not None:
                scores.append(polygon_jaccard(polygon_of(got[s][0], width), truth))
        rospy.loginfo("bag command: answers by phase %s; valid on %d frames, mean Jaccard %.3f", phases,
                      len(scores), float(np.mean(scores)) if scores else float("nan"))
        self.assertFalse([i for i, s in enumerate(stamps) if s in got and any(
            m.valid and m.phase == "dropped" for m in got[s])], "a dropped frame's answer is valid")

        self.assertTrue(stamps[0] in got, "no ActiveConstraint for the bag's first image "
                                          f"(first answered: frame {answered[0] if answered else None})")
        first = got[stamps[0]][0]
        self.assertTrue(first.valid, f"the first image's constraint is not valid (phase {first.phase})")
        jaccard = polygon_jaccard(polygon_of(first, width), frames[0][1])
        rospy.loginfo("bag command: frame 0 Jaccard %.3f", jaccard)
        self.assertGreaterEqual(jaccard, FIRST_FRAME_JACCARD)
        self.assertGreaterEqual(len(answered), ANSWERED_SHARE * len(stamps),
                                f"{len(answered)} of {len(stamps)} frames answered; missing: {missing[:50]}")


if __name__ == "__main__":
    rostest.rosrun("softtrack", "bag_command", BagCommandTest)
