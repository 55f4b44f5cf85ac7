#!/usr/bin/env python3
"""Placeholder demo: show the package is alive (the stage issue replaces it).

Imports the interfaces, creates a node, publishes one AxisState on
``demo/axis_state``, receives it on a subscription of the same node and prints it.
Run via ``make demo`` (or ``source env.sh && python tools/demo.py``).
"""
import os
import sys
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'  # never leave this machine

import rclpy  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

import piezoworm_ros  # noqa: E402
from piezoworm_interfaces.action import FollowProfile, MoveAxis, MoveStage  # noqa: E402
from piezoworm_interfaces.msg import AxisState, StageState  # noqa: E402


def main():
    print('piezoworm_ros %s, interfaces: %s' % (piezoworm_ros.__version__, ', '.join(
        t.__name__ for t in (AxisState, StageState, MoveAxis, MoveStage, FollowProfile))))
    rclpy.init()
    node = rclpy.create_node('piezoworm_demo')
    received = []
    try:
        pub = node.create_publisher(AxisState, 'demo/axis_state', 10)
        node.create_subscription(AxisState, 'demo/axis_state', received.append, 10)
        msg = AxisState(axis='x', position=1.25e-6, setpoint=1.5e-6, error=0.25e-6,
                        velocity=1e-5, extender_signal=4.2, clamp_signal=10.0,
                        engaged_clamp=AxisState.CLAMP_NC, switch_count=3,
                        mode=AxisState.MODE_HOLDING)
        msg.header.frame_id = 'x'
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        deadline = time.monotonic() + 5.0
        while not received and time.monotonic() < deadline:
            msg.header.stamp = node.get_clock().now().to_msg()
            pub.publish(msg)
            executor.spin_once(timeout_sec=0.1)
        if not received:
            print('demo: no AxisState received within 5 s', file=sys.stderr)
            return 1
        print('published and received on /demo/axis_state:')
        print(received[0])
        return 0
    finally:
        node.destroy_node()
        rclpy.shutdown()


if __name__ == '__main__':
    sys.exit(main())
