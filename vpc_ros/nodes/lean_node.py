"""LeanNode: an rclpy Node whose subscriptions carry one event handler and publishers none.

rclpy gives every publisher and subscription two QoS event handlers by default
(incompatible QoS, incompatible type), and its executor rebuilds the wait set
from every entity at each wake-up, in Python: on a 2-core machine each handler
costs CPU on every message the node receives (benchmarks/pipeline_bench.py
prints the CPU per step of each node).  A LeanNode keeps the warning users act
on, a subscription meeting a publisher with incompatible QoS (rclpy's own
words), and drops the others: the incompatible-type event (a type of the same
name with another definition, which one ROS distribution does not produce) and
the publishers' incompatible-QoS event, which the subscribing side reports too.
An explicit ``event_callbacks`` argument is used as given.
"""

from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import qos_policy_name_from_kind


class LeanNode(Node):
    """rclpy Node with the lean event handlers of the module docstring (its own publishers too)."""

    def create_publisher(self, msg_type, topic, qos_profile, *, event_callbacks=None, **kwargs):
        if event_callbacks is None:
            event_callbacks = PublisherEventCallbacks(use_default_callbacks=False)
        return super().create_publisher(msg_type, topic, qos_profile, event_callbacks=event_callbacks,
                                        **kwargs)

    def create_subscription(self, msg_type, topic, callback, qos_profile, *, event_callbacks=None,
                            **kwargs):
        if event_callbacks is None:
            def incompatible_qos(event):
                self.get_logger().warning(
                    f"New publisher discovered on topic '{topic}', offering incompatible QoS. "
                    'No messages will be received from it. Last incompatible policy: '
                    f'{qos_policy_name_from_kind(event.last_policy_kind)}')
            event_callbacks = SubscriptionEventCallbacks(incompatible_qos=incompatible_qos,
                                                         use_default_callbacks=False)
        return super().create_subscription(msg_type, topic, callback, qos_profile,
                                           event_callbacks=event_callbacks, **kwargs)
