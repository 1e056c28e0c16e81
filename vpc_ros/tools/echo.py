"""vpc_echo: print the messages of a topic as YAML, like `ros2 topic echo`.

    vpc_echo TOPIC [--once] [--count N] [--type pkg/msg/Type] [--qos sensor|reliable]
             [--wait SEC] [--no-arr] [--ros-args ...]

The type is taken from the graph (waiting up to --wait seconds for the topic to
appear) unless --type gives it.  QoS: "sensor" (best effort, depth 5), "reliable"
(depth 10), or by default one that matches every publisher (best effort if any
publisher is, or if none is known yet).  Each message is printed as YAML (numbers as they are, arrays of
numbers on one line, byte arrays longer than 16 and other arrays longer than 128
as ``'<sequence type: uint8, length: N>'``), followed by ``---``.  Exit 0, or 2
when the topic is unknown after the wait or the type is not installed.
"""

import argparse
import math
import os
import re
import sys
import time

import yaml

BYTE_TYPES = ('uint8', 'int8', 'byte', 'octet', 'char')
MAX_BYTES, MAX_ITEMS = 16, 128


def _array_kind(field_type):
    """('sequence' or 'array', element type, text) for an array field type, else None."""
    m = re.fullmatch(r'sequence<([^,>]+)(?:, *\d+)?>', field_type)
    if m:
        return 'sequence', m.group(1), None
    m = re.fullmatch(r'(.+)\[(\d+)\]', field_type)
    return ('array', m.group(1), field_type) if m else None


def scalar(value):
    """One value as a YAML scalar."""
    if isinstance(value, bool) or type(value).__name__ == 'bool_':
        return 'true' if value else 'false'
    if isinstance(value, bytes):
        return str(int.from_bytes(value, 'little'))
    if isinstance(value, str):
        text = yaml.safe_dump(value, width=math.inf, allow_unicode=True)
        return text.removesuffix('\n').removesuffix('\n...').strip()
    if isinstance(value, float) or type(value).__name__.startswith('float'):
        value = float(value)
        if math.isnan(value):
            return '.nan'
        return ('.inf' if value > 0 else '-.inf') if math.isinf(value) else repr(value)
    return str(int(value)) if hasattr(value, '__index__') else str(value)


def to_yaml(msg, indent=0, no_arr=False):
    """Lines of a ROS message as block YAML, ``indent`` levels of two spaces deep."""
    pad, lines = '  ' * indent, []
    for name, field_type in msg.get_fields_and_field_types().items():
        value = getattr(msg, name)
        array = _array_kind(field_type)
        if array is None and hasattr(value, 'get_fields_and_field_types'):
            sub = to_yaml(value, indent + 1, no_arr)
            lines += [f'{pad}{name}:', *sub] if sub else [f'{pad}{name}: {{}}']
        elif array is None:
            lines.append(f'{pad}{name}: {scalar(value)}')
        elif len(value) and hasattr(value[0], 'get_fields_and_field_types'):
            lines.append(f'{pad}{name}:')
            for item in value:
                sub = to_yaml(item, indent + 1, no_arr) or [f'{pad}  {{}}']
                lines += [f'{pad}- {sub[0].lstrip()}', *sub[1:]]
        elif no_arr or len(value) > (MAX_BYTES if array[1] in BYTE_TYPES else MAX_ITEMS):
            what = (f'sequence type: {array[1]}, length: {len(value)}' if array[0] == 'sequence'
                    else f'array type: {array[2]}')
            lines.append(f"{pad}{name}: '<{what}>'")
        else:
            lines.append(f'{pad}{name}: [{", ".join(scalar(v) for v in value)}]')
    return lines


def parse_args(argv):
    """Command line of vpc_echo (ROS arguments removed)."""
    parser = argparse.ArgumentParser(prog='vpc_echo', description=__doc__.split('\n\n')[0])
    parser.add_argument('topic', help='topic name (resolved in the node namespace)')
    parser.add_argument('--once', action='store_true', help='print one message and exit')
    parser.add_argument('--count', type=int, help='print N messages and exit')
    parser.add_argument('--type', help='message type pkg/msg/Type (default: from the graph)')
    parser.add_argument('--qos', choices=('sensor', 'reliable'), help='QoS (default: match the publishers)')
    parser.add_argument('--wait', type=float, default=5.0, help='seconds to wait for the topic (default 5)')
    parser.add_argument('--no-arr', action='store_true', help='abbreviate every array')
    return parser.parse_args(argv)


def _find_type(node, topic, wait):
    deadline = time.monotonic() + wait
    while True:
        types = dict(node.get_topic_names_and_types()).get(topic)
        if types:
            return types[0]
        if time.monotonic() >= deadline:
            return None
        time.sleep(0.05)


def _qos(choice, node, topic):
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    from vpc_ros.tools.bag_recorder import publisher_profiles, subscription_qos

    if choice == 'sensor':
        return qos_profile_sensor_data
    if choice == 'reliable':
        return QoSProfile(depth=10)
    profiles = publisher_profiles(node, topic)
    if not profiles:                          # none yet: best effort matches any publisher
        return QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    return subscription_qos(profiles, depth=10)


def main(args=None):
    """Entry point of vpc_echo; ``args`` without the program name; returns the exit code."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.node import Node
    from rclpy.utilities import remove_ros_args

    from vpc_ros.nodes.node_main import SigintWhileSpinning, await_signal_shutdown
    from vpc_ros.tools.bag_recorder import message_class

    argv = ['vpc_echo', *(sys.argv[1:] if args is None else args)]
    opts = parse_args(remove_ros_args(argv)[1:])
    limit = 1 if opts.once else opts.count
    sigint = SigintWhileSpinning()
    rclpy.init(args=argv)
    node = Node(f'vpc_echo_{os.getpid()}')
    try:
        topic = node.resolve_topic_name(opts.topic)
        type_name = opts.type or _find_type(node, topic, opts.wait)
        if type_name is None:
            print(f'vpc_echo: error: topic {topic} not found within {opts.wait:g} s '
                  f'(give --type to wait for it)', file=sys.stderr)
            return 2
        try:
            msg_class = message_class(type_name)
        except ValueError as exc:
            print(f'vpc_echo: error: {exc}', file=sys.stderr)
            return 2
        received = []

        def show(msg):
            if limit is None or len(received) < limit:
                received.append(1)
                sys.stdout.write('\n'.join([*to_yaml(msg, no_arr=opts.no_arr), '---']) + '\n')
                sys.stdout.flush()

        node.create_subscription(msg_class, topic, show, _qos(opts.qos, node, topic))
        sigint.spinning = True
        while rclpy.ok() and (limit is None or len(received) < limit):
            rclpy.spin_once(node, timeout_sec=0.1)
        return 0
    except KeyboardInterrupt:       # SIGINT while not spinning: rclpy's handler shuts down too
        await_signal_shutdown()
        return 0
    except ExternalShutdownException:
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        sigint.restore()


if __name__ == '__main__':
    sys.exit(main())
