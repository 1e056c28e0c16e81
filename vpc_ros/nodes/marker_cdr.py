"""An obstacles MarkerArray read from its serialized (CDR) bytes, without forming the message.

rclpy turns each of a MarkerArray's markers into a Python object with some thirty fields:
about 0.15 ms a marker, so an obstacles message with thousands of circles (a scan-based
sensor in a cluttered room) would hold the controller's only thread for half a second.
The controller subscribes to the serialized message instead and reads the few fields it
uses here (stamp, frame, type, action, position, scale of each marker), skipping the
others (strings, points, colours, texture, mesh) by their lengths.

Layout: visualization_msgs/Marker of ROS 2 Jazzy in XCDR1 (the 4-byte encapsulation
header, then every primitive aligned to its size from the end of that header), little or
big endian as the header says.
"""

import struct

import numpy as np

ADD, DELETEALL, CYLINDER = 0, 3, 3         # visualization_msgs/Marker constants


class MarkerFields:
    """The fields of every marker that the obstacles need, in order (lists and arrays of the count).

    stamps: (sec, nanosec) pairs; frames: frame_id strings; types, actions: int arrays;
    x, y: pose.position (m); scale_x, scale_y (m).
    """

    def __init__(self):
        self.stamps, self.frames, self.types, self.actions = [], [], [], []
        self.x, self.y, self.scale_x, self.scale_y = [], [], [], []


def read_markers(raw):
    """MarkerFields of a serialized visualization_msgs/MarkerArray; ValueError (one line) if malformed."""
    data = bytes(raw)
    if len(data) < 8 or data[0] != 0 or data[1] not in (0, 1):
        raise ValueError('not a CDR-encoded message (bad encapsulation header)')
    end = '<' if data[1] == 1 else '>'
    u32, i32x3 = struct.Struct(end + 'I'), struct.Struct(end + 'iii')
    stamp, f64x3 = struct.Struct(end + 'iI'), struct.Struct(end + 'ddd')
    size = len(data)
    out = MarkerFields()
    try:
        pos = 4

        def count(pos):                          # a uint32 length at pos (aligned): (value, next pos)
            pos += -(pos - 4) % 4
            return u32.unpack_from(data, pos)[0], pos + 4

        def skip_string(pos):
            length, pos = count(pos)
            return pos + length

        def skip_sequence(pos, item, align):
            n, pos = count(pos)
            if n:
                pos += -(pos - 4) % align
            pos += n * item
            if pos > size:
                raise ValueError('a sequence runs past the end')
            return pos

        markers, pos = count(pos)
        if markers > size:
            raise ValueError(f'{markers} markers in {size} bytes')
        for _ in range(markers):
            pos += -(pos - 4) % 4
            out.stamps.append(stamp.unpack_from(data, pos))
            length, pos = count(pos + 8)
            if pos + length > size or length == 0:
                raise ValueError('a frame_id runs past the end')
            out.frames.append(data[pos:pos + length - 1].decode('utf-8', 'replace'))
            pos = skip_string(pos + length)                  # ns
            pos += -(pos - 4) % 4
            _, kind, action = i32x3.unpack_from(data, pos)
            out.types.append(kind)
            out.actions.append(action)
            pos += 12
            pos += -(pos - 4) % 8
            x, y, _ = f64x3.unpack_from(data, pos)           # pose.position
            sx, sy, _ = f64x3.unpack_from(data, pos + 56)    # scale, after the orientation (4 doubles)
            out.x.append(x)
            out.y.append(y)
            out.scale_x.append(sx)
            out.scale_y.append(sy)
            pos += 80                                        # position, orientation, scale
            pos += 16 + 8 + 1                                # color (4 floats), lifetime, frame_locked
            pos = skip_sequence(pos, 24, 8)                  # points
            pos = skip_sequence(pos, 16, 4)                  # colors
            pos = skip_string(pos)                           # texture_resource
            pos = skip_string(pos + -(pos - 4) % 4 + 8)      # texture: stamp, frame_id
            pos = skip_string(pos)                           # texture.format
            pos = skip_sequence(pos, 1, 1)                   # texture.data
            pos = skip_sequence(pos, 8, 4)                   # uv_coordinates
            pos = skip_string(skip_string(pos))              # text, mesh_resource
            pos = skip_string(pos)                           # mesh_file.filename
            pos = skip_sequence(pos, 1, 1) + 1               # mesh_file.data, mesh_use_embedded_materials
            if pos > size:
                raise ValueError('a marker runs past the end')
    except struct.error:
        raise ValueError('truncated message') from None
    return out


def obstacles_from_serialized(raw, base_frame):
    """(stamp ns, circles (No, 3) [x, y, r] m) of a serialized obstacles MarkerArray.

    The checks and the one-line ValueErrors of obstacle_sensor.obstacles_from_message:
    at least one marker, every marker stamped alike in ``base_frame``, ADD markers
    CYLINDERs with scale.x == scale.y (the diameter); circles of the ADD markers.
    """
    fields = read_markers(raw)
    if not fields.frames:
        raise ValueError('no markers (an empty set is a lone DELETEALL marker)')
    stamps = np.array(fields.stamps, dtype=np.int64).reshape(-1, 2)
    keys = stamps[:, 0] * 1_000_000_000 + stamps[:, 1]
    types, actions = np.array(fields.types), np.array(fields.actions)
    scale_x, scale_y = np.array(fields.scale_x), np.array(fields.scale_y)
    add = actions == ADD
    problems = [
        (keys != keys[0], lambda i: 'markers with different stamps'),
        (np.array([f != base_frame for f in fields.frames]),
         lambda i: f"marker in frame {fields.frames[i]!r}, expected '{base_frame}'"),
        (add & (types != CYLINDER), lambda i: f'marker type {types[i]}, expected CYLINDER ({CYLINDER})'),
        (add & np.isfinite(scale_x) & (scale_x != scale_y),
         lambda i: f'cylinder scale.x {scale_x[i]} != scale.y {scale_y[i]} (not a circle)'),
    ]
    first = [(int(np.argmax(bad)), order, why) for order, (bad, why) in enumerate(problems) if bad.any()]
    if first:                                # the first marker with a problem, as the loop would find it
        i, _, why = min(first)
        raise ValueError(why(i))
    circles = np.column_stack((np.array(fields.x)[add], np.array(fields.y)[add], scale_x[add] / 2.0))
    return int(keys[0]), circles.reshape(-1, 3)
