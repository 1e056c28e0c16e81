"""The marker and laser-scan front-ends in the nodes, over real DDS, against the exact geometry.

Simulator: the marker image (its corners found where the exact projection puts them, in
landmark order) and the scan (every return on a true circle, every miss clear of them).
Feature extractor: the aruco corners against the exact projection and the depths (depth image,
marker pose) against the exact z_c, within the bounds of docs/marker_accuracy.md.  Obstacle
sensor: the circles fitted to a scan against the true ones, within the bounds of
docs/scan_fit_accuracy.md, with stable ids.  Bad parameters: one line each.
"""

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CameraInfo, Image, LaserScan
from visualization_msgs.msg import MarkerArray

from ros_probe import CONFIG, Probe
from test_simulator_node import Controller
from vpc_ros.core.camera import project, world_to_camera
from vpc_ros.core.closed_loop import measure_features
from vpc_ros.core.kinematics import step
from vpc_ros.core.scenario import ConfigError, load_scenario
from vpc_ros.nodes.messages import features_from_message, stamp_key, to_time, yaw_quaternion
from vpc_ros.nodes.qos import RELIABLE
from vpc_ros.sensing.marker import MarkerGeometry, get_dictionary
from vpc_ros.sensing.marker_detect import MarkerDetector
from vpc_ros.sensing.marker_render import render_marker
from vpc_ros.sensing.scan import ScanGeometry, cast_scan

OMEGA07 = CONFIG / 'omega07.yaml'
MARKER = ['simulator.landmark_style:=marker']
# docs/marker_accuracy.md, clean, 4-6 m, 0-20 deg (omega07's start: 5.1 m, 17 deg): max errors
CORNER_PX = 0.219
DEPTH_FRACTION = 0.0155
# docs/scan_fit_accuracy.md, noise 0, 2-3 m (the posts of omega07 at the start: 1.8 and 2.5 m)
CENTRE_M = 0.9e-3
RADIUS_M = 0.7e-3


def args(*overrides):
    return ['--params-file', OMEGA07, *[a for o in overrides for a in ('-p', o)]]


def exact_pixels(scenario, state):
    """The landmark points' exact ROS pixels [u, v] (4, 2) and depths (4,) at ``state``."""
    features, depth = measure_features(scenario, state)
    return scenario.intrinsics.to_pixels(features), features, depth


# -- simulator ------------------------------------------------------------------------------

def test_simulator_marker_image_and_scan_are_the_exact_geometry(ros):
    overrides = [*MARKER, 'simulator.publish_depth:=false']
    ros(*args(*overrides))
    scenario = load_scenario(OMEGA07, overrides)
    from vpc_ros.nodes.simulator import SimulatorNode

    node = SimulatorNode()
    probe = sim_probe(node)
    probe.spin_until(lambda: probe.inbox['camera/image_raw'] and probe.inbox['scan']
                     and probe.inbox['camera/camera_info'])
    state0 = scenario.initial_state
    msg = probe.inbox['camera/image_raw'][0]
    image = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width)
    # the marker, id 0, is where the exact projection puts the landmark points, in their order
    detection = MarkerDetector('DICT_APRILTAG_36h11', 0, scenario.intrinsics).detect(image)
    assert detection.ok, detection.status
    _, features, _ = exact_pixels(scenario, state0)
    assert np.max(np.linalg.norm(detection.features - features, axis=1)) <= CORNER_PX
    # and it is the marker image the renderer draws for that camera (no noise configured)
    expected = render_marker(MarkerGeometry.from_points(scenario.landmark.ravel()),
                             get_dictionary('DICT_APRILTAG_36h11'), 0,
                             scenario.mounting.camera_matrix(state0), scenario.intrinsics)
    np.testing.assert_array_equal(image, expected)
    # the scan: REP-117 fields, every return on a true circle, every miss clear of all of them
    scan = probe.inbox['scan'][0]
    assert scan.header.frame_id == 'base_scan' and stamp_key(scan.header.stamp) == 0
    assert scan.range_max == pytest.approx(8.0) and scan.range_min == pytest.approx(0.05)
    ranges = np.asarray(scan.ranges, dtype=float)
    assert len(ranges) == 720 and scan.angle_increment == pytest.approx(np.pi / 360)
    assert_scan_exact(ranges, scan, state0, scenario.obstacles)
    # no depth image is published, and no one could subscribe to it
    probe.wait_heard()
    probe.send(0.2, 0.05, 0.02)
    probe.spin_until(lambda: len(probe.inbox['scan']) >= 2 and len(probe.inbox['camera/image_raw']) >= 2)
    assert not probe.inbox['camera/depth/image_raw']
    assert node.count_publishers('camera/depth/image_raw') == 0
    state1 = step(state0, [0.2, 0.05, 0.02], scenario.delta_t)
    assert_scan_exact(np.asarray(probe.inbox['scan'][1].ranges, dtype=float), probe.inbox['scan'][1],
                      state1, scenario.obstacles)
    node.destroy_node()


