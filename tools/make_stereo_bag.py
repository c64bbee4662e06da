#!/usr/bin/python3
# Run with the venv's python (make bench-cloud does): .venv/bin/python tools/make_stereo_bag.py
"""Make a 1280x720 stereo bag with the dVRK's topic names from the SurgT pairs (benchmark input).

The 10 rectified 1280x1024 SurgT pairs are centre-cropped to 1280x720 (the principal point moves with
the crop), played forwards and backwards so that consecutive frames stay similar, and written as
/jhu_daVinci/{left,right}/{image_raw,camera_info} (bgr8) at --rate Hz. The right camera is stamped
--right-delay-ms after the left one, as the dVRK stamps its two cameras separately. The pairs are
already rectified: camera_info has no distortion, R = I and K = P, so a raw-input pipeline rectifies
with identity maps and a rectified-input pipeline (stereo_image_proc) can use image_raw directly.

The footage stays outside the repository (softtrack.footage finds it: SOFTTRACK_DATA, ../shared/data
or the cache that `make setup` fills; docs/footage.md); the bag goes to build/ by default.
"""
import argparse
import os
import sys

import cv2
import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WIDTH, HEIGHT = 1280, 720


def load_rectification(path):
    """(focal px, cx, cy, baseline m) of the rectified SurgT rig from rectify.yaml."""
    import yaml

    with open(path) as f:
        rect = yaml.safe_load(f)
    p1, p2 = np.array(rect["P1"], float), np.array(rect["P2"], float)
    focal = p1[0, 0]
    baseline_m = -p2[0, 3] / p2[0, 0] / 1000.0  # P2[0][3] = -f B with B in mm
    return focal, p1[0, 2], p1[1, 2], baseline_m


def camera_info_msg(frame_id, focal, cx, cy, tx):
    """A rectified camera's CameraInfo (Tx = -f B for the right camera, 0 for the left)."""
    from sensor_msgs.msg import CameraInfo

    info = CameraInfo()
    info.header.frame_id = frame_id
    info.width, info.height = WIDTH, HEIGHT
    info.distortion_model = "plumb_bob"
    info.D = [0.0] * 5
    info.K = [focal, 0.0, cx, 0.0, focal, cy, 0.0, 0.0, 1.0]
    info.R = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    info.P = [focal, 0.0, cx, tx, 0.0, focal, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return info


def image_msg(bgr, frame_id):
    from sensor_msgs.msg import Image

    msg = Image()
    msg.header.frame_id = frame_id
    msg.height, msg.width = bgr.shape[:2]
    msg.encoding = "bgr8"
    msg.step = bgr.shape[1] * 3
    msg.data = np.ascontiguousarray(bgr).tobytes()
    return msg


def ping_pong(count, length):
    """Indices 0..length-1..1..0.. for `count` frames."""
    cycle = list(range(length)) + list(range(length - 2, 0, -1))
    return [cycle[i % len(cycle)] for i in range(count)]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(REPO, "build", "bench", "stereo_1280x720.bag"))
    parser.add_argument("--frames", type=int, default=250, help="stereo pairs (default 250 = 10 s)")
    parser.add_argument("--rate", type=float, default=25.0, help="frames per second")
    parser.add_argument("--right-delay-ms", type=float, default=3.0)
    parser.add_argument("--namespace", default="/jhu_daVinci")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.rate <= 0:
        print("make_stereo_bag: error: --frames and --rate must be positive", file=sys.stderr)
        return 2

    import rosbag
    import rospy

    from softtrack import footage

    try:
        surgt = os.path.join(footage.data_dir(), "surgt_stereo")
    except footage.FootageError as exc:
        print("make_stereo_bag: error: %s" % exc, file=sys.stderr)
        return 2
    names = sorted(os.listdir(os.path.join(surgt, "left")))
    focal, cx, cy, baseline_m = load_rectification(os.path.join(surgt, "rectify.yaml"))
    pairs = []
    for name in names:
        left = cv2.imread(os.path.join(surgt, "left", name), cv2.IMREAD_COLOR)
        right = cv2.imread(os.path.join(surgt, "right", name), cv2.IMREAD_COLOR)
        if left is None or right is None or left.shape != right.shape or left.shape[1] != WIDTH:
            print("make_stereo_bag: error: pair %s unreadable or not %d wide" % (name, WIDTH), file=sys.stderr)
            return 2
        top = (left.shape[0] - HEIGHT) // 2
        pairs.append((left[top:top + HEIGHT], right[top:top + HEIGHT]))
    cy_crop = cy - top  # every pair has the same size, so the same crop

    ns = args.namespace.rstrip("/")
    frames = {side: ns + "/" + side for side in ("left", "right")}  # dVRK style, leading '/'
    infos = {"left": camera_info_msg(frames["left"], focal, cx, cy_crop, 0.0),
             "right": camera_info_msg(frames["right"], focal, cx, cy_crop, -focal * baseline_m)}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    start = rospy.Time(1700000000)
    period = 1.0 / args.rate
    with rosbag.Bag(args.out, "w") as bag:
        for i, index in enumerate(ping_pong(args.frames, len(pairs))):
            stamps = {"left": start + rospy.Duration.from_sec(i * period),
                      "right": start + rospy.Duration.from_sec(i * period + args.right_delay_ms / 1000.0)}
            for side, bgr in zip(("left", "right"), pairs[index]):
                image = image_msg(bgr, frames[side])
                image.header.stamp = stamps[side]
                image.header.seq = i
                info = infos[side]
                info.header.stamp = stamps[side]
                info.header.seq = i
                bag.write(ns + "/%s/image_raw" % side, image, stamps[side])
                bag.write(ns + "/%s/camera_info" % side, info, stamps[side])
    print("wrote %s: %d pairs %dx%d at %g Hz, f %.1f px, baseline %.2f mm, right +%g ms"
          % (args.out, args.frames, WIDTH, HEIGHT, args.rate, focal, baseline_m * 1000, args.right_delay_ms))
    return 0


if __name__ == "__main__":
    sys.exit(main())
