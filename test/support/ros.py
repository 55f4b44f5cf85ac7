"""Collect a topic while a ``with`` block runs, on a node of its own owner."""
import contextlib
import threading

from piezoworm_ros.ros.context import RosOwner
from rclpy.qos import QoSProfile, ReliabilityPolicy


@contextlib.contextmanager
def received(msg_type, topic, depth=200):
    """
    Collect ``topic`` (RELIABLE) into a list while the ``with`` block runs.

    The subscription is on a node of its own context, whose owner (``RosOwner``) stops the
    spin thread before it destroys the node, then the executor and the context: rclpy's
    executor dies (InvalidHandle, ros2/rclpy#1142) when an entity is destroyed while it
    spins. Yields ``(messages, lock)``.
    """
    messages, lock = [], threading.Lock()

    def keep(msg):
        with lock:
            messages.append(msg)
    with RosOwner() as ros:
        node = ros.create_node('received_' + topic.strip('/').replace('/', '_'))
        node.create_subscription(msg_type, topic, keep,
                                 QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE))
        ros.spin(node, events=False)
        yield messages, lock
