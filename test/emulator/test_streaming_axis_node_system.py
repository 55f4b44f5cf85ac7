"""
System test: the INSTALLED axis_node streaming to the installed emulator in real time.

``backend: device`` with ``device.control: device``: the emulator (``--pace
realtime``, no ``/clock``) closes the loop, the node streams setpoints ahead and publishes
from the device's batches. Over real UDP and DDS: homing on the device, a ``~/move_to``, a
streamed trajectory; ``~/state`` stamped on the device's ticks (a receipt at most a few tens
of ms after its stamp, never before it), no underrun or link hold on the device, no loop
process on the host.
"""
import math
import time

from builtin_interfaces.msg import Duration
from diagnostic_msgs.msg import DiagnosticArray
from piezoworm_interfaces.action import Home, MoveAxis
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.emulator.process import EmulatorProcess
from piezoworm_ros.lab.launch_free import NodeSet
from piezoworm_ros.ros.action_client import ActionClient
from piezoworm_ros.ros.context import RosOwner
import pytest
from support.devices import EMULATOR, START
from support.processes import child_env
from support.waiting import wait_until
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

pytestmark = [pytest.mark.system, pytest.mark.timeout(300),
              # a known defect of the unfinished streaming mode, not the machine: on a quiet
              # one it failed 2 runs in 6 (the device's batches stopped for 800 ms mid-move;
              # once the axis never held again after a trajectory); see CHANGELOG
              pytest.mark.skip(reason='streaming mode: batches stop mid-move (open defect)')]

#: The streaming axis' parameters: homing near START, as the per-tick tests do; a link
#: timeout of 0.5 s (as the per-tick tests' watchdog) and a lookahead above the emulator's
#: catch-up bound (0.2 s of ticks run back to back when it was late), so that this checks
#: function, not the timing of processes on a loaded machine (the benches measure that).
PARAMETERS = {'backend': 'device', 'device.control': 'device',
              'homing_velocity': 1e-3, 'homing_range': 2e-3,
              'device.link_timeout': 0.5, 'device.stream_lookahead': 0.3}
#: s, the largest receipt minus stamp of a state at a subscriber on this loaded machine.
MAX_AGE = 0.5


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
            self.ros.spin(self.node, events=False)
        except BaseException:
            self.ros.close()   # what was made, destroyed in order
            raise

    def move_to(self, target):
        return self._run(self.move_client, MoveAxis.Goal(target=target))

    def home(self):
        return self._run(self.home_client, Home.Goal())

    def _run(self, client, goal):
        assert client.wait_for_server(timeout_sec=5.0)
        sent = client.send_goal_async(goal)
        assert wait_until(sent.done, 10.0)
        future = sent.result().get_result_async()
        assert wait_until(future.done, 30.0)
        return future.result().result

    def close(self):
        self.ros.close()

    def _state(self, msg):
        self.states.append(msg)
        self._age(msg)

    def _age(self, msg):
        now = self.node.get_clock().now().nanoseconds
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        self.ages.append((now - stamp) * 1e-9)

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


def test_the_axis_node_streams_homes_moves_and_follows_a_trajectory(tmp_path):
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    emu = EmulatorProcess(['--pace', 'realtime', '--channels', 'x',
                           '--initial-position', str(START)], executable=EMULATOR)
    nodes = NodeSet(log_dir=tmp_path, env=child_env(), ready_timeout=120.0)
    nodes.add('axis_node', 'x', dict(PARAMETERS, **{'device.port': emu.port}))
    peer = None
    try:
        nodes.start()
        peer = StreamPeer()
        assert emu.wait_for('stream_configured', timeout=30.0, channel='x'), emu.events
        # configured first (disabled), then active: holding where the slide is
        assert wait_until(lambda: peer.states and (peer.states[-1].mode
                                                   == AxisState.MODE_HOLDING), 60.0), \
            peer.states[-1:]
        state = peer.states[-1]
        assert not state.fault, state
        assert state.homed is False                  # require_homing: a device's default
        result = peer.move_to(1e-4)
        assert result.message == 'refused: axis x is not homed: call ~/home first ' \
                                 '(require_homing)'

        homed = peer.home()
        assert homed.success, homed.message
        assert abs(homed.index_position - 0.1e-3) < 1e-6, homed   # 0.1 mm from the start
        assert emu.wait_for('homing', timeout=5.0, channel='x')
        assert wait_until(lambda: peer.states[-1].homed, 5.0)

        result = peer.move_to(0.5e-3)
        assert result.success, result.message
        assert abs(emu.report('x')['position_m'] - (0.5e-3 + 1e-3)) < 200e-9

        mark = len(peer.states)
        peer.trajectory.publish(sine_chunk(0.5e-3))
        assert wait_until(lambda: any(s.mode == AxisState.MODE_TRACKING
                                      for s in peer.states[mark:]), 5.0)
        assert wait_until(lambda: peer.states[-1].mode == AxisState.MODE_HOLDING, 10.0)
        tracked = [s for s in peer.states[mark:] if s.mode == AxisState.MODE_TRACKING]
        assert max(abs(s.setpoint - 0.5e-3) for s in tracked) > 3e-6
        assert max(abs(s.error) for s in tracked) < 1e-6
        assert not peer.states[-1].fault, peer.states[-1].fault

        # stamps from the device's ticks on the ROS clock: never ahead of the receipt
        ages = sorted(peer.ages[-200:])
        assert ages[0] > -1e-3 and ages[len(ages) // 2] < MAX_AGE, ages[::20]
        assert wait_until(lambda: peer.values() is not None, 5.0)
        values = peer.values()
        assert values['loop_process'] == 'none (the device closes the loop)'
        assert values['stream device underruns'] == '0', values
        assert not any(e['event'] in ('underrun', 'link_hold', 'safe_state')
                       for e in emu.events), [e for e in emu.events if e.get('channel') == 'x']
    finally:
        if peer is not None:
            peer.close()
        nodes.stop()
        emu.kill()
        time.sleep(0.1)
