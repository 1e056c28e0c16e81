"""Record ROS 2 topics into a rosbag2 bag that ``ros2 bag info`` and ``ros2 bag play`` accept.

:class:`BagRecorder` subscribes to every topic of the graph (polled, so late topics
join) or to a given list, with raw (serialized) subscriptions, and writes the CDR
bytes unchanged with rosbags, under the exact ROS type names, the Jazzy message
definitions and the publishers' offered QoS.  The timestamp of a message is its
receive time on the node clock (ns; simulated time when the node uses sim time).

Storage: MCAP, Jazzy's default.  One self-describing, indexed file (the message
definitions travel inside it), written sequentially in chunks (cheap per message,
no database transactions), which `ros2 bag`, rosbags and MCAP viewers all read.
``storage='sqlite3'`` writes the older default instead (one database file).

QoS, as `ros2 bag record` chooses it: reliable when every publisher is reliable,
best effort as soon as one is not (a reliable reader would not match it);
transient local when every publisher is; depth ``depth`` (1000: the backlog a
recorder that stalled takes from its readers while it catches up, config/fastdds_shm.xml
says how much DDS keeps for it meanwhile).  A best-effort publisher
joining a reliable subscription makes the recorder subscribe again, best effort.
"""

import importlib
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
BAG_VERSION = 9            # rosbag2 metadata version written by Jazzy


def message_class(type_name):
    """The rclpy message class of ``pkg/msg/Type`` (or ``pkg/Type``); ValueError if unknown."""
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f'{type_name!r} is not a message type (pkg/msg/Type)')
    try:
        return getattr(importlib.import_module('.'.join(parts[:2])), parts[2])
    except (ImportError, AttributeError):
        raise ValueError(f'message type {type_name} is not installed') from None


def full_type_name(type_name):
    """``pkg/Type`` or ``pkg/msg/Type`` to ``pkg/msg/Type``."""
    parts = type_name.split('/')
    return '/'.join([parts[0], 'msg', parts[1]]) if len(parts) == 2 else type_name


def subscription_qos(publisher_profiles, depth=1000):
    """QoS of a reader that matches every one of the publishers' profiles (rclpy QoSProfile)."""
    profiles = list(publisher_profiles)
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in profiles)
    latched = bool(profiles) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def publisher_profiles(node, topic):
    """QoS profiles of the publishers of ``topic`` seen in the graph."""
    return [info.qos_profile for info in node.get_publishers_info_by_topic(topic)]


def _time(duration):
    sec, nsec = divmod(int(duration.nanoseconds), 10**9)
    return QosTime(sec, nsec)


def bag_qos(profile):
    """An rclpy QoSProfile as the rosbags Qos stored in the bag's offered_qos_profiles."""
    return Qos(QosHistory(int(profile.history)), int(profile.depth), QosReliability(int(profile.reliability)),
               QosDurability(int(profile.durability)), _time(profile.deadline), _time(profile.lifespan),
               QosLiveliness(int(profile.liveliness)), _time(profile.liveliness_lease_duration),
               bool(profile.avoid_ros_namespace_conventions))


def _share_dirs():
    for prefix in (*os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep), sys.prefix):
        if prefix:
            yield Path(prefix) / 'share'


def _used_types(fields):
    """Type names of the message fields of a rosbags field list."""
    for _, (kind, detail) in fields:
        if kind.name in ('SEQUENCE', 'ARRAY'):
            kind, detail = detail[0]
        if kind.name == 'NAME':
            yield detail


def add_installed_type(typestore, type_name):
    """Register ``pkg/msg/Type`` and the types it uses from installed .msg files; False if one is absent."""
    pending, found = [full_type_name(type_name)], {}
    while pending:
        name = pending.pop()
        if name in typestore.types or name in found:
            continue
        pkg, _, base = name.split('/')
        path = next((d / pkg / 'msg' / f'{base}.msg' for d in _share_dirs()
                     if (d / pkg / 'msg' / f'{base}.msg').is_file()), None)
        if path is None:
            return False
        parsed = get_types_from_msg(path.read_text(encoding='utf-8'), name)
        found.update(parsed)
        pending.extend(t for _, fields in parsed.values() for t in _used_types(fields))
    typestore.register(found)
    return True


