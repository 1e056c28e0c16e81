"""QoS of the camera and feature streams, and of the simulator's /clock (CLOCK).

Subscribers choose their reliability with a parameter of their own
(`controller.feature_qos`, `feature_extractor.image_qos`, see named_qos):
``sensor`` is the sensor data QoS (best effort), as ROS users expect for
images and as a real robot's image pipeline publishes; a best-effort
subscriber matches a best-effort and a reliable publisher alike, so it is the
default.  ``reliable`` (depth 10) loses no message from a reliable publisher
but matches no best-effort one (reported as an incompatible QoS).

The simulator's own publishers follow `simulator.mode` (stream_qos): real
time, sensor data QoS (a late image is worth less than the next one);
lockstep, reliable, so that no step is lost and the run is deterministic (the
lockstep bring-up, vpc_demo, sets the subscribers to ``reliable`` too).
Large images need a DDS transport that carries them whole:
config/fastdds_shm.xml (shared memory with a 256 MiB segment) for Fast DDS,
which vpc_demo and the benchmarks use; with Fast DDS's default 512 KiB
segment most 1.2 MB depth images were lost.
"""

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
# the simulator's /clock: a subscriber that matches late (a node or tool started after the
# simulator, one whose discovery lagged) still gets the current step's time, and up to the
# last 10 steps', at once instead of at the next step; volatile subscribers match it too
CLOCK = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                   durability=DurabilityPolicy.TRANSIENT_LOCAL)
NAMED = {'sensor': qos_profile_sensor_data, 'reliable': RELIABLE}


def stream_qos(params):
    """QoS of the simulator's images, camera_info and feature messages under simulator.mode."""
    return RELIABLE if params['simulator.mode'] == 'lockstep' else qos_profile_sensor_data


def named_qos(name):
    """QoS profile of a `*_qos` parameter value: 'sensor' (best effort) or 'reliable'."""
    return NAMED[name]
