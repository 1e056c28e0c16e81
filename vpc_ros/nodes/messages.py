"""Conversions between vpc_ros values and the standard ROS messages of the interface.

Mappings are those of the README, "ROS 2 interface".  Times are simulated
seconds as builtin_interfaces/Time.
"""

import math

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose, PoseArray, PoseStamped
from nav_msgs.msg import Path

CAMERA_FRAME = 'camera_optical_frame'
BASE_FRAME = 'base_link'
ODOM_FRAME = 'odom'
PAN_JOINT = 'pan_joint'
TILT_JOINT = 'tilt_joint'
SCAN_FRAME = 'base_scan'
# base_scan in base_link: [x, y, yaw] (m, m, rad), 0.2 m above the ground; at O_r, so the scan's
# range_max = obstacles.sensor_range is the range measured from O_r of the ground-truth sensor
SCAN_POSE = (0.0, 0.0, 0.0)
SCAN_HEIGHT = 0.2


def to_time(seconds):
    """Seconds (float) to builtin_interfaces/Time, rounded to the nanosecond."""
    ns = int(round(seconds * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def to_seconds(stamp):
    """builtin_interfaces/Time to seconds (float)."""
    return stamp.sec + stamp.nanosec * 1e-9


def stamp_key(stamp):
    """An exact, hashable key for a stamp (ns)."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def yaw_quaternion(yaw):
    """(x, y, z, w) of a rotation by yaw (rad) about z."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def quaternion_yaw(q):
    """Yaw (rad) of a geometry_msgs/Quaternion (rotation about z assumed)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def features_message(features, depth, stamp, frame=CAMERA_FRAME):
    """PoseArray: poses[j].position = (X_j px, Y_j px, z_j m), the order of landmark.points."""
    msg = PoseArray()
    msg.header.stamp = stamp
    msg.header.frame_id = frame
    for (big_x, big_y), z in zip(np.asarray(features, float), np.asarray(depth, float)):
        pose = Pose()
        pose.position.x, pose.position.y, pose.position.z = float(big_x), float(big_y), float(z)
        pose.orientation.w = 1.0
        msg.poses.append(pose)
    return msg


def features_from_message(msg):
    """(features (Nv, 2) px, depths (Nv,) m) of a feature PoseArray."""
    values = np.array([[p.position.x, p.position.y, p.position.z] for p in msg.poses], dtype=float)
    values = values.reshape(-1, 3)
    return values[:, :2], values[:, 2]


def joint_state_fields(msg):
    """(stamp ns, names, positions, velocities, efforts) of a sensor_msgs/JointState, as lists.

    Plain values for vpc_ros.core.input_sync.JointHistory, which validates them.
    """
    return (stamp_key(msg.header.stamp), list(msg.name), list(msg.position), list(msg.velocity),
            list(msg.effort))


def path_message(camera_pose, stamp, frame=BASE_FRAME):
    """nav_msgs/Path of predicted camera poses (Np, 3) [x_c, y_c, theta_c] in ``frame``."""
    msg = Path()
    msg.header.stamp = stamp
    msg.header.frame_id = frame
    for x, y, theta in np.asarray(camera_pose, dtype=float):
        pose = PoseStamped()
        pose.header = msg.header
        pose.pose.position.x, pose.pose.position.y = float(x), float(y)
        (pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z,
         pose.pose.orientation.w) = yaw_quaternion(float(theta))
        msg.poses.append(pose)
    return msg


def status_message(name, level, message, stamp, values, hardware_id='vpc_ros'):
    """DiagnosticArray with one DiagnosticStatus; ``values`` {key: value}, None as ''."""
    status = DiagnosticStatus(level=level, name=name, message=message, hardware_id=hardware_id)
    status.values = [KeyValue(key=k, value='' if v is None else str(v)) for k, v in values.items()]
    msg = DiagnosticArray(status=[status])
    msg.header.stamp = stamp
    return msg
