"""feature_extractor node: the landmark features S and depths from a camera (and its depth image).

Intrinsics come from ``camera/camera_info`` (K and the image size of the first message; K must
have fx = fy and the principal point at the image centre, as the core's pinhole model): until it
has come, images are held (the last UNPAIRED) and the status says 'waiting for camera_info'.
Detector (`feature_extractor.detector`): ``blobs``, one disc per landmark point
(vpc_ros.vision.FeatureExtractor, S* orders them), or ``aruco``, the four corners of the landmark
marker (`landmark.marker.*`, vpc_ros.sensing.marker_detect.MarkerDetector, tracked from image to
image with `feature_extractor.marker_tracking`) in landmark order; another marker in view or the
marker partly out of the image is a WARN status and no features.
Camera images (``camera/image_raw``): mono8 or 8UC1, or rgb8, bgr8, rgba8, bgra8, yuv422 (UYVY),
yuv422_yuy2 (YUYV), turned to grey (image_to_mono8); Bayer and 16-bit images are refused.
Depths (`feature_extractor.depth_source`): ``depth_image``, from ``camera/depth/image_raw``
(32FC1 m or 16UC1 mm) paired with the image by exact header stamp (the last UNPAIRED of each
wait for their partner): the median over a blob, or over a 7 x 7 px window at a marker corner;
or ``marker_pose``, the corners' z_c from the marker's pose (marker_detect.marker_pose, PnP),
no depth image subscribed.  Subscriptions use the QoS `feature_extractor.image_qos` (sensor:
best effort, or reliable; qos.named_qos).  Publishes ``features`` (geometry_msgs/PoseArray, the
README mapping, stamp of the image, the same QoS) only when the extraction is ok, and
``feature_extractor/status`` (diagnostic_msgs/DiagnosticArray, reliable) for every image (pair):
level OK or WARN, message 'ok' or why not, values blob_count (aruco: markers decoded),
extraction_ms, marker_pass (aruco: 'tracked' or 'full', MarkerDetector.last_pass),
unpaired_dropped, refused.  An image or camera_info it cannot use (wrong encoding or size, a
negative stamp, an error of the extraction) gives a WARN status and a throttled log line naming
the topic, and is counted in ``refused``; it never ends the node.
"""

import sys
import time

import cv2
import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray
from sensor_msgs.msg import CameraInfo, Image

from vpc_ros.core.camera import Intrinsics
from vpc_ros.core.scenario import CAMERA_ENCODINGS, DEPTH_ENCODINGS
from vpc_ros.nodes.lean_node import LeanNode
from vpc_ros.nodes.messages import features_message, stamp_key, status_message
from vpc_ros.nodes.node_main import run_node
from vpc_ros.nodes.parameters import declare_scenario
from vpc_ros.nodes.qos import named_qos
from vpc_ros.sensing.marker import MarkerGeometry
from vpc_ros.sensing.marker_detect import MarkerDetector, marker_pose
from vpc_ros.vision.extractor import FeatureExtractor, use_opencv_threads

UNPAIRED = 5        # images kept per topic while waiting for the other image of the same stamp
# encoding (ROS sensor_msgs image_encodings) -> (numpy dtype of a channel, channels per pixel)
_PIXELS = {'mono8': ('u1', 1), '8UC1': ('u1', 1), '32FC1': ('f4', 1), '16UC1': ('u2', 1),
           'rgb8': ('u1', 3), 'bgr8': ('u1', 3), 'rgba8': ('u1', 4), 'bgra8': ('u1', 4),
           'yuv422': ('u1', 2), 'yuv422_yuy2': ('u1', 2)}
# a camera image in colour or YUV 4:2:2 (yuv422: UYVY, yuv422_yuy2: YUYV) to grey, by OpenCV
_TO_GREY = {'rgb8': cv2.COLOR_RGB2GRAY, 'bgr8': cv2.COLOR_BGR2GRAY, 'rgba8': cv2.COLOR_RGBA2GRAY,
            'bgra8': cv2.COLOR_BGRA2GRAY, 'yuv422': cv2.COLOR_YUV2GRAY_UYVY,
            'yuv422_yuy2': cv2.COLOR_YUV2GRAY_YUY2}
