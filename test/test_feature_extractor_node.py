"""The feature_extractor node over real DDS: a probe node publishes images and listens to it."""

from pathlib import Path
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import isolated_dds_env
from vpc_ros.nodes.qos import RELIABLE  # lockstep configs: reliable camera streams

from vpc_ros.core.closed_loop import measure_features
from vpc_ros.core.scenario import load_scenario
from vpc_ros.vision import render
from vpc_ros.vision.renderer import depth_to_millimetres

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / 'config' / 'omega07.yaml'
TIMEOUT = 15.0      # s, for discovery and for every expected message


@pytest.fixture
def ros_env(monkeypatch):
    """A DDS domain of its own on loopback for this test (and its child processes), with the
    shipped shared-memory transport: over Fast DDS's default one a 1.2 MB depth image took
    seconds to cross from this process to the executable."""
    from vpc_ros.tools.dds_setup import claim_domain

    env = isolated_dds_env(claim_domain())
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    return env


@pytest.fixture(scope='module')
def scenario():
    return load_scenario(CONFIG)


def image_message(array, encoding, stamp_ns, pad=0, bigendian=False):
    """sensor_msgs/Image of a 2-D (or H x W x C) array, rows padded by ``pad`` bytes."""
    from sensor_msgs.msg import Image

    array = np.ascontiguousarray(array)
    if bigendian:
        array = array.astype(array.dtype.newbyteorder('>'))
    rows = array.reshape(array.shape[0], -1).view(np.uint8)
    rows = np.hstack((rows, np.zeros((rows.shape[0], pad), np.uint8)))
    msg = Image(height=array.shape[0], width=array.shape[1], encoding=encoding,
                is_bigendian=int(bigendian), step=rows.shape[1], data=rows.tobytes())
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = 'camera_optical_frame'
    return msg


def stamp_ns(msg):
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec


