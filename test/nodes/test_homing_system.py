"""
System test: homing end to end on the installed executables and the emulated device.

x and y (``backend: device``, ``require_homing`` by default) on one two-channel emulator in
lockstep, the stage node, all processes over DDS: the stage's ``~/home`` homes x then y, a
1 mm move of x (its ``~/move_to``) then succeeds; after the emulator is killed and
restarted, ``~/reset_fault`` reconnects and the axis refuses absolute moves until it is
homed again.

The move goes to the axis, not through the stage: in lockstep two device axes on this
(shared, 2-core) machine run slower than real time, so their state stamps fall behind the
stage's clock (by tens of seconds after a minute) and the stage refuses jobs for the clock
offset, as it should. The watchdog is 1 s for the same reason: 0.2 s tripped while the
second axis node started.
"""
import time

from piezoworm_interfaces.action import Home, MoveAxis
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.emulator.process import EmulatorProcess
from piezoworm_ros.lab.client import StageClient
from piezoworm_ros.lab.launch_free import NodeSet
from piezoworm_ros.ros.action_client import ActionClient
from piezoworm_ros.ros.context import RosOwner
import pytest
from std_srvs.srv import Trigger
from support.devices import axis_parameters, EMULATOR, START
from support.processes import child_env
from support.waiting import goal_result, service_result, wait_until

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]


class Peer:
    """A node of the test's own: /x/state, /x/reset_fault, /x/move_to."""

    def __init__(self):
        self.ros = RosOwner()
        try:
            self.node = self.ros.create_node('homing_test_peer')
            self.states = []
            self.node.create_subscription(AxisState, '/x/state', self.states.append, 50)
            self.move = ActionClient(self.node, MoveAxis, '/x/move_to')
            self.home_client = ActionClient(self.node, Home, '/x/home')
            self.reset = self.node.create_client(Trigger, '/x/reset_fault')
            self.ros.spin(self.node, events=False)
        except BaseException:
            self.ros.close()   # what was made, destroyed in order
            raise

    def call_reset(self):
        return service_result(self.reset, Trigger.Request())

    def move_to(self, target):
        return goal_result(self.move, MoveAxis.Goal(target=target))

    def home(self):
        return goal_result(self.home_client, Home.Goal())

    def close(self):
        self.ros.close()


def test_stage_homes_both_axes_moves_and_a_restarted_device_needs_homing_again(tmp_path):
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    emu = EmulatorProcess(['--pace', 'lockstep', '--channels', 'x,y',
                           '--initial-position', str(START)], executable=EMULATOR)
    port = emu.port
    nodes = NodeSet(log_dir=tmp_path, env=child_env(), ready_timeout=120.0)
    nodes.add('axis_node', 'x', axis_parameters(port))
    nodes.add('axis_node', 'y', axis_parameters(port))
    nodes.add('stage_node', 'stage')
    peer = None
    try:
        nodes.start()
        peer = Peer()
        assert wait_until(lambda: peer.states, 30.0)
        assert peer.states[-1].homed is False
        result = peer.move_to(1e-3)
        assert result.message == 'refused: axis x is not homed: call ~/home first ' \
                                 '(require_homing)'
        with StageClient(stage='stage', timeout=30.0) as stage:
            res = stage.home(timeout=120.0)
            assert res.success, res.message
            # the counts start at 0 where the slides powered up, 0.1 mm before the mark
            assert res.message == 'homed x index at 0.100000 mm, y index at 0.100000 mm'
        assert wait_until(lambda: peer.states[-1].homed, 5.0)
        # zero = the index: the device's slide at 1 mm reads 0 now, so 1 mm is 2 mm on it
        result = peer.move_to(1e-3)
        assert result.success, result.message
        assert abs(emu.report('x')['position_m'] - 2e-3) < 200e-9

        emu.kill()
        t_kill = time.monotonic()
        assert wait_until(lambda: peer.states and peer.states[-1].mode == AxisState.MODE_FAULT,
                          10.0)
        print(f'emulator killed -> /x/state FAULT after {time.monotonic() - t_kill:.3f} s: '
              f'{peer.states[-1].fault}')
        emu = EmulatorProcess(['--pace', 'lockstep', '--channels', 'x,y', '--port', str(port)],
                              executable=EMULATOR)
        answer = peer.call_reset()
        assert answer.success, answer.message
        assert wait_until(lambda: peer.states[-1].mode == AxisState.MODE_HOLDING, 10.0)
        assert peer.states[-1].homed is False
        result = peer.move_to(1e-4)
        assert not result.success
        assert result.message == 'refused: axis x is not homed: call ~/home first ' \
                                 '(require_homing)'
    finally:
        if peer is not None:
            peer.close()
        nodes.stop()
        emu.kill()


def test_a_limit_switch_before_the_index_mark_ends_homing_with_the_reason(tmp_path):
    """The device's + switch at 0.95 mm, the mark at 1 mm: the search stops at the switch."""
    assert EMULATOR, 'piezoworm_device_emulator is not installed (make setup)'
    emu = EmulatorProcess(['--pace', 'lockstep', '--channels', 'x', '--initial-position',
                           str(START), '--limit-switches=-0.01,0.95e-3'], executable=EMULATOR)
    nodes = NodeSet(log_dir=tmp_path, env=child_env(), ready_timeout=120.0)
    nodes.add('axis_node', 'x', axis_parameters(emu.port))
    peer = None
    try:
        nodes.start()
        peer = Peer()
        assert wait_until(lambda: peer.states, 30.0)
        result = peer.home()
        assert not result.success
        assert 'the + limit switch was reached before the index mark' in result.message, \
            result.message
        assert wait_until(lambda: peer.states[-1].mode == AxisState.MODE_HOLDING, 10.0)
        assert peer.states[-1].homed is False
        # stopped just past the switch (v^2 / 2a = 10 um), well short of the mark
        assert 0.95e-3 <= emu.report('x')['position_m'] < 0.95e-3 + 15e-6
    finally:
        if peer is not None:
            peer.close()
        nodes.stop()
        emu.kill()
