"""QoS of the camera and feature streams, and of the simulator's /clock (CLOCK).

Real time: sensor data QoS (best effort), as ROS users expect for images; a
late image is worth less than the next one.  Large images need a DDS transport
that carries them whole: config/fastdds_shm.xml (shared memory with a 16 MiB
segment) for Fast DDS, which vpc_demo and the benchmarks use; with Fast DDS's
default 512 KiB segment most 1.2 MB depth images were lost.  Lockstep
(`simulator.mode: lockstep`): reliable, depth 10, so that no step is lost and
the run is deterministic; a best-effort subscriber still matches a reliable
publisher, so tools with sensor QoS can listen in either mode.
"""

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
# the simulator's /clock: a subscriber that matches late (a node or tool started after the
# simulator, one whose discovery lagged) still gets the current step's time, and up to the
# last 10 steps', at once instead of at the next step; volatile subscribers match it too
CLOCK = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.TRANSIENT_LOCAL)


def stream_qos(params):
    """QoS for images, camera_info and feature messages under the scenario's simulator.mode."""
    return RELIABLE if params['simulator.mode'] == 'lockstep' else qos_profile_sensor_data
