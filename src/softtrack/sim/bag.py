"""ROS 1 bag output with the dVRK's topic names (rosbag Python API, genpy message classes)."""

from __future__ import annotations

import numpy as np

from .camera import IMAGE_FRAME_IDS, RIGHT_STAMP_OFFSET_S, TF_CHILD, TF_PARENT, StereoRig

LEFT_IMAGE = "/jhu_daVinci/left/image_raw"
RIGHT_IMAGE = "/jhu_daVinci/right/image_raw"
LEFT_INFO = "/jhu_daVinci/left/camera_info"
RIGHT_INFO = "/jhu_daVinci/right/camera_info"
GT_POLYGON = "/softtrack_gt/polygon"
GT_VISIBILITY = "/softtrack_gt/visibility"
TF = "/tf"
# The bag's clock starts here, so that stamps look like wall-clock times of a recording.
START_S = 1_700_000_000.0


class BagWriter:
    """Writes one scene frame at a time to a ROS 1 bag."""

    def __init__(self, path: str, rig: StereoRig):
        import rosbag

        self.rig = rig
        self.bag = rosbag.Bag(path, "w")
        self.frame_ids = IMAGE_FRAME_IDS
        self.infos = [camera_info_msg(rig, right, IMAGE_FRAME_IDS[int(right)]) for right in (False, True)]

    def write(self, r) -> None:
        import rospy
        from geometry_msgs.msg import Point32, PolygonStamped, TransformStamped
        from sensor_msgs.msg import Image
        from std_msgs.msg import String
        from tf2_msgs.msg import TFMessage

        t_left = rospy.Time.from_sec(START_S + r.time_s)
        t_right = rospy.Time.from_sec(START_S + r.time_s + RIGHT_STAMP_OFFSET_S)
        for k, (img, stamp, topic, info_topic) in enumerate(
                ((r.left, t_left, LEFT_IMAGE, LEFT_INFO), (r.right, t_right, RIGHT_IMAGE, RIGHT_INFO))):
            msg = Image()
            msg.header.seq = r.index
            msg.header.stamp = stamp
            msg.header.frame_id = self.frame_ids[k]
            msg.height, msg.width = img.shape[:2]
            msg.encoding = "bgr8"
            msg.is_bigendian = 0
            msg.step = img.shape[1] * 3
            msg.data = np.ascontiguousarray(img).tobytes()
            info = self.infos[k]
            info.header.seq = r.index
            info.header.stamp = stamp
            self.bag.write(topic, msg, stamp)
            self.bag.write(info_topic, info, stamp)
        poly = PolygonStamped()
        poly.header.seq = r.index
        poly.header.stamp = t_left
        poly.header.frame_id = self.frame_ids[0]
        if r.polygon is not None:  # empty polygon = no AC (total occlusion or out of view)
            poly.polygon.points = [Point32(x=float(x), y=float(y), z=0.0) for x, y in r.polygon]
        self.bag.write(GT_POLYGON, poly, t_left)
        self.bag.write(GT_VISIBILITY, String(data=r.visibility), t_left)
        if r.tip_cam_mm is not None:
            tf = TransformStamped()
            tf.header.stamp = t_left
            tf.header.frame_id = TF_PARENT
            tf.child_frame_id = TF_CHILD
            x, y, z = (r.tip_cam_mm / 1000.0).tolist()
            tf.transform.translation.x, tf.transform.translation.y, tf.transform.translation.z = x, y, z
            q = quaternion_from_matrix(r.tip_rot_cam)
            (tf.transform.rotation.x, tf.transform.rotation.y, tf.transform.rotation.z,
             tf.transform.rotation.w) = q
            self.bag.write(TF, TFMessage(transforms=[tf]), t_left)

    def close(self) -> None:
        self.bag.close()


def quaternion_from_matrix(R: np.ndarray):
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    q = np.array(q)
    return tuple(float(v) for v in q / np.linalg.norm(q))


def camera_info_msg(rig, right: bool, frame_id: str, stamp=None):
    """sensor_msgs/CameraInfo of one rectified camera of ``rig`` (distortion-free, R = identity)."""
    from sensor_msgs.msg import CameraInfo

    info = CameraInfo()
    info.header.frame_id = frame_id
    if stamp is not None:
        info.header.stamp = stamp
    info.width, info.height = rig.width, rig.height
    info.distortion_model = "plumb_bob"
    info.D = [0.0] * 5
    info.K = [float(v) for v in rig.K.ravel()]
    info.R = [float(v) for v in np.eye(3).ravel()]
    info.P = [float(v) for v in rig.projection(right).ravel()]
    return info