class Probe:
    """The node under test and a probe node in one executor of a context of their own."""

    def __init__(self, args):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import qos_profile_sensor_data
        from sensor_msgs.msg import CameraInfo, Image

        from vpc_ros.nodes.feature_extractor import FeatureExtractorNode

        self.context = rclpy.Context()
        rclpy.init(args=args, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.node = FeatureExtractorNode(context=self.context)
        self.probe = Node('probe', context=self.context)
        self.features, self.status = [], []
        self.pub_image = self.probe.create_publisher(Image, 'camera/image_raw', RELIABLE)
        self.pub_depth = (self.probe.create_publisher(Image, 'camera/depth/image_raw', RELIABLE)
                          if self.node.with_depth_image else None)
        self.pub_info = self.probe.create_publisher(CameraInfo, 'camera/camera_info', RELIABLE)
        self.probe.create_subscription(PoseArray, 'features', self.features.append, qos_profile_sensor_data)
        self.probe.create_subscription(DiagnosticArray, 'feature_extractor/status', self.status.append, 10)
        for node in (self.node, self.probe):
            self.executor.add_node(node)
        self.spin_until(lambda: (self.pub_image.get_subscription_count() and
                                 (self.pub_depth is None or self.pub_depth.get_subscription_count()) and
                                 self.pub_info.get_subscription_count() and
                                 self.node.pub_features.get_subscription_count() and
                                 self.node.pub_status.get_subscription_count()), 'discovery')

    def send_camera_info(self, intrinsics):
        """Publish camera_info (of the simulator) until the node has taken its intrinsics."""
        from vpc_ros.nodes.simulator import camera_info
        from vpc_ros.nodes.messages import to_time

        deadline = time.monotonic() + TIMEOUT
        while self.node.intrinsics is None:
            assert time.monotonic() < deadline, 'camera_info not taken'
            self.pub_info.publish(camera_info(intrinsics, to_time(0.0)))
            sent = time.monotonic()
            while self.node.intrinsics is None and time.monotonic() - sent < 0.5:
                self.executor.spin_once(timeout_sec=0.05)

    def spin_until(self, condition, what, timeout=TIMEOUT):
        deadline = time.monotonic() + timeout
        while not condition():
            assert time.monotonic() < deadline, f'timed out waiting for {what}'
            self.executor.spin_once(timeout_sec=0.05)

    def status_of(self, stamp):
        found = [s for s in self.status if stamp_ns(s) == stamp]
        return found[-1].status[0] if found else None

    def features_of(self, stamp):
        return [f for f in self.features if stamp_ns(f) == stamp]

    def send(self, image, depth):
        """Publish a pair (again, if best effort lost it) until its status arrives; returns it."""
        stamp = stamp_ns(image)
        deadline = time.monotonic() + TIMEOUT
        while self.status_of(stamp) is None:
            assert time.monotonic() < deadline, f'no status for stamp {stamp}'
            self.pub_image.publish(image)
            if self.pub_depth is not None:
                self.pub_depth.publish(depth)
            sent = time.monotonic()
            while self.status_of(stamp) is None and time.monotonic() - sent < 1.0:
                self.executor.spin_once(timeout_sec=0.05)
        return self.status_of(stamp)

    def close(self):
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        self.probe.destroy_node()
        rclpy.try_shutdown(context=self.context)


@pytest.fixture
def probe(ros_env, scenario):
    p = Probe(['--ros-args', '--params-file', str(CONFIG)])
    try:
        p.send_camera_info(scenario.intrinsics)
        yield p
    finally:
        p.close()


def rendered_pair(scenario, stamp, count=None, state=None, encoding='32FC1'):
    features, depth = measure_features(scenario, scenario.initial_state if state is None else state)
    mono, depth_image = render(features[:count], depth[:count], scenario.intrinsics, 4.0)
    if encoding == '16UC1':
        depth_image = depth_to_millimetres(depth_image)
    return (image_message(mono, 'mono8', stamp), image_message(depth_image, encoding, stamp),
            features, depth)


def positions(msg):
    """(N, 3) [X px, Y px, z m] of a feature PoseArray."""
    return np.array([[p.position.x, p.position.y, p.position.z] for p in msg.poses])


def values(status):
    return {kv.key: kv.value for kv in status.values}


def test_image_pair_gives_features_with_its_stamp(probe, scenario):
    from diagnostic_msgs.msg import DiagnosticStatus

    stamp = 12_500_000_000                                  # t = 12.5 s
    # a depth image whose camera image never comes: kept waiting, never processed
    probe.pub_depth.publish(rendered_pair(scenario, stamp - 500_000_000)[1])
    image, depth, features, z = rendered_pair(scenario, stamp)
    status = probe.send(image, depth)
    assert status.level == DiagnosticStatus.OK and status.message == 'ok'
    assert values(status)['blob_count'] == '4' and float(values(status)['extraction_ms']) >= 0.0
    probe.spin_until(lambda: probe.features_of(stamp), 'features')
    msg = probe.features_of(stamp)[0]
    assert msg.header.frame_id == 'camera_optical_frame'
    got = positions(msg)
    np.testing.assert_allclose(got[:, :2], features, atol=0.01)         # px, landmark order
    np.testing.assert_allclose(got[:, 2], z, rtol=1e-6)                  # m
    assert all(p.orientation.w == 1.0 for p in msg.poses)
    assert probe.status_of(stamp - 500_000_000) is None
    assert all(stamp_ns(s) == stamp for s in probe.status)


def test_16uc1_depth_pair_gives_depths_in_metres(probe, scenario):
    from diagnostic_msgs.msg import DiagnosticStatus

    stamp = 13_000_000_000
    image, depth, features, z = rendered_pair(scenario, stamp, encoding='16UC1')
    assert probe.send(image, depth).level == DiagnosticStatus.OK
    probe.spin_until(lambda: probe.features_of(stamp), 'features')
    got = positions(probe.features_of(stamp)[0])
    np.testing.assert_allclose(got[:, :2], features, atol=0.01)         # px
    np.testing.assert_allclose(got[:, 2], z, rtol=0, atol=0.5e-3 + 1e-7)  # m, rounded to the mm


def test_three_blobs_warn_and_publish_no_features(probe, scenario):
    from diagnostic_msgs.msg import DiagnosticStatus

    bad = 1_000_000_000
    image, depth, _, _ = rendered_pair(scenario, bad, count=3)
    status = probe.send(image, depth)
    assert status.level == DiagnosticStatus.WARN
    assert status.message == 'found 3 blobs, expected 4' and values(status)['blob_count'] == '3'
    # the next good pair's features come after anything published for the bad one (same writer)
    good = 1_500_000_000
    image, depth, _, _ = rendered_pair(scenario, good)
    assert probe.send(image, depth).level == DiagnosticStatus.OK
    probe.spin_until(lambda: probe.features_of(good), 'features of the good pair')
    assert not probe.features_of(bad)


def test_wrong_encoding_warns_without_crashing(probe, scenario):
    from diagnostic_msgs.msg import DiagnosticStatus

    stamp = 2_000_000_000
    image, depth, _, _ = rendered_pair(scenario, stamp)
    mono = np.frombuffer(image.data, np.uint8).reshape(480, 640)
    status = probe.send(image_message(mono.astype(np.uint16) * 256, 'mono16', stamp), depth)
    assert status.level == DiagnosticStatus.WARN
    assert status.message == ("camera/image_raw: unsupported encoding 'mono16', expected mono8, 8UC1, "
                              'rgb8, bgr8, rgba8, bgra8, yuv422 or yuv422_yuy2')
    assert values(status)['blob_count'] == '0'
    # still alive: padded rows and a big-endian depth image are decoded right
    stamp = 2_500_000_000
    state = np.array(scenario.initial_state) + [0.3, 0.1, 0.05, -0.02, 0.0]   # theta_t kept
    image, depth, features, z = rendered_pair(scenario, stamp, state=state)
    mono = np.frombuffer(image.data, np.uint8).reshape(480, 640)
    depth_m = np.frombuffer(depth.data, np.float32).reshape(480, 640)
    status = probe.send(image_message(mono, 'mono8', stamp, pad=3),
                        image_message(depth_m, '32FC1', stamp, pad=5, bigendian=True))
    assert status.level == DiagnosticStatus.OK, status.message
    probe.spin_until(lambda: probe.features_of(stamp), 'features')
    got = positions(probe.features_of(stamp)[0])
    np.testing.assert_allclose(got[:, :2], features, atol=0.01)
    np.testing.assert_allclose(got[:, 2], z, rtol=1e-6)
    assert not probe.features_of(2_000_000_000)


def yuv422(grey, u, v, order):
    """(H, W, 2) uint8 YUV 4:2:2 bytes of a grey (H, W) image, chroma (H, W / 2) u and v: UYVY or YUYV."""
    out = np.empty(grey.shape + (2,), np.uint8)
    luma, chroma = (1, 0) if order == 'UYVY' else (0, 1)
    out[:, :, luma] = grey
    out[:, 0::2, chroma], out[:, 1::2, chroma] = u, v
    return out


def test_colour_and_yuv_camera_images_give_the_features_of_their_grey(probe, scenario):
    """An rgb8, bgra8 or yuv422_yuy2 camera image of the rendered grey image (equal channels; Y
    the grey) gives the mono8 image's features: the exact projection within the same bound."""
    from diagnostic_msgs.msg import DiagnosticStatus

    image, depth, features, z = rendered_pair(scenario, 0)
    mono = np.frombuffer(image.data, np.uint8).reshape(480, 640)
    chroma = np.full((480, 320), 128, np.uint8)
    camera = {'rgb8': np.dstack([mono] * 3), 'bgra8': np.dstack([mono] * 3 + [np.full_like(mono, 255)]),
              'yuv422_yuy2': yuv422(mono, chroma, chroma, 'YUYV')}
    for k, (encoding, array) in enumerate(camera.items()):
        stamp = 3_000_000_000 + k * 500_000_000
        depth.header.stamp.sec, depth.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
        status = probe.send(image_message(array, encoding, stamp, pad=2), depth)
        assert status.level == DiagnosticStatus.OK, (encoding, status.message)
        probe.spin_until(lambda: probe.features_of(stamp), f'features of the {encoding} image')
        got = positions(probe.features_of(stamp)[0])
        np.testing.assert_allclose(got[:, :2], features, atol=0.01, err_msg=encoding)
        np.testing.assert_allclose(got[:, 2], z, rtol=1e-6, err_msg=encoding)


def test_camera_images_are_turned_to_grey_by_the_luma_and_the_y():
    """image_to_mono8 against the BT.601 luma 0.299 R + 0.587 G + 0.114 B (OpenCV rounds in fixed
    point: within one grey level), alpha ignored, and the Y bytes of UYVY / YUYV exactly; padded rows."""
    from vpc_ros.nodes.feature_extractor import image_to_mono8

    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (5, 6, 3), dtype=np.uint8)
    luma = rgb @ np.array([0.299, 0.587, 0.114])
    alpha = rng.integers(0, 256, (5, 6, 1), dtype=np.uint8)
    for encoding, array in (('rgb8', rgb), ('bgr8', rgb[:, :, ::-1]), ('rgba8', np.dstack([rgb, alpha])),
                            ('bgra8', np.dstack([rgb[:, :, ::-1], alpha]))):
        grey = image_to_mono8(image_message(array, encoding, 0, pad=3))
        assert grey.dtype == np.uint8 and grey.shape == (5, 6), encoding
        assert np.max(np.abs(grey - luma)) <= 1.0, encoding
    y = rng.integers(0, 256, (5, 6), dtype=np.uint8)
    u, v = rng.integers(0, 256, (2, 5, 3), dtype=np.uint8)
    for encoding, order in (('yuv422', 'UYVY'), ('yuv422_yuy2', 'YUYV')):
        grey = image_to_mono8(image_message(yuv422(y, u, v, order), encoding, 0, pad=1))
        np.testing.assert_array_equal(grey, y, err_msg=encoding)


