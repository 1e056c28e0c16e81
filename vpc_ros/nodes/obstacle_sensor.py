"""obstacle_sensor: the world circles within sensor range, in the robot frame.

Knows `obstacles.circles` (world) and reads the robot pose from odom; for each
odometry message publishes the circles within `obstacles.sensor_range` of O_r
(distance to the circle's edge; <= 0: all) as CYLINDER markers in base_link,
stamped with the odometry stamp, so an obstacle entering the range appears at once.
An odometry message it cannot use (non-finite position, a quaternion that is
not finite or of norm 0, a negative stamp) is refused: nothing is published for
it (no empty set that would say "no obstacles"), the log says why (throttled)
and ``refused`` counts it.
"""

import sys

import numpy as np
from nav_msgs.msg import Odometry
from visualization_msgs.msg import Marker, MarkerArray

from vpc_ros.core.closed_loop import sense_obstacles
from vpc_ros.nodes.lean_node import LeanNode
from vpc_ros.nodes.messages import BASE_FRAME, quaternion_yaw, stamp_key
from vpc_ros.nodes.node_main import run_node
from vpc_ros.nodes.parameters import declare_scenario

HEIGHT = 0.5  # m, drawn height of the cylinders (visual only)


def obstacles_message(circles, ids, stamp, frame=BASE_FRAME):
    """MarkerArray: DELETEALL then one CYLINDER per circle [x, y, r] (m) in ``frame``."""
    msg = MarkerArray()
    clear = Marker(action=Marker.DELETEALL)
    clear.header.stamp, clear.header.frame_id = stamp, frame
    msg.markers.append(clear)
    for (x, y, r), ident in zip(np.asarray(circles, dtype=float).reshape(-1, 3), ids):
        m = Marker(type=Marker.CYLINDER, action=Marker.ADD, id=int(ident), ns='obstacles')
        m.header.stamp, m.header.frame_id = stamp, frame
        m.pose.position.x, m.pose.position.y, m.pose.position.z = float(x), float(y), HEIGHT / 2.0
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = 2.0 * float(r)
        m.scale.z = HEIGHT
        m.color.g, m.color.a = 0.6, 0.8
        msg.markers.append(m)
    return msg


def circles_from_message(msg):
    """Circles (No, 3) [x, y, r] (m) of an obstacles MarkerArray."""
    rows = [[m.pose.position.x, m.pose.position.y, m.scale.x / 2.0]
            for m in msg.markers if m.action == Marker.ADD]
    return np.array(rows, dtype=float).reshape(-1, 3)


def obstacles_from_message(msg):
    """(stamp ns, circles (No, 3) [x, y, r] m in base_link) of an obstacles MarkerArray.

    ValueError (one line) unless the message is as obstacles_message writes it: at least one
    marker, every marker stamped alike in ``base_link``, ADD markers CYLINDERs with
    scale.x == scale.y (the diameter).  Values are checked by input_sync (finite, r > 0).
    """
    if not msg.markers:
        raise ValueError('no markers (an empty set is a lone DELETEALL marker)')
    first = msg.markers[0].header
    for m in msg.markers:
        if stamp_key(m.header.stamp) != stamp_key(first.stamp):
            raise ValueError('markers with different stamps')
        if m.header.frame_id != BASE_FRAME:
            raise ValueError(f"marker in frame {m.header.frame_id!r}, expected '{BASE_FRAME}'")
        if m.action == Marker.ADD and m.type != Marker.CYLINDER:
            raise ValueError(f'marker type {m.type}, expected CYLINDER ({Marker.CYLINDER})')
        if m.action == Marker.ADD and np.isfinite(m.scale.x) and m.scale.x != m.scale.y:
            raise ValueError(f'cylinder scale.x {m.scale.x} != scale.y {m.scale.y} (not a circle)')
    return stamp_key(first.stamp), circles_from_message(msg)


def odom_problem(msg):
    """Why an Odometry message cannot give the robot pose (one line), or None."""
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    if stamp_key(msg.header.stamp) < 0:
        return 'negative stamp'
    if not np.all(np.isfinite([p.x, p.y])):
        return f'non-finite position ({p.x}, {p.y})'
    quat = np.array([q.x, q.y, q.z, q.w])
    if not np.all(np.isfinite(quat)) or np.linalg.norm(quat) < 1e-6:
        return f'orientation {quat.tolist()} is not a rotation (non-finite or zero quaternion)'
    return None


class ObstacleSensorNode(LeanNode):
    """Range-limited obstacle sensor; see the module docstring."""

    NAME = 'obstacle_sensor'

    def __init__(self):
        super().__init__('obstacle_sensor')
        self.scenario = declare_scenario(self)
        # subscriptions before publishers: a publisher in the graph means this node listens
        self.create_subscription(Odometry, 'odom', self.on_odom, 10)
        self.pub = self.create_publisher(MarkerArray, 'obstacles', 10)
        self.seen = set()
        self.refused = 0

    def on_odom(self, msg):
        why = odom_problem(msg)
        if why:
            self.refused += 1
            self.get_logger().warning(f'odom refused ({self.refused} so far): {why}',
                                      throttle_duration_sec=2.0)
            return
        p = msg.pose.pose
        state = np.array([p.position.x, p.position.y, quaternion_yaw(p.orientation), 0.0])
        circles, ids = sense_obstacles(self.scenario.obstacles, self.scenario.sensor_range, state,
                                       with_indices=True)
        new = set(int(i) for i in ids) - self.seen
        if new:
            self.get_logger().info(f'obstacle(s) {sorted(new)} in range')
            self.seen |= new
        self.pub.publish(obstacles_message(circles, ids, msg.header.stamp))


def main(args=None):
    """Entry point of the obstacle_sensor executable."""
    return run_node(ObstacleSensorNode, args)


if __name__ == '__main__':
    sys.exit(main())
