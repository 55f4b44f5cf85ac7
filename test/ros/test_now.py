"""now_s: a node's ROS clock in seconds, on the system clock and on a simulated one."""
import time

from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.stamps import now_s
import pytest
from rclpy.parameter import Parameter

pytestmark = [pytest.mark.node, pytest.mark.timeout(60)]


def test_now_s_reads_the_system_clock_without_use_sim_time():
    with RosOwner() as ros:
        node = ros.create_node('now_test')
        before = node.get_clock().now().nanoseconds * 1e-9
        mine = now_s(node)
        after = node.get_clock().now().nanoseconds * 1e-9
        assert before <= mine <= after
        assert abs(mine - time.time()) < 1.0


def test_now_s_reads_the_simulated_clock_with_use_sim_time():
    with RosOwner() as ros:
        node = ros.create_node('now_sim_test', parameter_overrides=[
            Parameter('use_sim_time', value=True)])
        assert node.get_clock().ros_time_is_active
        # no /clock yet: ROS time is 0, not the system clock
        assert now_s(node) == node.get_clock().now().nanoseconds * 1e-9 == 0.0