def sim_probe(node):
    """The controller probe, with an obstacles publisher (omega's obstacle constraint is on)."""
    probe = Controller(node)
    probe.listen(LaserScan, 'scan', RELIABLE)
    probe.obstacles = probe.node.create_publisher(MarkerArray, 'obstacles', 10)
    return probe


def assert_scan_exact(ranges, scan, state, circles):
    """Returns lie on a circle (to float32 rounding); rays without one miss every circle within range."""
    angles = state[2] + scan.angle_min + scan.angle_increment * np.arange(len(ranges))
    d = np.stack((np.cos(angles), np.sin(angles)), axis=-1)
    hit = np.isfinite(ranges)
    assert hit.any() and np.all(ranges[~hit] == np.inf)
    points = state[:2] + ranges[hit, None] * d[hit]
    gap = np.min(np.abs(np.linalg.norm(points[:, None, :] - circles[None, :, :2], axis=-1) - circles[:, 2]),
                 axis=1)
    assert np.max(gap) < 1e-5                                   # m (ranges are float32)
    # a ray that misses: each circle is off the ray (distance of its centre > r) or behind it
    rel = circles[None, :, :2] - state[:2]
    along = np.einsum('nk,nmk->nm', d[~hit], np.broadcast_to(rel, (int((~hit).sum()),) + rel.shape[1:]))
    off = np.abs(d[~hit, 0:1] * rel[..., 1] - d[~hit, 1:2] * rel[..., 0])
    assert np.all((off > circles[:, 2]) | (along < 0))


def test_simulator_scan_range_is_the_sensor_range(ros):
    ros('--params-file', CONFIG / 'omega09.yaml', '-p', 'simulator.scan.range_noise:=0.01')
    scenario = load_scenario(CONFIG / 'omega09.yaml')
    from vpc_ros.nodes.simulator import SimulatorNode

    node = SimulatorNode()
    probe = sim_probe(node)
    probe.spin_until(lambda: probe.inbox['scan'])
    scan = probe.inbox['scan'][0]
    assert scan.range_max == pytest.approx(scenario.sensor_range) == pytest.approx(1.0)
    ranges = np.asarray(scan.ranges, dtype=float)
    assert np.all(np.isinf(ranges) | (ranges <= scan.range_max))
    node.destroy_node()


# -- feature extractor ----------------------------------------------------------------------

