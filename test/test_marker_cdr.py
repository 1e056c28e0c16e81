"""The obstacles MarkerArray read from its CDR bytes equals the one read from the message rclpy forms."""

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point
from rclpy.serialization import serialize_message
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray, UVCoordinate

from vpc_ros.nodes.marker_cdr import obstacles_from_serialized, read_markers
from vpc_ros.nodes.messages import BASE_FRAME
from vpc_ros.nodes.obstacle_sensor import obstacles_from_message, obstacles_message


def decorated(rng, stamp):
    """A CYLINDER marker with every variable-length field filled at random lengths (alignment)."""
    m = Marker(type=Marker.CYLINDER, action=Marker.ADD, id=int(rng.integers(100)))
    m.header.stamp, m.header.frame_id = stamp, BASE_FRAME
    m.ns = 'n' * int(rng.integers(0, 7))
    m.pose.position.x, m.pose.position.y = float(rng.normal()), float(rng.normal())
    m.pose.orientation.w = float(rng.normal())
    m.scale.x = m.scale.y = float(rng.uniform(0.1, 1.0))
    m.scale.z = float(rng.normal())
    m.frame_locked = bool(rng.integers(2))
    m.points = [Point(x=float(v)) for v in rng.normal(size=int(rng.integers(0, 3)))]
    m.colors = [ColorRGBA(r=float(v)) for v in rng.uniform(size=int(rng.integers(0, 3)))]
    m.texture_resource = 't' * int(rng.integers(0, 5))
    m.texture.header.frame_id = 'c' * int(rng.integers(0, 5))
    m.texture.format = 'png'[:int(rng.integers(0, 4))]
    m.texture.data = [int(v) for v in rng.integers(0, 255, int(rng.integers(0, 6)))]
    m.uv_coordinates = [UVCoordinate(u=0.5, v=0.25)] * int(rng.integers(0, 3))
    m.text = 'x' * int(rng.integers(0, 6))
    m.mesh_resource = 'm' * int(rng.integers(0, 3))
    m.mesh_file.filename = 'f' * int(rng.integers(0, 4))
    m.mesh_file.data = [1] * int(rng.integers(0, 5))
    m.mesh_use_embedded_materials = bool(rng.integers(2))
    return m


@pytest.mark.parametrize('seed', range(6))
def test_the_circles_and_stamp_equal_the_formed_message(seed):
    """Markers as obstacles_message writes them, mixed with markers whose every other field is
    filled: the same stamp and circles as obstacles_from_message, bit for bit."""
    rng = np.random.default_rng(seed)
    stamp = Time(sec=int(rng.integers(0, 1000)), nanosec=int(rng.integers(0, 10**9)))
    circles = np.column_stack((rng.normal(size=30), rng.normal(size=30), rng.uniform(0.05, 0.5, 30)))
    msg = obstacles_message(circles, range(30), stamp)
    for _ in range(10):
        msg.markers.insert(int(rng.integers(1, len(msg.markers))), decorated(rng, stamp))
    key, got = obstacles_from_serialized(serialize_message(msg), BASE_FRAME)
    want_key, want = obstacles_from_message(msg)
    assert key == want_key
    np.testing.assert_array_equal(got, want)
    assert len(read_markers(serialize_message(msg)).frames) == 41


def broken(kind):
    msg = obstacles_message([[1.0, 0.0, 0.2], [2.0, 1.0, 0.3]], (0, 1), Time(sec=3))
    if kind == 'empty':
        msg = MarkerArray()
    elif kind == 'stamp':
        msg.markers[2].header.stamp = Time(sec=4)
    elif kind == 'frame':
        msg.markers[1].header.frame_id = 'odom'
    elif kind == 'type':
        msg.markers[2].type = Marker.SPHERE
    elif kind == 'scale':
        msg.markers[1].scale.y = 0.1
    elif kind == 'two':            # the first marker with a problem is named, as the loop does
        msg.markers[2].header.frame_id = 'map'
        msg.markers[1].type = Marker.CUBE
    return msg


@pytest.mark.parametrize('kind', ('empty', 'stamp', 'frame', 'type', 'scale', 'two'))
def test_a_bad_message_is_refused_in_the_same_words(kind):
    msg = broken(kind)
    with pytest.raises(ValueError) as formed:
        obstacles_from_message(msg)
    with pytest.raises(ValueError) as serialized:
        obstacles_from_serialized(serialize_message(msg), BASE_FRAME)
    assert str(serialized.value) == str(formed.value)


def test_truncated_or_foreign_bytes_are_refused_in_one_line():
    raw = serialize_message(obstacles_message([[1.0, 0.0, 0.2]] * 3, (0, 1, 2), Time(sec=1)))
    for bad in (raw[:len(raw) // 2], raw[:10], b'\x07\x07\x00\x00' + raw[4:], b''):
        with pytest.raises(ValueError) as err:
            obstacles_from_serialized(bad, BASE_FRAME)
        assert '\n' not in str(err.value) and str(err.value)


@pytest.mark.parametrize('late', (None, 'ns', 'frame', 'points', 'values'))
def test_a_run_of_alike_markers_reads_as_marker_by_marker(late, monkeypatch):
    """The rows read at once (markers alike from one on) equal the walk of every marker
    (FAST_TRIES = 0), also when a late marker differs in a length field or a frame (the run is
    then not taken, or that marker is refused as the walk refuses it)."""
    import vpc_ros.nodes.marker_cdr as marker_cdr
    rng = np.random.default_rng(9)
    circles = np.column_stack((rng.normal(size=200), rng.normal(size=200), rng.uniform(0.05, 0.5, 200)))
    msg = obstacles_message(circles, range(200), Time(sec=7, nanosec=123))
    m = msg.markers[150]
    if late == 'ns':
        m.ns = 'other obstacles'
    elif late == 'frame':
        m.header.frame_id = 'base_lonk'          # same length, other bytes
    elif late == 'points':
        m.points = [Point(x=1.0)]
    elif late == 'values':
        m.type, m.scale.y = Marker.CUBE, 0.01
    raw = serialize_message(msg)

    def read():
        try:
            return obstacles_from_serialized(raw, BASE_FRAME)
        except ValueError as exc:
            return str(exc)

    fast = read()
    monkeypatch.setattr(marker_cdr, 'FAST_TRIES', 0)
    walked = read()
    if isinstance(walked, str):
        assert fast == walked and late in ('frame', 'values')
    else:
        assert fast[0] == walked[0] == 7 * 10**9 + 123
        np.testing.assert_array_equal(fast[1], walked[1])
        np.testing.assert_array_equal(walked[1], obstacles_from_message(msg)[1])
