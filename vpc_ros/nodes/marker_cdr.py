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


FAST_TRIES = 3      # markers after which a run of alike markers is looked for (read_markers)


def read_markers(raw):
    """MarkerFields of a serialized visualization_msgs/MarkerArray; ValueError (one line) if malformed.

    Each marker is walked field by field, unless the markers from one on are alike (a publisher
    writing every obstacle the same way): when a marker's size is a multiple of 8 bytes (so that
    the alignment repeats) and every following marker of that size has the same length fields
    and frame_id bytes, the rest are read at once as rows of that size (numpy).
    """
    reader = _MarkerReader(raw)
    try:
        markers, pos = reader.count(4)
        if markers > reader.size:
            raise ValueError(f'{markers} markers in {reader.size} bytes')
        for i in range(markers):
            pos += -(pos - 4) % 4
            first = pos
            pos, at = reader.walk(pos)
            rest = markers - i - 1
            if i < FAST_TRIES and rest > 1 and reader.alike(first, pos + -(pos - 4) % 4 - first, rest, at):
                break
    except struct.error:
        raise ValueError('truncated message') from None
    return reader.out


class _MarkerReader:
    """The bytes of one serialized MarkerArray and the MarkerFields read from them so far (``out``)."""

    def __init__(self, raw):
        data = bytes(raw)
        if len(data) < 8 or data[0] != 0 or data[1] not in (0, 1):
            raise ValueError('not a CDR-encoded message (bad encapsulation header)')
        self.end = end = '<' if data[1] == 1 else '>'
        self.u32, self.i32x3 = struct.Struct(end + 'I'), struct.Struct(end + 'iii')
        self.stamp, self.f64x3 = struct.Struct(end + 'iI'), struct.Struct(end + 'ddd')
        self.size = len(data)
        self.data = data + bytes(8)              # room for the padding the last marker does not have
        self.out = MarkerFields()
        self.layout = []                         # the current marker's (offset, length) of its length fields

    def count(self, pos):
        """A uint32 length at pos (aligned): (value, next pos)."""
        pos += -(pos - 4) % 4
        self.layout.append((pos, 4))
        return self.u32.unpack_from(self.data, pos)[0], pos + 4

    def skip_string(self, pos):
        length, pos = self.count(pos)
        return pos + length

    def skip_sequence(self, pos, item, align):
        n, pos = self.count(pos)
        if n:
            pos += -(pos - 4) % align
        pos += n * item
        if pos > self.size:
            raise ValueError('a sequence runs past the end')
        return pos

    def walk(self, pos):
        """Read the marker at pos (aligned to 4); returns its end and the offsets of its fields."""
        data, out = self.data, self.out
        self.layout.clear()
        at = {'stamp': pos}
        out.stamps.append(self.stamp.unpack_from(data, pos))
        length, pos = self.count(pos + 8)
        if pos + length > self.size or length == 0:
            raise ValueError('a frame_id runs past the end')
        self.layout.append((pos, length))
        out.frames.append(data[pos:pos + length - 1].decode('utf-8', 'replace'))
        pos = self.skip_string(pos + length)             # ns
        pos += -(pos - 4) % 4
        at['kind'] = pos
        _, kind, action = self.i32x3.unpack_from(data, pos)
        out.types.append(kind)
        out.actions.append(action)
        pos += 12
        pos += -(pos - 4) % 8
        at['position'] = pos
        x, y, _ = self.f64x3.unpack_from(data, pos)      # pose.position
        sx, sy, _ = self.f64x3.unpack_from(data, pos + 56)   # scale, after the orientation (4 doubles)
        out.x.append(x)
        out.y.append(y)
        out.scale_x.append(sx)
        out.scale_y.append(sy)
        pos += 80                                        # position, orientation, scale
        pos += 16 + 8 + 1                                # color (4 floats), lifetime, frame_locked
        pos = self.skip_sequence(pos, 24, 8)             # points
        pos = self.skip_sequence(pos, 16, 4)             # colors
        pos = self.skip_string(pos)                      # texture_resource
        pos = self.skip_string(pos + -(pos - 4) % 4 + 8)     # texture: stamp, frame_id
        pos = self.skip_string(pos)                      # texture.format
        pos = self.skip_sequence(pos, 1, 1)              # texture.data
        pos = self.skip_sequence(pos, 8, 4)              # uv_coordinates
        pos = self.skip_string(self.skip_string(pos))    # text, mesh_resource
        pos = self.skip_string(pos)                      # mesh_file.filename
        pos = self.skip_sequence(pos, 1, 1) + 1          # mesh_file.data, mesh_use_embedded_materials
        if pos > self.size:
            raise ValueError('a marker runs past the end')
        return pos, at

    def alike(self, first, width, rows, at):
        """Read ``rows`` markers of ``width`` bytes from ``first`` if they match the one walked there."""
        if width % 8 or first + (rows + 1) * width > self.size + 3:    # the last marker ends unpadded
            return False
        block = np.frombuffer(self.data, np.uint8, (rows + 1) * width, first).reshape(rows + 1, width)
        fixed = np.concatenate([np.arange(o - first, o - first + n) for o, n in self.layout])
        if not np.array_equal(block[1:, fixed], np.broadcast_to(block[0, fixed], (rows, fixed.size))):
            return False

        def column(offset, dtype, n=1):
            values = block[1:, offset - first:offset - first + n * dtype.itemsize].copy()
            return values.view(dtype).reshape(rows, n)

        out = self.out
        s32, f64 = np.dtype(np.int32).newbyteorder(self.end), np.dtype(np.float64).newbyteorder(self.end)
        secs = column(at['stamp'], s32, 2)
        out.stamps += list(zip(secs[:, 0].tolist(), (secs[:, 1].astype(np.int64) % 2**32).tolist()))
        kinds = column(at['kind'], s32, 3)
        out.types += kinds[:, 1].tolist()
        out.actions += kinds[:, 2].tolist()
        pose, scale = column(at['position'], f64, 3), column(at['position'] + 56, f64, 3)
        out.x += pose[:, 0].tolist()
        out.y += pose[:, 1].tolist()
        out.scale_x += scale[:, 0].tolist()
        out.scale_y += scale[:, 1].tolist()
        out.frames += out.frames[-1:] * rows
        return True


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