class ExtractorProbe(Probe):
    """Publishes camera_info and images to a FeatureExtractorNode, listens to its outputs."""

    def __init__(self, node):
        super().__init__(node)
        self.listen(PoseArray, 'features', RELIABLE)
        self.listen(DiagnosticArray, 'feature_extractor/status', 10)
        self.pub_image = self.node.create_publisher(Image, 'camera/image_raw', RELIABLE)
        self.pub_depth = self.node.create_publisher(Image, 'camera/depth/image_raw', RELIABLE)
        self.pub_info = self.node.create_publisher(CameraInfo, 'camera/camera_info', RELIABLE)
        self.spin_until(lambda: self.pub_image.get_subscription_count()
                        and self.pub_info.get_subscription_count()
                        and node.pub_status.get_subscription_count()
                        and node.pub_features.get_subscription_count())

    def status_of(self, key):
        found = [s.status[0] for s in self.inbox['feature_extractor/status']
                 if stamp_key(s.header.stamp) == key]
        return found[-1] if found else None

    def features_of(self, key):
        return [f for f in self.inbox['features'] if stamp_key(f.header.stamp) == key]


def marker_pair(scenario, state, key, marker_id=0):
    """(mono8 marker Image, depth Image of the corners' discs) at ``state``, stamped ``key`` ns."""
    from vpc_ros.nodes.simulator import image_message
    from vpc_ros.vision.renderer import render

    mono = render_marker(MarkerGeometry.from_points(scenario.landmark.ravel()),
                         get_dictionary('DICT_APRILTAG_36h11'), marker_id,
                         scenario.mounting.camera_matrix(state), scenario.intrinsics)
    features, depth = measure_features(scenario, state)
    depth_image = render(features, depth, scenario.intrinsics, 4.0)[1]
    stamp = to_time(key * 1e-9)
    return image_message(mono, 'mono8', stamp), image_message(depth_image, '32FC1', stamp)