def test_the_simulators_camera_encodings_turn_back_to_its_grey():
    """Every encoding of scenario.CAMERA_ENCODINGS, as the simulator sends the grey image
    (renderer.grey_as, simulator.image_message), is read back as that grey exactly."""
    from vpc_ros.core.scenario import CAMERA_ENCODINGS
    from vpc_ros.nodes.feature_extractor import image_to_mono8
    from vpc_ros.nodes.simulator import image_message as sent
    from vpc_ros.vision.renderer import grey_as

    mono = np.random.default_rng(5).integers(0, 256, (4, 6), dtype=np.uint8)
    for encoding in CAMERA_ENCODINGS:
        msg = sent(grey_as(mono, encoding), encoding, image_message(mono, 'mono8', 0).header.stamp)
        np.testing.assert_array_equal(image_to_mono8(msg), mono, err_msg=encoding)
    with pytest.raises(ValueError, match='even image width'):
        grey_as(mono[:, :5], 'yuv422')
    with pytest.raises(ValueError, match="unsupported camera encoding 'mono16'"):
        grey_as(mono, 'mono16')


def test_camera_info_with_distortion_is_refused():
    """intrinsics_from_camera_info: the simulator's camera_info (D all zero) gives its intrinsics;
    any non-zero (or NaN) distortion coefficient is a one-line ValueError naming D."""
    from vpc_ros.core.camera import Intrinsics
    from vpc_ros.nodes.feature_extractor import intrinsics_from_camera_info
    from vpc_ros.nodes.simulator import camera_info

    ideal = Intrinsics(400.0, 640, 480)
    msg = camera_info(ideal, image_message(np.zeros((2, 2), np.uint8), 'mono8', 0).header.stamp)
    assert intrinsics_from_camera_info(msg) == ideal
    msg.d = []
    assert intrinsics_from_camera_info(msg) == ideal
    for d in ([-0.1, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, float('nan')]):
        msg.d = d
        with pytest.raises(ValueError, match=r'^distortion D \[.*\] is not zero') as info:
            intrinsics_from_camera_info(msg)
        assert '\n' not in str(info.value)