class BagRecorder:
    """Record topics of ``node``'s graph into the rosbag2 folder ``out_dir`` (must not exist).

    topics: names to record (relative names are resolved by the node), or None for
    every topic; exclude: names never recorded; declared: {topic: (type name, rclpy
    QoSProfile)} subscribed at once, before any publisher exists, so that nothing a
    late-starting publisher sends is missed.  Spin the node in any executor
    (MultiThreadedExecutor included): the callbacks share one mutually exclusive
    group, so each topic is written in the order received, and only one thread of
    the recorder's own touches the bag (the sqlite3 storage requires it; the
    executor never waits on the disk).  :attr:`counts` gives the messages written
    per topic; :meth:`close` stops, writes what is queued and flushes the bag.
    """

    def __init__(self, node, out_dir, topics=None, exclude=(), storage='mcap', poll_period=0.25,
                 depth=1000, declared=None):
        if storage not in STORAGES:
            raise ValueError(f'storage must be one of {", ".join(STORAGES)}; got {storage!r}')
        self._node = node
        self._wanted = None if topics is None else {node.resolve_topic_name(t) for t in topics}
        self._exclude = {node.resolve_topic_name(t) for t in exclude}
        self._depth = depth
        self._typestore = get_typestore(Stores.ROS2_JAZZY)
        self._lock = threading.Lock()                # subscriptions, connections, order of writes
        self._count_lock = threading.Lock()
        self._io = ThreadPoolExecutor(max_workers=1, thread_name_prefix='bag_writer')
        self._writer = Writer(out_dir, version=BAG_VERSION, storage_plugin=STORAGES[storage])
        try:
            self._io.submit(self._writer.open).result()
        except BaseException:
            self._io.shutdown()
            raise
        self.path = Path(out_dir)
        self._connections, self._counts, self._subs, self._skipped = {}, {}, {}, set()
        self._last, self._classes = {}, {}              # topic: newest CDR bytes, message class
        self._open, self._error = True, None
        self._group = MutuallyExclusiveCallbackGroup()
        with self._lock:
            for topic, (type_name, qos) in (declared or {}).items():
                self._subscribe(node.resolve_topic_name(topic), full_type_name(type_name), [qos], None)
        self._discover()
        self._timer = node.create_timer(poll_period, self._discover, MutuallyExclusiveCallbackGroup(),
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    @property
    def counts(self):
        """{topic: messages written}."""
        with self._count_lock:
            return dict(self._counts)

    def matched_publishers(self, topic):
        """Publishers the recorder's subscription to ``topic`` is connected to (0 if none)."""
        with self._lock:
            sub = self._subs.get(self._node.resolve_topic_name(topic))
            return sub[0].get_publisher_count() if sub else 0

    def _discover(self):
        with self._lock:
            if not self._open:
                return
            for topic, types in self._node.get_topic_names_and_types():
                if topic in self._exclude or (self._wanted is not None and topic not in self._wanted):
                    continue
                profiles = publisher_profiles(self._node, topic)
                current = self._subs.get(topic)
                if not profiles or (current and (current[1] or all(
                        p.reliability == ReliabilityPolicy.RELIABLE for p in profiles))):
                    continue
                self._subscribe(topic, full_type_name(types[0]), profiles, current)

    def _subscribe(self, topic, type_name, profiles, current):
        if topic not in self._connections:
            try:
                msg_class = message_class(type_name)
                if type_name not in self._typestore.types and not add_installed_type(self._typestore,
                                                                                     type_name):
                    raise ValueError(f'no message definition for {type_name}')
            except ValueError as exc:
                if topic not in self._skipped:
                    self._skipped.add(topic)
                    self._node.get_logger().warning(f'not recording {topic}: {exc}')
                return
            self._connections[topic] = self._io.submit(
                self._writer.add_connection, topic, type_name, typestore=self._typestore,
                offered_qos_profiles=[bag_qos(p) for p in profiles]).result()
            with self._count_lock:
                self._counts[topic] = 0
        else:
            msg_class = message_class(type_name)
            self._node.destroy_subscription(current[0])
        qos = subscription_qos(profiles, self._depth)
        self._classes[topic] = msg_class
        sub = self._node.create_subscription(msg_class, topic, lambda data, t=topic: self._receive(t, data),
                                             qos, callback_group=self._group, raw=True)
        self._subs[topic] = (sub, qos.reliability == ReliabilityPolicy.BEST_EFFORT)

    def last_message(self, topic):
        """The newest message taken on ``topic`` (deserialized), or None."""
        topic = self._node.resolve_topic_name(topic)
        with self._lock:
            data, msg_class = self._last.get(topic), self._classes.get(topic)
        return None if data is None else deserialize_message(data, msg_class)

    def _receive(self, topic, data):
        with self._lock:                             # stamps and queue in one order
            if self._open:
                self._last[topic] = data
                self._io.submit(self._store, topic, self._node.get_clock().now().nanoseconds, data)

    def _store(self, topic, stamp, data):
        try:
            self._writer.write(self._connections[topic], stamp, data)
        except Exception as exc:                      # reported by close()
            self._error = self._error or exc
            return
        with self._count_lock:
            self._counts[topic] += 1

    def close(self):
        """Stop recording, write the queued messages, the index and metadata.yaml; idempotent."""
        with self._lock:
            if not self._open:
                return
            self._open = False
            self._node.destroy_timer(self._timer)
            for sub, _ in self._subs.values():
                self._node.destroy_subscription(sub)
            self._subs.clear()
        self._io.submit(self._writer.close).result()
        self._io.shutdown()
        if self._error is not None:
            raise RuntimeError(f'bag {self.path}: a message could not be written: {self._error}')

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