@pytest.mark.parametrize('depth_source', ('depth_image', 'marker_pose'))
def test_extractor_aruco_corners_and_depths_are_the_exact_projection(ros, depth_source):
    overrides = ['feature_extractor.detector:=aruco', f'feature_extractor.depth_source:={depth_source}',
                 'feature_extractor.image_qos:=reliable']
    ros(*args(*overrides))
    scenario = load_scenario(OMEGA07, overrides)
    from vpc_ros.nodes.feature_extractor import FeatureExtractorNode
    from vpc_ros.nodes.simulator import camera_info

    node = FeatureExtractorNode()
    probe = ExtractorProbe(node)
    # the node's own subscriptions (the graph may still list the previous case's node for a while)
    topics = {sub.topic_name for sub in node.subscriptions}
    assert ('/camera/depth/image_raw' in topics) == (depth_source == 'depth_image'), topics
    state = scenario.initial_state
    image, depth = marker_pair(scenario, state, 500_000_000)
    # before any camera_info: the image is held, the status says so
    probe.pub_image.publish(image)
    probe.pub_depth.publish(depth)
    probe.spin_until(lambda: probe.status_of(500_000_000) is not None)
    status = probe.status_of(500_000_000)
    assert status.level == DiagnosticStatus.WARN and 'waiting for camera_info' in status.message
    assert not probe.features_of(500_000_000)
    # an unusable camera_info is refused, and the next one is still read
    probe.pub_info.publish(CameraInfo(width=0, height=0))
    probe.spin_until(lambda: node.refused == 1)
    assert node.intrinsics is None and '/camera/camera_info' in {sub.topic_name for sub in node.subscriptions}
    # camera_info: the held image is processed with its intrinsics
    probe.pub_info.publish(camera_info(scenario.intrinsics, to_time(0.0)))
    probe.spin_until(lambda: probe.features_of(500_000_000)
                     and probe.status_of(500_000_000).level == DiagnosticStatus.OK)
    assert probe.status_of(500_000_000).message == 'ok'
    assert '/camera/camera_info' not in {sub.topic_name for sub in node.subscriptions}   # read once
    got, z = features_from_message(probe.features_of(500_000_000)[0])
    _, exact, exact_z = exact_pixels(scenario, state)
    assert np.max(np.linalg.norm(got - exact, axis=1)) <= CORNER_PX          # px, landmark order
    if depth_source == 'depth_image':
        np.testing.assert_allclose(z, exact_z, rtol=1e-6)                    # the depth image's values
    else:
        assert np.max(np.abs(z - exact_z) / exact_z) <= DEPTH_FRACTION
    # nearer (60 % of the way to the landmark), twice: the first image found by the full search (the
    # marker was too small to track), the second tracked from it (feature_extractor.marker_tracking)
    nearer = state.copy()
    nearer[:2] += 0.6 * (scenario.landmark.mean(axis=0)[:2] - state[:2])
    for key in (750_000_000, 800_000_000):
        image, depth = marker_pair(scenario, nearer, key)
        probe.pub_image.publish(image)
        probe.pub_depth.publish(depth)
        probe.spin_until(lambda: probe.features_of(key) and probe.status_of(key) is not None)
    passes = [{kv.key: kv.value for kv in probe.status_of(t).values}['marker_pass']
              for t in (750_000_000, 800_000_000)]
    assert passes == ['full', 'tracked']
    got, _ = features_from_message(probe.features_of(800_000_000)[0])
    assert np.max(np.linalg.norm(got - exact_pixels(scenario, nearer)[1], axis=1)) <= CORNER_PX
    # another marker (id 1) alone in view: a WARN status naming it, nothing published
    image, depth = marker_pair(scenario, state, 1_000_000_000, marker_id=1)
    probe.pub_image.publish(image)
    probe.pub_depth.publish(depth)
    probe.spin_until(lambda: probe.status_of(1_000_000_000) is not None)
    status = probe.status_of(1_000_000_000)
    assert status.level == DiagnosticStatus.WARN
    assert status.message == 'marker id 0 not found; other marker ids in view: [1]', status.message
    # ours beside another one (id 5, 0.7 m to its left): not published either
    from vpc_ros.nodes.simulator import image_message

    other = MarkerGeometry.from_points((scenario.landmark + [0.0, 0.7, 0.0]).ravel())
    beside = render_marker(other, get_dictionary('DICT_APRILTAG_36h11'), 5,
                           scenario.mounting.camera_matrix(state), scenario.intrinsics)
    ours = np.frombuffer(marker_pair(scenario, state, 0)[0].data, np.uint8).reshape(beside.shape)
    image = image_message(np.where(beside != 128, beside, ours).astype(np.uint8), 'mono8',
                          to_time(1.1))
    probe.pub_image.publish(image)
    probe.pub_depth.publish(marker_pair(scenario, state, 1_100_000_000)[1])
    probe.spin_until(lambda: probe.status_of(1_100_000_000) is not None)
    status = probe.status_of(1_100_000_000)
    assert status.level == DiagnosticStatus.WARN and status.message == 'other marker ids in view: [5]'
    # the marker leaving the image (camera turned away): near the border still seen, then cut by
    # it: reported, nothing published
    near = state + np.array([0.0, 0.0, 0.0, 0.60, 0.0])
    image, depth = marker_pair(scenario, near, 1_200_000_000)
    probe.pub_image.publish(image)
    probe.pub_depth.publish(depth)
    probe.spin_until(lambda: probe.features_of(1_200_000_000))
    turned = state + np.array([0.0, 0.0, 0.0, 0.65, 0.0])
    pixels, _, _ = exact_pixels(scenario, turned)
    assert pixels[:, 0].min() < 640 < pixels[:, 0].max()                # the image border cuts it
    image, depth = marker_pair(scenario, turned, 1_500_000_000)
    probe.pub_image.publish(image)
    probe.pub_depth.publish(depth)
    probe.spin_until(lambda: probe.status_of(1_500_000_000) is not None)
    status = probe.status_of(1_500_000_000)
    assert status.level == DiagnosticStatus.WARN
    assert 'partly out of the image' in status.message or 'touches the image border' in status.message
    probe.spin_for(0.3)
    assert not probe.features_of(1_000_000_000) and not probe.features_of(1_500_000_000)
    assert not probe.features_of(1_100_000_000)
    node.destroy_node()


# -- obstacle sensor ------------------------------------------------------------------------

