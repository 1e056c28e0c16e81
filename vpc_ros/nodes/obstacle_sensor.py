"""obstacle_sensor: the obstacle circles in the robot frame, from the world or from a laser scan.

`obstacle_sensor.source: ground_truth`: knows `obstacles.circles` (world) and reads the robot
pose from odom; for each odometry message publishes the circles within
`obstacles.sensor_range` of O_r (distance to the circle's edge; <= 0: all) as CYLINDER
markers in base_link, stamped with the odometry stamp, so an obstacle entering the range
appears at once; id = index in obstacles.circles.

`obstacle_sensor.source: scan`: for each ``scan`` (sensor_msgs/LaserScan, frame base_scan at
messages.SCAN_POSE on the base), fits circles to its readings (sensing.circle_fit.fit_scan,
told `obstacle_sensor.range_noise`, `obstacle_sensor.radius_prior` and its std), moves their centres
to the odom frame with the odometry at the scan's stamp (the two odom messages around it,
interpolated; a scan waits for them, the last UNPAIRED), gives each a stable id
(sensing.circle_tracker.CircleTracker, gate `obstacle_sensor.track_gate`) and publishes them in
base_link with the scan's stamp.  Every scan gets an ``obstacle_sensor/status``
(DiagnosticArray): OK with the circles' count, WARN when clusters were dropped (count and
first reason), or when a scan cannot be used (its geometry, no odometry near it); a scan
that cannot be used publishes nothing.

An odometry message it cannot use (non-finite position, a quaternion that is
not finite or of norm 0, a negative stamp) is refused: nothing is published for
it (no empty set that would say "no obstacles"), the log says why (throttled)
and ``refused`` counts it.
"""

import sys

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
from sensor_msgs.msg import LaserScan
from visualization_msgs.msg import Marker, MarkerArray

from vpc_ros.core.closed_loop import sense_obstacles
from vpc_ros.nodes.lean_node import LeanNode
from vpc_ros.nodes.messages import (BASE_FRAME, SCAN_FRAME, SCAN_POSE, quaternion_yaw, stamp_key,
                                    status_message)
from vpc_ros.nodes.node_main import run_node
from vpc_ros.nodes.parameters import declare_scenario
from vpc_ros.nodes.qos import named_qos
from vpc_ros.sensing.scan import ScanGeometry, compose

HEIGHT = 0.5  # m, drawn height of the cylinders (visual only)
UNPAIRED = 5  # scans kept waiting for the odometry at their stamp
ODOM_HISTORY = 50   # odometry messages kept to look up the pose at a scan's stamp
ODOM_GAP = 1.0      # s: two odometry messages further apart than this do not bracket a scan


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


def scan_geometry(msg):
    """ScanGeometry of a sensor_msgs/LaserScan; ValueError (one line) when its fields are unusable."""
    count = len(msg.ranges)
    if count == 0:
        raise ValueError('no ranges')
    if not (np.isfinite(msg.angle_min) and np.isfinite(msg.angle_increment) and msg.angle_increment > 0):
        raise ValueError(f'angle_min {msg.angle_min}, angle_increment {msg.angle_increment}: '
                         'expected finite values, increment > 0 (rad)')
    if not (np.isfinite(msg.range_min) and np.isfinite(msg.range_max) and 0 <= msg.range_min < msg.range_max):
        raise ValueError(f'range_min {msg.range_min}, range_max {msg.range_max}: expected '
                         '0 <= range_min < range_max (m)')
    return ScanGeometry(float(msg.angle_min), float(msg.angle_increment), count, float(msg.range_min),
                        float(msg.range_max))


def pose_at(history, key):
    """Odometry pose [x, y, yaw] at stamp ``key`` (ns) from ``history`` [(ns, pose)] (stamp order).

    Exact at a held stamp, linear between the two around it (yaw the short way) when at most
    ODOM_GAP apart; None when the newest is older than ``key`` (wait), 'gap' when it cannot be had.
    """
    if not history or history[-1][0] < key:
        return None
    for (k0, p0), (k1, p1) in zip(history, history[1:]):
        if k0 <= key <= k1:
            if key == k0 or key == k1:
                return p0 if key == k0 else p1
            if (k1 - k0) * 1e-9 > ODOM_GAP:
                return 'gap'
            a = (key - k0) / (k1 - k0)
            yaw = p0[2] + a * np.arctan2(np.sin(p1[2] - p0[2]), np.cos(p1[2] - p0[2]))
            return np.array([*(p0[:2] + a * (p1[:2] - p0[:2])), yaw])
    return history[-1][1] if history[-1][0] == key else 'gap'


