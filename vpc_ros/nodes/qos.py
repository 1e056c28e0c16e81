"""QoS of the camera and feature streams.

Real time: sensor data QoS (best effort), as ROS users expect for images.
Lockstep (`simulator.mode: lockstep`): reliable, depth 10, so that no step is
lost and the run is deterministic; a best-effort subscriber still matches a
reliable publisher, so tools with sensor QoS can listen in either mode.
"""

from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def stream_qos(params):
    """QoS for images, camera_info and feature messages under the scenario's simulator.mode."""
    return RELIABLE if params['simulator.mode'] == 'lockstep' else qos_profile_sensor_data