class ScanProbe(Probe):
    """Publishes odom and scans to an ObstacleSensorNode (source scan), listens to its outputs."""

    def __init__(self, node):
        super().__init__(node)
        self.listen(MarkerArray, 'obstacles', 10)
        self.listen(DiagnosticArray, 'obstacle_sensor/status', 10)
        self.pub_odom = self.node.create_publisher(Odometry, 'odom', 10)
        self.pub_scan = self.node.create_publisher(LaserScan, 'scan', RELIABLE)
        self.spin_until(lambda: self.pub_odom.get_subscription_count()
                        and self.pub_scan.get_subscription_count()
                        and node.pub.get_subscription_count() and node.pub_status.get_subscription_count())

    def odom(self, state, key):
        msg = Odometry()
        msg.header.stamp = to_time(key * 1e-9)
        msg.header.frame_id, msg.child_frame_id = 'odom', 'base_link'
        msg.pose.pose.position.x, msg.pose.pose.position.y = float(state[0]), float(state[1])
        q = msg.pose.pose.orientation
        q.x, q.y, q.z, q.w = yaw_quaternion(float(state[2]))
        self.pub_odom.publish(msg)

    def scan(self, geometry, state, circles, key):
        from array import array

        ranges = cast_scan(geometry, [0.0, 0.0, 0.0], circles, robot_pose=state[:3])
        msg = LaserScan(angle_min=geometry.angle_min, angle_increment=geometry.angle_increment,
                        angle_max=geometry.angle_min + (geometry.count - 1) * geometry.angle_increment,
                        range_min=geometry.range_min, range_max=geometry.range_max)
        msg.header.stamp, msg.header.frame_id = to_time(key * 1e-9), 'base_scan'
        msg.ranges = array('f', ranges.astype(np.float32).tobytes())
        self.pub_scan.publish(msg)

    def obstacles_of(self, key):
        found = [m for m in self.inbox['obstacles'] if stamp_key(m.markers[0].header.stamp) == key]
        return found[-1] if found else None


def base_circles(circles, state):
    """World circles (K, 3) in the robot frame at ``state`` (exact)."""
    c, s = np.cos(state[2]), np.sin(state[2])
    d = circles[:, :2] - state[:2]
    return np.column_stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], circles[:, 2]))


def test_obstacle_sensor_fits_the_true_circles_from_a_scan(ros):
    ros(*args('obstacle_sensor.source:=scan', 'obstacle_sensor.scan_qos:=reliable'))
    scenario = load_scenario(OMEGA07)
    from vpc_ros.nodes.obstacle_sensor import ObstacleSensorNode

    node = ObstacleSensorNode()
    probe = ScanProbe(node)
    geometry = ScanGeometry(**scenario.scan_fields())
    # the two posts of omega07, and a thin rod the scan sees with too few readings to fit
    circles = np.vstack((scenario.obstacles, [[3.0, 0.5, 0.03]]))
    state = scenario.initial_state
    # the scan first: it waits for the odometry at its stamp
    probe.scan(geometry, state, circles, 0)
    probe.spin_for(0.3)
    assert probe.obstacles_of(0) is None
    probe.odom(state, 0)
    probe.spin_until(lambda: probe.obstacles_of(0) is not None)
    first = ids_and_circles(probe.obstacles_of(0))
    truth = base_circles(scenario.obstacles, state)
    assert_fits(first[1], truth)
    probe.spin_until(lambda: any(stamp_key(s.header.stamp) == 0
                                 for s in probe.inbox['obstacle_sensor/status']))
    status = [s.status[0] for s in probe.inbox['obstacle_sensor/status']
              if stamp_key(s.header.stamp) == 0][-1]
    assert status.level == DiagnosticStatus.WARN, status.message
    assert 'dropped: too few points' in status.message, status.message
    # the robot moved: the same posts keep their ids
    moved = step(state, [0.4, 0.1, 0.0], 1.0)
    probe.odom(moved, 1_000_000_000)
    probe.scan(geometry, moved, circles, 1_000_000_000)
    probe.spin_until(lambda: probe.obstacles_of(1_000_000_000) is not None)
    second = ids_and_circles(probe.obstacles_of(1_000_000_000))
    assert_fits(second[1], base_circles(scenario.obstacles, moved))
    order = [int(np.argmin(np.linalg.norm(truth[:, :2] - c[:2], axis=1))) for c in first[1]]
    again = [int(np.argmin(np.linalg.norm(base_circles(scenario.obstacles, moved)[:, :2] - c[:2], axis=1)))
             for c in second[1]]
    assert dict(zip(order, first[0])) == dict(zip(again, second[0]))
    node.destroy_node()


