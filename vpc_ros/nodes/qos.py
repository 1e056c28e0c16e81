"""QoS of the camera and feature streams.

Lockstep (`simulator.mode: lockstep`): reliable, depth 10, so that no step is
lost and the run is deterministic.  Real time: reliable, keep last 1: only the
newest image counts, but it must arrive whole.  With best effort (the usual
sensor data QoS) Fast DDS lost most 640 x 480 32FC1 depth images (1.2 MB, in
fragments) in our pipeline benchmark, and the controller then stopped on stale
features.  A best-effort subscriber still matches a reliable publisher, so
tools with sensor QoS (`vpc_echo --qos sensor`, rviz) can listen in either mode.
"""

from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
NEWEST = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE)


def stream_qos(params):
    """QoS for images, camera_info and feature messages under the scenario's simulator.mode."""
    return RELIABLE if params['simulator.mode'] == 'lockstep' else NEWEST
