"""Spin rclpy executors in threads of their own; collect a topic while a block runs."""
import contextlib
import threading

from piezoworm_ros.ros.context import RosOwner, SpinThread
from rclpy.qos import QoSProfile, ReliabilityPolicy


class Spinners:
    """
    Spin rclpy executors, each in a thread of its own (``SpinThread``: bounded spins).

    :meth:`close` stops and joins the threads before it shuts the executors down (see
    ``SpinThread`` for why); do not destroy a node's entities while its executor spins
    either (InvalidHandle, ros2/rclpy#1142).
    """

    def __init__(self, *executors):
        self.executors = executors
        self._threads = [SpinThread(ex) for ex in executors]

    def stop(self, join_timeout=5.0):
        """Stop the spins and wait for their threads (the executors stay usable)."""
        for thread in self._threads:
            thread.stop(join_timeout)

    def close(self, join_timeout=5.0):
        """Stop the spins, then shut the executors down."""
        self.stop(join_timeout)
        for executor in self.executors:
            executor.shutdown(timeout_sec=1.0)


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