def ids_and_circles(msg):
    from vpc_ros.nodes.obstacle_sensor import obstacles_from_message

    stamp, circles = obstacles_from_message(msg)                 # the controller's checks
    ids = [m.id for m in msg.markers if m.action == m.ADD]
    assert len(set(ids)) == len(ids)
    return ids, circles


def assert_fits(circles, truth):
    assert len(circles) == len(truth)
    for c in circles:
        j = int(np.argmin(np.linalg.norm(truth[:, :2] - c[:2], axis=1)))
        assert np.linalg.norm(truth[j, :2] - c[:2]) <= CENTRE_M
        assert abs(truth[j, 2] - c[2]) <= RADIUS_M


# -- parameters -----------------------------------------------------------------------------

@pytest.mark.parametrize('override, start', [
    ('simulator.landmark_style:=stickers',
     'parameter simulator.landmark_style must be one of discs, marker'),
    ('feature_extractor.detector:=apriltag',
     'parameter feature_extractor.detector must be one of blobs, aruco'),
    ('feature_extractor.depth_source:=marker_pose', 'parameter feature_extractor.depth_source marker_pose '
                                                    'needs feature_extractor.detector aruco'),
    ('obstacle_sensor.source:=lidar', 'parameter obstacle_sensor.source must be one of ground_truth, scan'),
    ('obstacle_sensor.scan_qos:=best', 'parameter obstacle_sensor.scan_qos must be one of sensor, reliable'),
    ('simulator.scan.angle_increment:=0.0', 'parameter simulator.scan.angle_increment must be > 0'),
    ('simulator.scan.field_of_view:=7.0', 'parameter simulator.scan.field_of_view must be in (0, 2 pi]'),
    ('simulator.scan.range_noise:=-0.1', 'parameter simulator.scan.range_noise must be >= 0'),
    ('obstacle_sensor.radius_prior:=2.0', 'parameter obstacle_sensor.radius_prior must be in [0.05, 1.0]'),
    ('obstacle_sensor.radius_prior_std:=0.0', 'parameter obstacle_sensor.radius_prior_std must be > 0'),
    ('obstacle_sensor.range_noise:=0.0', 'parameter obstacle_sensor.range_noise must be > 0'),
    ('landmark.marker.size:=0.3', 'landmark.marker.size: 0.3 m disagrees with the landmark points'),
    ('landmark.marker.id:=587', 'landmark.marker.id: must be an integer in [0, 586]'),
    ('landmark.marker.dictionary:=DICT_NOPE',
     "landmark.marker.dictionary: unknown marker dictionary 'DICT_NOPE'"),
])
def test_bad_sensor_parameters_give_one_line(override, start):
    alone = ('feature_extractor.depth', 'simulator.landmark', 'feature_extractor.det')
    extra = [] if override.startswith(alone) else MARKER
    with pytest.raises(ConfigError) as info:
        load_scenario(OMEGA07, [*extra, override])
    assert str(info.value).startswith(start), str(info.value)
    assert '\n' not in str(info.value)