@pytest.mark.parametrize('threads', (1, 0, 2))
def test_opencv_threads_follow_the_parameter(ros_env, threads):
    """feature_extractor.threads sets OpenCV's thread count for the process; 0 restores OpenCV's
    default (one per core), as a fresh process has it."""
    import cv2

    default = int(subprocess.check_output([sys.executable, '-c', 'import cv2; print(cv2.getNumThreads())'],
                                          text=True))
    p = Probe(['--ros-args', '--params-file', str(CONFIG), '-p', f'feature_extractor.threads:={threads}'])
    try:
        assert cv2.getNumThreads() == (threads or default)
    finally:
        p.close()
        cv2.setNumThreads(-1)


def test_image_conversion_honours_step_endianness_and_16uc1():
    from vpc_ros.nodes.feature_extractor import image_to_array, image_to_depth

    mono = np.arange(12, dtype=np.uint8).reshape(3, 4)
    np.testing.assert_array_equal(image_to_array(image_message(mono, 'mono8', 0, pad=4), ('mono8',)), mono)
    depth = np.array([[1.5, np.nan], [0.25, 3.0]], dtype=np.float32)
    mm = np.array([[1500, 0], [250, 3000]], dtype=np.uint16)
    for bigendian in (False, True):
        back = image_to_depth(image_message(depth, '32FC1', 0, pad=2, bigendian=bigendian))
        assert back.dtype == np.float32
        np.testing.assert_array_equal(back, depth)
        back = image_to_depth(image_message(mm, '16UC1', 0, pad=2, bigendian=bigendian))
        assert back.dtype == np.uint16
        np.testing.assert_array_equal(back, mm)
    with pytest.raises(ValueError, match="unsupported encoding 'mono8'"):
        image_to_depth(image_message(mono, 'mono8', 0))
    short = image_message(mono, 'mono8', 0)
    short.height = 4
    with pytest.raises(ValueError, match='does not fit'):
        image_to_array(short, ('mono8',))


