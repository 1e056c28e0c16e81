"""fault_injector: a faulty link between the feature extractor and the controller, for tests.

Subscribes ``features/raw`` and republishes on ``features`` (geometry_msgs/PoseArray,
docs/interface.md's mapping, with the feature stream's QoS of
``feature_extractor.image_qos``, which it is part of; remap either with ``-r``), through
vpc_ros.core.faults.FaultInjector configured by the ``fault_injector.*``
parameters: a delay of whole steps, drops, Gaussian pixel and depth noise, NaN
features and short (one point less) messages at given steps.  Step k of a
message is its stamp / ``sampling_time``; what it delivers keeps the stamp and
frame of the message.  For every message received it publishes
``fault_injector/status`` (diagnostic_msgs/DiagnosticArray, reliable, stamp of
the message): level OK when passed unchanged, WARN when a fault was injected,
message the faults ('delayed', 'dropped', 'noisy', 'nan', 'short', comma
separated) or 'ok', values stamp (s), step, source_step (the step whose features
were delivered), faults and the running counts.
"""

import sys

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseArray

from vpc_ros.core.faults import FaultInjector, FaultSettings
from vpc_ros.nodes.lean_node import LeanNode
from vpc_ros.nodes.messages import features_from_message, features_message, status_message, to_seconds
from vpc_ros.nodes.node_main import run_node
from vpc_ros.nodes.parameters import declare_scenario
from vpc_ros.nodes.qos import named_qos


class FaultInjectorNode(LeanNode):
    """Wires FaultInjector between two feature topics; see the module docstring."""

    NAME = 'fault_injector'

    def __init__(self):
        super().__init__(self.NAME)
        self.scenario = sc = declare_scenario(self)
        self.settings = FaultSettings.from_params(sc.params)
        self.injector = FaultInjector(self.settings)
        qos = named_qos(sc.params['feature_extractor.image_qos'])   # in the extractor's stream
        # subscriptions before publishers: a publisher in the graph means this node listens
        self.create_subscription(PoseArray, 'features/raw', self.on_features, qos)
        self.pub_features = self.create_publisher(PoseArray, 'features', qos)
        self.pub_status = self.create_publisher(DiagnosticArray, 'fault_injector/status', 10)
        self.get_logger().info(f'injecting {self.settings}')

    def on_features(self, msg):
        step = int(round(to_seconds(msg.header.stamp) / self.scenario.delta_t))
        features, depth = features_from_message(msg)
        out = self.injector.push(step, features, depth)
        if out.features is not None:
            self.pub_features.publish(features_message(out.features, out.depth, msg.header.stamp,
                                                       msg.header.frame_id))
        if out.faults:
            self.get_logger().info(f'step {step}: {", ".join(out.faults)}')
        level = DiagnosticStatus.WARN if out.faults else DiagnosticStatus.OK
        self.pub_status.publish(status_message(
            self.NAME, level, ', '.join(out.faults) or 'ok', msg.header.stamp,
            {'stamp': to_seconds(msg.header.stamp), 'step': step, 'source_step': out.source,
             'faults': ','.join(out.faults), **self.injector.counts}, hardware_id='fault_injector'))


def main(args=None):
    """Entry point of the fault_injector executable."""
    return run_node(FaultInjectorNode, args)


if __name__ == '__main__':
    sys.exit(main())