def test_a_marker_needs_four_points_of_a_square():
    with pytest.raises(ConfigError, match='^landmark.points: a marker needs exactly four'):
        load_scenario(OMEGA07, [*MARKER, 'landmark.points:=[5.0, -0.2, 0.3, 5.0, 0.2, 0.3, 5.0, 0.2, 0.7]'])
    # the shipped landmark and marker agree: the marker spans the points, corner j = point j
    scenario = load_scenario(OMEGA07, [*MARKER, 'landmark.marker.size:=0.4'])
    g = MarkerGeometry.from_points(scenario.landmark.ravel())
    np.testing.assert_allclose(g.corners, scenario.landmark)
    # seen from the goal, corner 0 (point 0) is where the detector puts the marker's top-left
    camera = scenario.goal_matrix()
    image = render_marker(g, get_dictionary('DICT_APRILTAG_36h11'), 0, camera, scenario.intrinsics)
    detection = MarkerDetector('DICT_APRILTAG_36h11', 0, scenario.intrinsics).detect(image)
    exact = project(world_to_camera(camera, scenario.landmark), scenario.intrinsics.focal_length)[0]
    assert detection.ok and np.max(np.linalg.norm(detection.features - exact, axis=1)) <= CORNER_PX


# -- controller -----------------------------------------------------------------------------

def test_controller_checks_camera_info_once_and_answers_step_0_at_once(ros):
    """camera_info against camera.*: a mismatch is said (the model keeps camera.*), later ones
    are not read; a feature set stamped 0 whose pan angle (stamp 0) has come is answered without
    waiting controller.input_wait (a stamp of 0 is a stamp)."""
    from sensor_msgs.msg import JointState
    import time

    from vpc_ros.core.camera import Intrinsics
    from vpc_ros.nodes.messages import features_message
    from vpc_ros.nodes.simulator import camera_info
    from vpc_ros.nodes.vpc_controller import VPCControllerNode

    config = CONFIG / 'omega03.yaml'
    overrides = ['controller.input_wait:=5.0', 'vpc.prediction_horizon:=10', 'vpc.control_horizon:=10']
    ros('--params-file', config, *[a for o in overrides for a in ('-p', o)])
    scenario = load_scenario(config, overrides)
    node = VPCControllerNode()
    probe = Probe(node)
    probe.listen(DiagnosticArray, 'vpc/status')
    pub_info = probe.node.create_publisher(CameraInfo, 'camera/camera_info', RELIABLE)
    pub_j = probe.node.create_publisher(JointState, 'joint_states', 10)
    pub_f = probe.node.create_publisher(PoseArray, 'features', RELIABLE)
    for pub in (pub_info, pub_j, pub_f):
        probe.wait_matched(pub)
    pub_info.publish(camera_info(Intrinsics(500.0, 640, 480), to_time(0.0)))
    probe.spin_until(lambda: node.camera_info_checked is not None)
    assert 'K [500.0' in node.camera_info_checked and 'camera.focal_length 400.0' in node.camera_info_checked
    assert 'size' not in node.camera_info_checked
    assert '/camera/camera_info' not in {sub.topic_name for sub in node.subscriptions}
    pub_info.publish(camera_info(Intrinsics(400.0, 320, 240), to_time(0.5)))
    probe.spin_for(0.3)
    assert 'size' not in node.camera_info_checked                    # checked once
    node.camera_info_checked = None
    node.on_camera_info(camera_info(scenario.intrinsics, to_time(1.0)))
    assert node.camera_info_checked == ''                             # agrees: nothing to say
    # step 0: the pan angle at stamp 0, then the features at stamp 0
    joint = JointState(name=['pan_joint'], position=[float(scenario.initial_state[3])], velocity=[0.0])
    joint.header.stamp = to_time(0.0)
    pub_j.publish(joint)
    probe.spin_for(0.2)
    features, depth = measure_features(scenario, scenario.initial_state)
    sent = time.monotonic()
    pub_f.publish(features_message(features, depth, to_time(0.0)))
    probe.spin_until(lambda: any(stamp_key(s.header.stamp) == 0 for s in probe.inbox['vpc/status']))
    assert time.monotonic() - sent < 2.5                               # not the 5 s wait
    node.destroy_node()


