"""QoS of the camera and feature streams.

Real time: sensor data QoS (best effort), as ROS users expect for images; a
late image is worth less than the next one.  Large images need a DDS transport
that carries them whole: config/fastdds_shm.xml (shared memory with a 16 MiB
segment) for Fast DDS, which vpc_demo and the benchmarks use; with Fast DDS's
default 512 KiB segment most 1.2 MB depth images were lost.  Lockstep
(`simulator.mode: lockstep`): reliable, depth 10, so that no step is lost and
the run is deterministic; a best-effort subscriber still matches a reliable
publisher, so tools with sensor QoS can listen in either mode.
"""

from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


def stream_qos(params):
    """QoS for images, camera_info and feature messages under the scenario's simulator.mode."""
    return RELIABLE if params['simulator.mode'] == 'lockstep' else qos_profile_sensor_data
