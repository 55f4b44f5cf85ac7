"""
The emulator's ``/clock`` publisher (``--clock``), its one module that imports rclpy.

In lockstep the device is then the ROS clock, as a simulator is: nodes on ``use_sim_time``
run on the device's ticks however fast the host keeps up (the axis nodes then stamp their
samples with the ticks).
"""

from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.network import configure_dds
from rosgraph_msgs.msg import Clock


class RosClockPublisher:
    """
    Publish the device time on ``/clock`` (``rosgraph_msgs/Clock``), as a simulator does.

    Parameters
    ----------
    period : float
        Device time between two messages, s.
    sample_rate : float
        The device's tick rate, Hz.

    """

    def __init__(self, period: float, sample_rate: float) -> None:
        configure_dds()   # DDS on loopback unless the user's profile says otherwise
        self._message = Clock()
        # the owner destroys the node before the context, at interpreter exit too
        self._ros = RosOwner()
        self.context = self._ros.context
        self.node = self._ros.create_node('piezoworm_device_clock')
        self.publisher = self.node.create_publisher(Clock, '/clock', 10)
        self.period_ticks = max(1, int(round(period * sample_rate)))
        self.sample_rate = sample_rate
        self.next_tick = 0

    def publish(self, tick: int) -> None:
        """Publish the time of ``tick`` (exact in integers at an integral rate)."""
        rate = self.sample_rate
        ns = (tick * 10**9 // int(rate) if float(rate).is_integer()
              else round(tick * (1e9 / rate)))
        self._message.clock.sec, self._message.clock.nanosec = divmod(ns, 10**9)
        self.publisher.publish(self._message)
        self.next_tick = (tick // self.period_ticks + 1) * self.period_ticks

    def close(self) -> None:
        """Destroy the node and shut its context down (idempotent)."""
        self._ros.close()