CORNER_WINDOW = 3   # px: a marker corner's depth is the median over (2 CORNER_WINDOW + 1)^2 pixels
TOPICS = ('camera/image_raw', 'camera/depth/image_raw', 'camera/camera_info')


def image_to_array(msg, encodings):
    """(H, W) numpy array, (H, W, C) for C channels, of a sensor_msgs/Image in one of ``encodings``.

    Honours ``step`` (row stride, bytes) and ``is_bigendian``; the result is
    native-endian and contiguous.  ValueError if the encoding or data size is wrong.
    """
    if msg.encoding not in encodings:
        allowed = ' or '.join(filter(None, (', '.join(encodings[:-1]), encodings[-1])))
        raise ValueError(f'unsupported encoding {msg.encoding!r}, expected {allowed}')
    kind, channels = _PIXELS[msg.encoding]
    dtype = np.dtype(kind).newbyteorder('>' if msg.is_bigendian else '<')
    row = msg.width * channels * dtype.itemsize
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if msg.height == 0 or msg.width == 0 or msg.step < row or data.size < msg.step * (msg.height - 1) + row:
        raise ValueError(f'{msg.encoding} image {msg.width}x{msg.height} with step {msg.step} '
                         f'does not fit its {data.size} data bytes')
    shape, strides = (msg.height, msg.width), (msg.step, channels * dtype.itemsize)
    if channels > 1:
        shape, strides = shape + (channels,), strides + (dtype.itemsize,)
    array = np.ndarray(shape, dtype, buffer=data, strides=strides)
    return np.ascontiguousarray(array, dtype=dtype.newbyteorder('='))


def image_to_mono8(msg):
    """Camera image as grey (H, W) uint8: mono8 or 8UC1 as they are, colour and YUV 4:2:2 converted.

    rgb8, bgr8, rgba8, bgra8: OpenCV's luma (0.299 R + 0.587 G + 0.114 B); yuv422 (UYVY) and
    yuv422_yuy2 (YUYV): their Y.
    """
    image = image_to_array(msg, CAMERA_ENCODINGS)
    code = _TO_GREY.get(msg.encoding)
    return image if code is None else cv2.cvtColor(image, code)


def image_to_depth(msg):
    """Depth image (H, W): float32 m (32FC1) or uint16 mm (16UC1), as FeatureExtractor takes it."""
    return image_to_array(msg, DEPTH_ENCODINGS)


def intrinsics_from_camera_info(msg):
    """Intrinsics (f, width, height) of a sensor_msgs/CameraInfo; ValueError (one line) if unusable.

    The core's pinhole model has square pixels, the principal point at the image centre and no
    distortion: K must be [f, 0, W/2; 0, f, H/2; 0, 0, 1] (to 1e-3 px) and D empty or all zero
    (a distorted image would give features the model does not predict).
    """
    k = np.asarray(msg.k, dtype=float)
    w, h = int(msg.width), int(msg.height)
    if w < 2 or h < 2 or k.shape != (9,) or not np.all(np.isfinite(k)) or not k[0] > 0:
        raise ValueError(f'K {k.tolist()} and size {w}x{h} are not a pinhole camera')
    expected = np.array([k[0], 0.0, w / 2.0, 0.0, k[0], h / 2.0, 0.0, 0.0, 1.0])
    if np.max(np.abs(k - expected)) > 1e-3:
        raise ValueError(f'K {k.tolist()} is not [f, 0, W/2; 0, f, H/2; 0, 0, 1] for {w}x{h} '
                         '(fx = fy, principal point at the image centre)')
    d = np.asarray(msg.d, dtype=float)
    if np.any(d != 0.0):                # NaN too
        raise ValueError(f'distortion D {d.tolist()} is not zero: the pinhole model has none '
                         '(rectify the image and send a camera_info for it with D = 0)')
    return Intrinsics(float(k[0]), w, h)


def corner_depths(depth, pixels, window=CORNER_WINDOW):
    """Depths (4,) m at marker corners [u, v] (4, 2): median of the finite, positive values near each.

    depth: (H, W) float32 m or uint16 mm (0: none); NaN where none is found.
    """
    metres = depth.astype(np.float64) / 1000.0 if depth.dtype == np.uint16 else depth.astype(np.float64)
    out = np.full(len(pixels), np.nan)
    for j, (u, v) in enumerate(np.rint(pixels).astype(int)):
        patch = metres[max(v - window, 0):v + window + 1, max(u - window, 0):u + window + 1]
        good = patch[np.isfinite(patch) & (patch > 0)]
        if good.size:
            out[j] = float(np.median(good))
    return out