def run_module(env, *args, **kwargs):
    return subprocess.Popen([sys.executable, '-m', 'vpc_ros.nodes.feature_extractor', *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kwargs)


def test_bad_parameter_exits_2_with_one_line(ros_env):
    proc = run_module(ros_env, '--ros-args', '--params-file', str(CONFIG),
                      '-p', 'feature_extractor.threshold:=300')
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert 'feature_extractor: error: parameter feature_extractor.threshold must be in [0, 254]' in err


def test_executable_serves_features_and_stops_on_sigint(ros_env, scenario):
    import rclpy
    from geometry_msgs.msg import PoseArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import CameraInfo, Image

    from vpc_ros.nodes.messages import to_time
    from vpc_ros.nodes.simulator import camera_info

    proc = run_module(ros_env, '--ros-args', '--params-file', str(CONFIG))
    context = rclpy.Context()
    rclpy.init(context=context)
    node = Node('probe', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    received = []
    try:
        pub_image = node.create_publisher(Image, 'camera/image_raw', RELIABLE)
        pub_depth = node.create_publisher(Image, 'camera/depth/image_raw', RELIABLE)
        pub_info = node.create_publisher(CameraInfo, 'camera/camera_info', RELIABLE)
        node.create_subscription(PoseArray, 'features', received.append, qos_profile_sensor_data)
        image, depth, features, _ = rendered_pair(scenario, 7_000_000_000)
        deadline = time.monotonic() + 30.0
        while not received:
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < deadline, 'no features from the executable'
            pub_info.publish(camera_info(scenario.intrinsics, to_time(0.0)))
            pub_image.publish(image)
            pub_depth.publish(depth)
            sent = time.monotonic()
            while not received and time.monotonic() - sent < 0.5:
                executor.spin_once(timeout_sec=0.05)
        np.testing.assert_allclose(positions(received[0])[:, :2], features, atol=0.01)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err


def test_an_image_it_cannot_use_is_refused_and_the_node_goes_on(probe, scenario):
    from diagnostic_msgs.msg import DiagnosticStatus

    # a negative stamp: refused before pairing, on both topics, counted
    image, depth, _, _ = rendered_pair(scenario, -1_000_000_000)
    status = probe.send(image, depth)
    assert status.level == DiagnosticStatus.WARN
    assert status.message.endswith('refused: ValueError: negative stamp'), status.message
    assert int(values(status)['refused']) >= 1
    # data shorter than height x step: the conversion says so for that pair
    stamp = 3_000_000_000
    image, depth, _, _ = rendered_pair(scenario, stamp)
    image.data = image.data[:1000]
    status = probe.send(image, depth)
    assert status.level == DiagnosticStatus.WARN and 'does not fit its 1000 data bytes' in status.message
    # alive: the next good pair gives its features
    stamp = 3_500_000_000
    image, depth, features, _ = rendered_pair(scenario, stamp)
    assert probe.send(image, depth).level == DiagnosticStatus.OK
    probe.spin_until(lambda: probe.features_of(stamp), 'features after the refusals')
    np.testing.assert_allclose(positions(probe.features_of(stamp)[0])[:, :2], features, atol=0.01)