def test_a_camera_info_or_scan_it_cannot_use_is_refused_in_one_line(ros):
    """camera_info whose K is not the core's pinhole (principal point off centre), and a scan in
    another frame: a WARN status naming the topic, counted; the node goes on."""
    ros(*args('obstacle_sensor.source:=scan', 'feature_extractor.image_qos:=reliable',
              'obstacle_sensor.scan_qos:=reliable'))
    scenario = load_scenario(OMEGA07)
    from vpc_ros.core.camera import Intrinsics
    from vpc_ros.nodes.feature_extractor import FeatureExtractorNode
    from vpc_ros.nodes.obstacle_sensor import ObstacleSensorNode
    from vpc_ros.nodes.simulator import camera_info

    extractor = FeatureExtractorNode()
    probe = ExtractorProbe(extractor)
    bad = camera_info(Intrinsics(400.0, 640, 480), to_time(0.0))
    bad.k = [400.0, 0.0, 300.0, 0.0, 400.0, 240.0, 0.0, 0.0, 1.0]
    probe.pub_info.publish(bad)
    probe.spin_until(lambda: probe.status_of(0) is not None)
    status = probe.status_of(0)
    assert status.level == DiagnosticStatus.WARN and '\n' not in status.message
    assert status.message.startswith('camera/camera_info refused: ValueError: K ['), status.message
    assert 'principal point at the image centre' in status.message and extractor.intrinsics is None
    probe.pub_info.publish(camera_info(scenario.intrinsics, to_time(0.5)))
    probe.spin_until(lambda: extractor.intrinsics == scenario.intrinsics)
    extractor.destroy_node()

    sensor = ObstacleSensorNode()
    scans = ScanProbe(sensor)
    geometry = ScanGeometry(**scenario.scan_fields())
    scans.odom(scenario.initial_state, 0)
    scans.scan(geometry, scenario.initial_state, scenario.obstacles, 0)
    scans.spin_until(lambda: scans.obstacles_of(0) is not None)
    msg = LaserScan(angle_min=-1.0, angle_increment=0.01, range_min=0.05, range_max=8.0, ranges=[1.0] * 10)
    msg.header.stamp, msg.header.frame_id = to_time(0.5), 'laser'
    scans.pub_scan.publish(msg)
    scans.spin_until(lambda: any(s.status[0].message.startswith('scan refused')
                                 for s in scans.inbox['obstacle_sensor/status']))
    status = [s.status[0] for s in scans.inbox['obstacle_sensor/status']
              if s.status[0].message.startswith('scan refused')][0]
    assert status.level == DiagnosticStatus.WARN
    assert status.message == "scan refused: frame 'laser', expected 'base_scan'"
    assert scans.obstacles_of(500_000_000) is None
    sensor.destroy_node()


def test_the_shipped_real_sensors_config_is_omega07_on_the_switches():
    """config/real_sensors.yaml is what the -p switches make of omega07; vpc_demo then records the
    scan and the obstacle sensor's status, and no depth image."""
    from vpc_ros.tools.demo import interface_topics

    switches = ['simulator.landmark_style:=marker', 'feature_extractor.detector:=aruco',
                'feature_extractor.depth_source:=marker_pose', 'simulator.publish_depth:=false',
                'obstacle_sensor.source:=scan']
    shipped = load_scenario(CONFIG / 'real_sensors.yaml').params
    switched = load_scenario(OMEGA07, switches).params
    differ = {n for n in shipped if shipped[n] != switched[n]}
    assert differ == {'landmark.marker.size'} and shipped['landmark.marker.size'] == 0.4
    topics = interface_topics(load_scenario(CONFIG / 'real_sensors.yaml'))
    assert topics['scan'][0] == 'sensor_msgs/msg/LaserScan' and 'obstacle_sensor/status' in topics
    assert 'camera/depth/image_raw' not in topics
    assert 'camera/depth/image_raw' in interface_topics(load_scenario(OMEGA07))
