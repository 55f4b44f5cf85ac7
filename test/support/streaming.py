"""
The streaming device's system tests share: an axis node streaming to the emulator, a peer.

:func:`streaming_axis` starts the installed emulator (``--pace realtime``, one channel ``x``)
and the installed axis node on it with ``device.control`` at its default (the device closes
the loop); :class:`StreamPeer` is the test's own node: ``/x/state`` with each state's age at
receipt, the axis' actions, ``/diagnostics``, a publisher on ``/x/trajectory``.
"""
import contextlib
import math

from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray
from piezoworm_interfaces.action import Home, MoveAxis
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.emulator.process import EmulatorProcess
from piezoworm_ros.lab.launch_free import NodeSet
from piezoworm_ros.ros.action_client import ActionClient
from piezoworm_ros.ros.context import RosOwner
from std_srvs.srv import Trigger
from support.devices import EMULATOR, START
from support.processes import child_env
from support.waiting import goal_result, service_result, wait_until
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

#: The streaming axis' parameters: homing near START, as the per-tick tests do.
PARAMETERS = {'backend': 'device', 'homing_velocity': 1e-3, 'homing_range': 2e-3}


class StreamPeer:
    """A node of the test's own: /x/state (and its stamps' ages), the actions, /diagnostics."""

    def __init__(self):
        self.states, self.ages, self.diags = [], [], []
        self.ros = RosOwner()
        try:
            self.node = self.ros.create_node('streaming_test_peer')
            self.node.create_subscription(AxisState, '/x/state', self._state, 50)
            self.node.create_subscription(DiagnosticArray, '/diagnostics', self.diags.append,
                                          10)
            self.trajectory = self.node.create_publisher(JointTrajectory, '/x/trajectory', 10)
            self.move_client = ActionClient(self.node, MoveAxis, '/x/move_to')
            self.home_client = ActionClient(self.node, Home, '/x/home')
            self.reset_client = self.node.create_client(Trigger, '/x/reset_fault')
            self.ros.spin(self.node, events=False)
        except BaseException:
            self.ros.close()   # what was made, destroyed in order
            raise

    def move_to(self, target):
        return goal_result(self.move_client, MoveAxis.Goal(target=target))

    def home(self):
        return goal_result(self.home_client, Home.Goal())

    def reset_fault(self):
        return service_result(self.reset_client, Trigger.Request())

    def close(self):
        self.ros.close()

    def _state(self, msg):
        self.states.append(msg)
        now = self.node.get_clock().now().nanoseconds
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        self.ages.append((now - stamp) * 1e-9)

    def holding(self):
        """Say whether the newest state is HOLDING without a fault."""
        return bool(self.states) and self.states[-1].mode == AxisState.MODE_HOLDING and \
            not self.states[-1].fault

    def values(self):
        """Return the newest /diagnostics values of axis x."""
        for arr in reversed(self.diags):
            for status in arr.status:
                if status.hardware_id == 'x':
                    return {kv.key: kv.value for kv in status.values}
        return None


def sine_chunk(start_position, lead=0.2, seconds=1.0, amplitude=5e-6):
    """Return a trajectory from now + ``lead``: a sine period around ``start_position``."""
    msg = JointTrajectory(joint_names=['x'])
    for k in range(int(seconds / 0.01) + 1):
        t = lead + k * 0.01
        pt = JointTrajectoryPoint(positions=[start_position + amplitude * math.sin(
            2 * math.pi * k * 0.01 / seconds)])
        pt.time_from_start = Duration(sec=int(t), nanosec=int(round((t % 1) * 1e9)))
        msg.points.append(pt)
    return msg


@contextlib.contextmanager
def streaming_axis(log_dir, parameters=None, emulator_args=()):
    """
    Yield ``(emulator, nodes, peer)``: x streaming to a realtime emulator, holding.

    ``parameters`` are added to :data:`PARAMETERS`; the axis is not homed yet.
    """
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    emu = EmulatorProcess(['--pace', 'realtime', '--channels', 'x',
                           '--initial-position', str(START), *emulator_args],
                          executable=EMULATOR)
    nodes = NodeSet(log_dir=log_dir, env=child_env(), ready_timeout=120.0)
    nodes.add('axis_node', 'x', dict(PARAMETERS, **(parameters or {}),
                                     **{'device.port': emu.port}))
    peer = None
    try:
        nodes.start()
        peer = StreamPeer()
        assert emu.wait_for('stream_configured', timeout=30.0, channel='x'), emu.describe()
        assert wait_until(peer.holding, 60.0), peer.states[-1:]
        yield emu, nodes, peer
    finally:
        if peer is not None:
            peer.close()
        nodes.stop()
        emu.kill()
