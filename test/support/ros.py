"""Collect a topic while a ``with`` block runs, on a node of its own owner; action clients kept."""
import contextlib
import threading
import weakref

from piezoworm_ros.ros.action_client import ActionClient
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


_action_clients = weakref.WeakKeyDictionary()   # node -> {action name: client}


def action_client(node, action, name, wait=10.0):
    """
    Return ``node``'s client of action ``name``, made on first use; the node's owner destroys it.

    A test never destroys an action client itself while an executor spins its node: that can
    kill the executor's thread (InvalidHandle, ros2/rclpy#1142), and with it every later
    response. Asserts that the server is up within ``wait`` s.
    """
    clients = _action_clients.setdefault(node, {})
    client = clients.get(name)
    if client is None:
        client = clients[name] = ActionClient(node, action, name)
    assert client.wait_for_server(timeout_sec=wait), f'no action server {name}'
    return client
