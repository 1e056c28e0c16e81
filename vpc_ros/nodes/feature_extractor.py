"""feature_extractor node: the landmark features S and depths from a camera and its depth image.

Subscribes ``camera/image_raw`` (mono8) and ``camera/depth/image_raw`` (32FC1 m,
or 16UC1 mm) with the QoS `feature_extractor.image_qos` (sensor: best effort,
or reliable; qos.named_qos), and pairs them by exact header stamp (the last
UNPAIRED of each wait for their partner).  Each pair goes through
vpc_ros.vision.FeatureExtractor (the scenario's intrinsics, landmark and S*
give the expected number and pattern of the points).  Publishes ``features``
(geometry_msgs/PoseArray, the README mapping, stamp of the images, the same
QoS) only when the extraction is ok, and ``feature_extractor/status``
(diagnostic_msgs/DiagnosticArray, reliable) for every pair: level OK or WARN,
message 'ok' or why not, values blob_count, extraction_ms, unpaired_dropped,
refused.  An image it cannot use (wrong encoding or size, a negative stamp, an
error of the extraction) gives a WARN status and a throttled log line naming
the topic, and is counted in ``refused``; it never ends the node.
"""

import sys
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray
from sensor_msgs.msg import Image

from vpc_ros.core.scenario import DEPTH_ENCODINGS
from vpc_ros.nodes.lean_node import LeanNode
from vpc_ros.nodes.messages import features_message, stamp_key, status_message
from vpc_ros.nodes.node_main import run_node
from vpc_ros.nodes.parameters import declare_scenario
from vpc_ros.nodes.qos import named_qos
from vpc_ros.vision.extractor import FeatureExtractor, use_opencv_threads

UNPAIRED = 5        # images kept per topic while waiting for the other image of the same stamp
_DTYPES = {'mono8': 'u1', '8UC1': 'u1', '32FC1': 'f4', '16UC1': 'u2'}


def image_to_array(msg, encodings):
    """(H, W) numpy array of a sensor_msgs/Image in one of ``encodings``.

    Honours ``step`` (row stride, bytes) and ``is_bigendian``; the result is
    native-endian and contiguous.  ValueError if the encoding or data size is wrong.
    """
    if msg.encoding not in encodings:
        raise ValueError(f'unsupported encoding {msg.encoding!r}, expected {" or ".join(encodings)}')
    dtype = np.dtype(_DTYPES[msg.encoding]).newbyteorder('>' if msg.is_bigendian else '<')
    row = msg.width * dtype.itemsize
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if msg.height == 0 or msg.width == 0 or msg.step < row or data.size < msg.step * (msg.height - 1) + row:
        raise ValueError(f'{msg.encoding} image {msg.width}x{msg.height} with step {msg.step} '
                         f'does not fit its {data.size} data bytes')
    array = np.ndarray((msg.height, msg.width), dtype, buffer=data, strides=(msg.step, dtype.itemsize))
    return np.ascontiguousarray(array, dtype=dtype.newbyteorder('='))


def image_to_mono8(msg):
    """Camera image (H, W) uint8 (mono8 or 8UC1)."""
    return image_to_array(msg, ('mono8', '8UC1'))


def image_to_depth(msg):
    """Depth image (H, W): float32 m (32FC1) or uint16 mm (16UC1), as FeatureExtractor takes it."""
    return image_to_array(msg, DEPTH_ENCODINGS)


class FeatureExtractorNode(LeanNode):
    """Pairs image and depth by stamp, extracts, publishes; see the module docstring."""

    NAME = 'feature_extractor'

    def __init__(self, **kwargs):
        super().__init__(self.NAME, **kwargs)
        self.scenario = sc = declare_scenario(self)
        p = sc.params
        use_opencv_threads(p['feature_extractor.threads'])
        self.extractor = FeatureExtractor(sc.intrinsics, sc.desired_features(),
                                          p['feature_extractor.threshold'], p['feature_extractor.min_area'])
        self.pending = ({}, {})            # unpaired image / depth messages by stamp (ns), oldest first
        self.unpaired_dropped = 0
        self.refused = 0
        qos = named_qos(p['feature_extractor.image_qos'])
        # subscriptions before publishers: a publisher in the graph means this node listens
        self.create_subscription(Image, 'camera/image_raw', lambda m: self.guarded(0, m), qos)
        self.create_subscription(Image, 'camera/depth/image_raw', lambda m: self.guarded(1, m), qos)
        self.pub_features = self.create_publisher(PoseArray, 'features', qos)
        self.pub_status = self.create_publisher(DiagnosticArray, 'feature_extractor/status', 10)
        self.get_logger().info(f'{len(sc.landmark)} landmark points, threshold '
                               f'{self.extractor.threshold}, min area {self.extractor.min_area} px')

    def guarded(self, which, msg):
        """on_image, with any failure refused (status WARN, log, count) instead of ending the node."""
        topic = ('camera/image_raw', 'camera/depth/image_raw')[which]
        try:
            if stamp_key(msg.header.stamp) < 0:
                raise ValueError('negative stamp')
            self.on_image(which, msg)
        except Exception as exc:    # noqa: BLE001  (an image must never end the node)
            self.refused += 1
            why = f'{topic} refused: {type(exc).__name__}: {exc}'
            self.get_logger().warning(why, throttle_duration_sec=2.0)
            self.pub_status.publish(status_message(
                self.NAME, DiagnosticStatus.WARN, why, msg.header.stamp,
                {'blob_count': 0, 'extraction_ms': '', 'unpaired_dropped': self.unpaired_dropped,
                 'refused': self.refused}, hardware_id='camera'))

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
            located = self.extractor.locate(image_to_mono8(image))
        except ValueError as exc:
            located = f'camera/image_raw: {exc}'
        return image, located, time.perf_counter() - start

    def process(self, located, depth):
        """Extract from one pair (its camera image located); publish the features (if ok) and the status."""
        image, located, elapsed = located
        start = time.perf_counter()
        result = None
        if isinstance(located, str):
            message = located
        else:
            try:
                result = self.extractor.finish(located, image_to_depth(depth))
                message = result.status
            except ValueError as exc:
                message = f'camera/depth/image_raw: {exc}'
        elapsed_ms = (elapsed + time.perf_counter() - start) * 1e3
        ok = result is not None and result.ok
        stamp = image.header.stamp
        if ok:
            self.pub_features.publish(features_message(result.features, result.depths, stamp))
        else:
            self.get_logger().warning(f'no features at t = {stamp.sec}.{stamp.nanosec:09d}: {message}',
                                      throttle_duration_sec=2.0)
        level = DiagnosticStatus.OK if ok else DiagnosticStatus.WARN
        self.pub_status.publish(status_message(
            self.NAME, level, message, stamp,
            {'blob_count': result.blob_count if result else 0, 'extraction_ms': f'{elapsed_ms:.3f}',
             'unpaired_dropped': self.unpaired_dropped, 'refused': self.refused}, hardware_id='camera'))


def main(args=None):
    """Entry point of the feature_extractor executable."""
    return run_node(FeatureExtractorNode, args)


if __name__ == '__main__':
    sys.exit(main())