class FeatureExtractorNode(LeanNode):
    """Pairs image and depth by stamp, extracts, publishes; see the module docstring."""

    NAME = 'feature_extractor'

    def __init__(self, **kwargs):
        super().__init__(self.NAME, **kwargs)
        self.scenario = sc = declare_scenario(self)
        p = sc.params
        use_opencv_threads(p['feature_extractor.threads'])
        self.aruco = p['feature_extractor.detector'] == 'aruco'
        self.with_depth_image = p['feature_extractor.depth_source'] == 'depth_image'
        self.side = MarkerGeometry.from_points(sc.landmark.ravel()).side if self.aruco else None
        self.intrinsics = None             # from the first usable camera_info
        self.detector = None
        # checks threshold and min_area at start (ConfigError); rebuilt with camera_info's intrinsics
        self.extractor = FeatureExtractor(sc.intrinsics, sc.desired_features(),
                                          p['feature_extractor.threshold'], p['feature_extractor.min_area'])
        self.held = []                     # images (and depth images) come before the first camera_info
        self.pending = ({}, {})            # unpaired image / depth messages by stamp (ns), oldest first
        self.unpaired_dropped = 0
        self.refused = 0
        qos = named_qos(p['feature_extractor.image_qos'])
        # subscriptions before publishers: a publisher in the graph means this node listens
        self.create_subscription(Image, TOPICS[0], lambda m: self.guarded(0, m), qos)
        if self.with_depth_image:
            self.create_subscription(Image, TOPICS[1], lambda m: self.guarded(1, m), qos)
        self.sub_info = self.create_subscription(CameraInfo, TOPICS[2], lambda m: self.guarded(2, m), qos)
        self.pub_features = self.create_publisher(PoseArray, 'features', qos)
        self.pub_status = self.create_publisher(DiagnosticArray, 'feature_extractor/status', 10)
        what = (f"marker {p['landmark.marker.dictionary']} id {p['landmark.marker.id']} "
                f'({self.side:g} m)' if self.aruco else 'blobs')
        depth = 'depth image' if self.with_depth_image else 'marker pose'
        self.get_logger().info(f'{len(sc.landmark)} landmark points from {what}, depths from the {depth}; '
                               f'waiting for {TOPICS[2]}')

    def on_camera_info(self, msg):
        """The first usable camera_info sets the intrinsics; held images are then processed."""
        if self.intrinsics is not None:
            return
        intrinsics = intrinsics_from_camera_info(msg)
        p = self.scenario.params
        self.intrinsics = intrinsics
        # later ones are not read: each would wake this node while it extracts the image of the step
        self.destroy_subscription(self.sub_info)
        if self.aruco:
            self.detector = MarkerDetector(p['landmark.marker.dictionary'], p['landmark.marker.id'],
                                           intrinsics, track=p['feature_extractor.marker_tracking'])
        else:
            self.extractor = FeatureExtractor(intrinsics, self.scenario.desired_features(),
                                              p['feature_extractor.threshold'],
                                              p['feature_extractor.min_area'])
        self.get_logger().info(f'intrinsics from {TOPICS[2]}: f = {intrinsics.focal_length:g} px, '
                               f'{intrinsics.width}x{intrinsics.height}')
        held, self.held = self.held, []
        for which, image in held:
            self.guarded(which, image)

    def guarded(self, which, msg):
        """on_image, with any failure refused (status WARN, log, count) instead of ending the node."""
        topic = TOPICS[which]
        try:
            if stamp_key(msg.header.stamp) < 0:
                raise ValueError('negative stamp')
            if which == 2:
                self.on_camera_info(msg)
            elif self.intrinsics is None:
                self.hold(which, msg)
            elif which == 0 and not self.with_depth_image:
                self.process(self.locate(msg), None)
            else:
                self.on_image(which, msg)
        except Exception as exc:    # noqa: BLE001  (an image must never end the node)
            self.refused += 1
            self.warn(f'{topic} refused: {type(exc).__name__}: {exc}', msg.header.stamp)

    def warn(self, why, stamp):
        """Log ``why`` (throttled) and publish it as a WARN status without features."""
        self.get_logger().warning(why, throttle_duration_sec=2.0)
        self.pub_status.publish(status_message(
            self.NAME, DiagnosticStatus.WARN, why, stamp,
            {'blob_count': 0, 'extraction_ms': '', 'unpaired_dropped': self.unpaired_dropped,
             'refused': self.refused}, hardware_id='camera'))

    def hold(self, which, msg):
        """Keep an image until the first camera_info (the last UNPAIRED per topic); WARN status."""
        self.held.append((which, msg))
        if sum(w == which for w, _ in self.held) > UNPAIRED:
            self.held.remove(next(h for h in self.held if h[0] == which))
            self.unpaired_dropped += 1
        if which == 0:
            self.warn(f"waiting for camera_info on '{TOPICS[2]}' (image held)", msg.header.stamp)

    def on_image(self, which, msg):
        """Image (which 0) or depth (1) message: process it with its partner, or keep it waiting.

        A camera image waiting for its depth image is located at once (FeatureExtractor.locate),
        so that only the depth's part of the work is left when the depth image comes.
        """
        key = stamp_key(msg.header.stamp)
        partner = self.pending[1 - which].pop(key, None)
        if partner is None:
            waiting = self.pending[which]
            waiting[key] = self.locate(msg) if which == 0 else msg
            if len(waiting) > UNPAIRED:
                del waiting[next(iter(waiting))]
                self.unpaired_dropped += 1
            return
        self.process(*((self.locate(msg), partner) if which == 0 else (partner, msg)))

    def locate(self, image):
        """(image message, its Located or the conversion error, seconds spent) of a camera image."""
        start = time.perf_counter()
        try:
            mono8 = image_to_mono8(image)
            located = self.detector.detect(mono8) if self.aruco else self.extractor.locate(mono8)
        except ValueError as exc:
            located = f'camera/image_raw: {exc}'
        return image, located, time.perf_counter() - start

    def process(self, located, depth):
        """Extract from one pair (its camera image located); publish the features (if ok) and the status."""
        image, located, elapsed = located
        start = time.perf_counter()
        result = None
        features = depths = None
        count = 0
        if isinstance(located, str):
            message = located
        elif self.aruco:
            message, features, depths = self.marker_features(located, depth)
            count = len(located.ids)
        else:
            try:
                result = self.extractor.finish(located, image_to_depth(depth))
                message = result.status
            except ValueError as exc:
                message = f'camera/depth/image_raw: {exc}'
            if result is not None:
                count = result.blob_count
                features, depths = (result.features, result.depths) if result.ok else (None, None)
        elapsed_ms = (elapsed + time.perf_counter() - start) * 1e3
        ok = message == 'ok'
        stamp = image.header.stamp
        if ok:
            self.pub_features.publish(features_message(features, depths, stamp))
        else:
            self.get_logger().warning(f'no features at t = {stamp.sec}.{stamp.nanosec:09d}: {message}',
                                      throttle_duration_sec=2.0)
        level = DiagnosticStatus.OK if ok else DiagnosticStatus.WARN
        self.pub_status.publish(status_message(
            self.NAME, level, message, stamp,
            {'blob_count': count, 'extraction_ms': f'{elapsed_ms:.3f}',
             **({'marker_pass': self.detector.last_pass} if self.aruco else {}),
             'unpaired_dropped': self.unpaired_dropped, 'refused': self.refused}, hardware_id='camera'))

    def marker_features(self, detection, depth):
        """(message, features (4, 2) px, depths (4,) m) of a MarkerDetection; message 'ok' or why not."""
        if not detection.ok:
            return detection.status, None, None
        if depth is None:
            pose = marker_pose(detection.features, self.side, self.intrinsics)
            return ('ok' if pose.ok else f'marker pose: {pose.status}'), detection.features, pose.depths
        try:
            z = corner_depths(image_to_depth(depth), self.intrinsics.to_pixels(detection.features))
        except ValueError as exc:
            return f'camera/depth/image_raw: {exc}', None, None
        missing = np.flatnonzero(~np.isfinite(z))
        if missing.size:
            return f'no depth at marker corner {missing[0]}', None, None
        return 'ok', detection.features, z


def main(args=None):
    """Entry point of the feature_extractor executable."""
    return run_node(FeatureExtractorNode, args)


if __name__ == '__main__':
    sys.exit(main())