class ObstacleSensorNode(LeanNode):
    """Range-limited obstacle sensor, from the world or a laser scan; see the module docstring."""

    NAME = 'obstacle_sensor'

    def __init__(self):
        super().__init__('obstacle_sensor')
        self.scenario = sc = declare_scenario(self)
        p = sc.params
        self.from_scan = p['obstacle_sensor.source'] == 'scan'
        self.seen = set()
        self.refused = 0
        self.odom = []                  # (stamp ns, [x, y, yaw]) of the recent odometry (scan source)
        self.scans = []                 # scans waiting for the odometry at their stamp
        # subscriptions before publishers: a publisher in the graph means this node listens
        self.create_subscription(Odometry, 'odom', self.on_odom, 10)
        if self.from_scan:
            # scipy.optimize only for this source (its import is a second of a node's start)
            from vpc_ros.sensing.circle_fit import FitParams, fit_scan
            from vpc_ros.sensing.circle_tracker import CircleTracker

            self.fit_scan = fit_scan
            noise = max(p['obstacle_sensor.range_noise'], 0.01)
            self.fit = FitParams(radius_prior=p['obstacle_sensor.radius_prior'],
                                 radius_prior_std=p['obstacle_sensor.radius_prior_std'], range_noise=noise,
                                 max_rms=3.0 * noise)
            self.tracker = CircleTracker(gate=p['obstacle_sensor.track_gate'])
            self.create_subscription(LaserScan, 'scan', self.on_scan,
                                     named_qos(p['obstacle_sensor.scan_qos']))
            self.pub_status = self.create_publisher(DiagnosticArray, 'obstacle_sensor/status', 10)
        self.pub = self.create_publisher(MarkerArray, 'obstacles', 10)

    def on_odom(self, msg):
        why = odom_problem(msg)
        if why:
            self.refused += 1
            self.get_logger().warning(f'odom refused ({self.refused} so far): {why}',
                                      throttle_duration_sec=2.0)
            return
        p = msg.pose.pose
        if self.from_scan:
            key = stamp_key(msg.header.stamp)
            if self.odom and key <= self.odom[-1][0]:
                return                                          # a step published again, or out of order
            self.odom.append((key, np.array([p.position.x, p.position.y, quaternion_yaw(p.orientation)])))
            del self.odom[:-ODOM_HISTORY]
            waiting, self.scans = self.scans, []
            for scan in waiting:
                self.on_scan(scan)
            return
        state = np.array([p.position.x, p.position.y, quaternion_yaw(p.orientation), 0.0])
        circles, ids = sense_obstacles(self.scenario.obstacles, self.scenario.sensor_range, state,
                                       with_indices=True)
        new = set(int(i) for i in ids) - self.seen
        if new:
            self.get_logger().info(f'obstacle(s) {sorted(new)} in range')
            self.seen |= new
        self.pub.publish(obstacles_message(circles, ids, msg.header.stamp))

    def on_scan(self, msg):
        """Fit, track and publish the posts of one scan (or keep it until its odometry has come)."""
        key = stamp_key(msg.header.stamp)
        try:
            if key < 0:
                raise ValueError('negative stamp')
            if msg.header.frame_id != SCAN_FRAME:
                raise ValueError(f"frame {msg.header.frame_id!r}, expected '{SCAN_FRAME}'")
            geometry = scan_geometry(msg)
        except ValueError as exc:
            self.refused += 1
            self.report(DiagnosticStatus.WARN, f'scan refused: {exc}', msg.header.stamp)
            return
        pose = pose_at(self.odom, key)
        if pose is None:
            self.scans.append(msg)
            if len(self.scans) > UNPAIRED:
                old = self.scans.pop(0)
                self.report(DiagnosticStatus.WARN, 'scan dropped: no odometry at or after its stamp',
                            old.header.stamp)
            return
        if isinstance(pose, str):
            self.report(DiagnosticStatus.WARN, 'scan dropped: no odometry around its stamp (within '
                        f'{ODOM_GAP:g} s)', msg.header.stamp)
            return
        circles, dropped = self.fit_scan(np.asarray(msg.ranges, dtype=float), geometry, self.fit)
        base = np.array([[*compose(SCAN_POSE, c.centre), c.radius] for c in circles]).reshape(-1, 3)
        ids = self.tracker.update(compose(pose, base[:, :2]))
        new = set(ids) - self.seen
        if new:
            self.get_logger().info(f'post(s) {sorted(new)} fitted in the scan')
            self.seen |= new
        self.pub.publish(obstacles_message(base, ids, msg.header.stamp))
        if dropped:
            message = (f'{len(circles)} circle(s); {len(dropped)} cluster(s) dropped: '
                       f'{dropped[0].reason}')
            self.get_logger().warning(message, throttle_duration_sec=2.0)
        else:
            message = f'{len(circles)} circle(s)'
        self.report(DiagnosticStatus.WARN if dropped else DiagnosticStatus.OK, message, msg.header.stamp,
                    circles=len(circles), dropped=len(dropped), ids=' '.join(map(str, ids)))

    def report(self, level, message, stamp, **values):
        """obstacle_sensor/status for one scan (a WARN is logged, throttled)."""
        if level != DiagnosticStatus.OK and 'dropped:' not in message:
            self.get_logger().warning(message, throttle_duration_sec=2.0)
        values = {'circles': 0, 'dropped': 0, 'ids': '', **values, 'refused': self.refused}
        self.pub_status.publish(status_message(self.NAME, level, message, stamp, values,
                                               hardware_id='scan'))


def main(args=None):
    """Entry point of the obstacle_sensor executable."""
    return run_node(ObstacleSensorNode, args)


if __name__ == '__main__':
    sys.exit(main())
