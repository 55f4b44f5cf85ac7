"""
System tests: the INSTALLED axis_node executable as a process, talked to over DDS.

The node is started exactly as a user would (``axis_node --ros-args -r __node:=x``), once
for the module (module-scoped fixture); the shutdown tests start their own processes.
DDS stays on this machine and on the tests' own domain (conftest).
"""
import math
import signal
import time

from action_msgs.msg import GoalStatus
import numpy as np
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.core.axis.interface import IDLE_AFTER
import pytest
from std_msgs.msg import Float64
from std_srvs.srv import SetBool
from support.observers import AxisClient
from support.paths import INSTALL_DIR
from support.processes import READY_TIMEOUT, start_node, stop_process
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

pytestmark = pytest.mark.system

CONFIG = INSTALL_DIR / 'piezoworm_ros' / 'share' / 'piezoworm_ros' / 'config' / 'stage.yaml'


@pytest.fixture(scope='module')
def node():
    client = AxisClient('x')     # first: it sees the node's first states
    proc = start_node('x')
    try:
        first = client.wait_state(lambda s: True, READY_TIMEOUT)
        if first is None:
            _, out = stop_process(proc)
            pytest.fail(f'axis_node x not ready within {READY_TIMEOUT} s:\n{out}')
        yield proc, client
    finally:
        client.close()
        stop_process(proc)


def holding(s):
    return s.mode == AxisState.MODE_HOLDING


def test_starts_enabled_and_holding(node):
    _, c = node
    s = c.wait_state(holding)
    assert s is not None and s.axis == 'x' and s.fault == ''
    assert s.header.frame_id == 'x'
    # every state since start-up (those from before the loop ran included) is of now
    with c.lock:
        stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for _, m in c.states]
    assert abs(time.time() - min(stamps)) < READY_TIMEOUT + 10.0, min(stamps)


def test_state_and_joint_states_rates(node):
    _, c = node
    time.sleep(0.2)
    t0 = time.monotonic()
    time.sleep(2.0)
    with c.lock:
        n_state = sum(1 for t, _ in c.states if t >= t0)
        joints = [m for t, m in c.joints if t >= t0 and list(m.name) == ['x']]
    # state_rate_hz = 100 (a state per 10 ms batch); the bound leaves room for a loaded
    # 2-core machine
    assert n_state / 2.0 >= 60.0, n_state
    assert len(joints) / 2.0 >= 60.0, len(joints)
    assert len(joints[-1].position) == 1 and len(joints[-1].velocity) == 1


def test_move_1mm_succeeds_within_tolerance_and_holds(node):
    _, c = node
    start = c.wait_state(holding).position
    status, result, feedback = c.move(start + 1e-3)
    assert status == GoalStatus.STATUS_SUCCEEDED, result.message
    assert result.success and abs(result.final_error) <= 50e-9
    assert len(feedback) >= 10 * result.elapsed * 0.8    # >= 10 Hz feedback
    time.sleep(0.3)
    s = c.state()
    assert s.mode == AxisState.MODE_HOLDING
    assert abs(s.position - (start + 1e-3)) <= 50e-9


def test_move_1um(node):
    _, c = node
    start = c.wait_state(holding).setpoint
    status, result, _ = c.move(start + 1e-6)
    assert status == GoalStatus.STATUS_SUCCEEDED, result.message
    assert abs(result.final_position - (start + 1e-6)) <= 50e-9


def test_cancel_stops_the_axis(node):
    _, c = node
    start = c.wait_state(holding).setpoint
    handle, _ = c.send_goal(start + 10e-3)
    assert c.wait_state(lambda s: s.mode == AxisState.MODE_MOVING and s.velocity > 1e-4,
                        3.0) is not None
    c.wait_future(handle.cancel_goal_async())
    status, result = c.result(handle)
    assert status == GoalStatus.STATUS_CANCELED, result.message
    s = c.wait_state(holding, 2.0)
    assert s is not None
    assert start < s.position < start + 5e-3
    time.sleep(0.2)
    assert abs(c.state().position - s.position) < 1e-6
    assert abs(c.state().velocity) < 1e-5


def test_new_goal_preempts_the_old_one(node):
    _, c = node
    start = c.wait_state(holding).setpoint
    first, _ = c.send_goal(start + 8e-3)
    time.sleep(0.3)
    second, _ = c.send_goal(start + 0.2e-3)
    status1, result1 = c.result(first)
    assert status1 == GoalStatus.STATUS_ABORTED
    assert 'preempted' in result1.message
    status2, result2 = c.result(second)
    assert status2 == GoalStatus.STATUS_SUCCEEDED, result2.message
    assert abs(result2.final_position - (start + 0.2e-3)) <= 50e-9


@pytest.mark.parametrize('fields, words', [
    ({'target': math.nan}, 'finite'),
    ({'target': math.inf}, 'finite'),
    ({'target': 0.03}, 'outside the travel'),
    ({'target': 0.0, 'max_velocity': -1e-3}, 'max_velocity'),
    ({'target': 1e-4, 'max_velocity': 1e-300}, 'max_velocity must be 0 (the axis limit) or '
                                               'finite and >= 1e-09 m/s, got 1e-300'),
    ({'target': 1e-4, 'max_velocity': 5e-324}, 'finite and >= 1e-09 m/s, got 5e-324'),
    ({'target': 0.0, 'tolerance': -1e-9}, 'tolerance'),
    ({'target': 0.0, 'settle_time': math.nan}, 'settle_time'),
])
def test_bad_goals_are_refused_and_the_axis_does_not_move(node, fields, words):
    _, c = node
    before = c.wait_state(holding)
    target = fields.pop('target')
    status, result, _ = c.move(target, **fields)
    assert status == GoalStatus.STATUS_ABORTED
    assert not result.success and words in result.message
    time.sleep(0.05)
    after = c.state()
    assert after.mode == AxisState.MODE_HOLDING and after.setpoint == before.setpoint


def test_bad_topic_input_is_refused_and_counted(node):
    proc, c = node
    before = c.wait_state(holding)
    t0 = time.monotonic()
    for value in (math.nan, math.inf, 0.5):
        c.setpoint_pub.publish(Float64(data=value))
    bad = []
    # (an empty trajectory is no longer bad input: it is a controlled stop, as in
    # joint_trajectory_controller; a point with two positions for one joint is)
    two_positions = JointTrajectory(joint_names=['x'])
    two_positions.points = [JointTrajectoryPoint(positions=[0.0, 0.0])]
    bad.append(two_positions)
    wrong = JointTrajectory(joint_names=['y'])
    wrong.points = [JointTrajectoryPoint(positions=[0.0])]
    bad.append(wrong)
    non_mono = JointTrajectory(joint_names=['x'])
    for sec, pos in ((1, 0.0), (0, 0.0)):
        pt = JointTrajectoryPoint(positions=[pos])
        pt.time_from_start.sec = sec
        non_mono.points.append(pt)
    bad.append(non_mono)
    nan_pt = JointTrajectory(joint_names=['x'])
    nan_pt.points = [JointTrajectoryPoint(positions=[math.nan])]
    bad.append(nan_pt)
    for msg in bad:
        c.traj_pub.publish(msg)
    deadline = time.monotonic() + 4.0
    values = None
    while time.monotonic() < deadline:
        values = c.diag_values(t0)
        if values and int(values['refused_setpoints']) >= 3 and \
                int(values['refused_trajectories']) >= 4:
            break
        time.sleep(0.1)
    assert values is not None
    assert int(values['refused_setpoints']) >= 3
    assert int(values['refused_trajectories']) >= 4
    assert proc.poll() is None
    s = c.state()
    assert s.setpoint == before.setpoint and s.mode == AxisState.MODE_HOLDING


def test_setpoint_and_trajectory_move_the_axis(node):
    _, c = node
    start = c.wait_state(holding).setpoint
    c.setpoint_pub.publish(Float64(data=start + 20e-6))
    s = c.wait_state(lambda s: holding(s) and abs(s.setpoint - start - 20e-6) < 1e-12, 3.0)
    assert s is not None
    traj = JointTrajectory(joint_names=['x'])        # stamp 0 = start now
    for k in range(11):
        pt = JointTrajectoryPoint(positions=[start + 20e-6 - k * 2e-6])
        pt.time_from_start.nanosec = 20_000_000 * k
        traj.points.append(pt)
    published = time.monotonic()
    c.traj_pub.publish(traj)
    # tracking lasts 0.2 s: any state of it received counts, not only the newest
    assert c.wait_seen(lambda s: s.mode == AxisState.MODE_TRACKING, published, 2.0) is not None
    s = c.wait_state(lambda s: holding(s) and abs(s.setpoint - start) < 1e-12, 3.0)
    assert s is not None                              # dry stream: last point held


def test_a_stop_reports_its_stamp_once_carried_out_and_not_before(node):
    """An empty ~/trajectory stops a streamed move; the states after it carry its stamp."""
    _, c = node
    start = c.wait_state(holding).setpoint
    traj = JointTrajectory(joint_names=['x'])        # 1 s to 100 um: still moving at the stop
    for k in range(11):
        pt = JointTrajectoryPoint(positions=[start + k * 10e-6])
        pt.time_from_start.nanosec = 100_000_000 * k if k < 10 else 0
        pt.time_from_start.sec = 1 if k == 10 else 0
        traj.points.append(pt)
    c.traj_pub.publish(traj)
    tracking = c.wait_state(lambda s: s.mode == AxisState.MODE_TRACKING, 2.0)
    assert tracking is not None
    assert (tracking.stop_stamp.sec, tracking.stop_stamp.nanosec) == (0, 0)
    stop = JointTrajectory(joint_names=['x'])
    stop.header.stamp.sec, stop.header.stamp.nanosec = 1234, 5678
    c.traj_pub.publish(stop)
    acked = c.wait_state(lambda s: (s.stop_stamp.sec, s.stop_stamp.nanosec) == (1234, 5678),
                         3.0)
    assert acked is not None
    s = c.wait_state(holding, 3.0)
    assert s is not None and start < s.setpoint < start + 100e-6   # stopped short of the end
    with c.lock:
        states = [m for _, m in c.states]
    # no state reports the stop before one shows the stop's effect (no longer tracking)
    first = next(i for i, m in enumerate(states) if m.stop_stamp.sec == 1234)
    assert states[first].mode != AxisState.MODE_TRACKING


def test_fault_by_overload_and_reset(node):
    proc, c = node
    res = c.set_param('sim.load_force', 15.0)         # clamps hold about 9.6 N
    assert res.successful, res.reason
    s = c.wait_state(lambda s: s.mode == AxisState.MODE_FAULT, 3.0)
    # the load off first: the overloaded slide slides on (tens of mm in 0.1 s), and past
    # the travel limits no move could bring it back to test the reset with
    assert c.set_param('sim.load_force', 0.0).successful
    assert s is not None and s.fault
    assert s.clamp_signal == 0.0
    status, result, _ = c.move(0.0)
    assert status == GoalStatus.STATUS_ABORTED and 'fault' in result.message
    assert not c.call('enable').success
    assert c.wait_state(lambda s: abs(s.velocity) < 1e-6, 5.0) is not None
    time.sleep(0.1)
    reply = c.call('reset_fault')
    assert reply.success, reply.message
    s = c.wait_state(holding, 2.0)
    assert s is not None and s.fault == ''
    status, result, _ = c.move(s.position + 10e-6)
    assert status == GoalStatus.STATUS_SUCCEEDED, result.message
    assert proc.poll() is None


def test_bad_parameter_is_refused_over_ros(node):
    _, c = node
    res = c.set_param('max_velocity', -1.0)
    assert not res.successful
    res = c.set_param('backend', 'hardware')
    assert not res.successful and 'backend' in res.reason


def test_disable_stop_and_enable(node):
    _, c = node
    start = c.wait_state(holding).setpoint
    # towards the middle: the overload test leaves the slide wherever it slid to
    handle, _ = c.send_goal(start + (5e-3 if start < 0.0 else -5e-3))
    time.sleep(0.2)
    assert c.call('stop').success
    status, result = c.result(handle)
    assert status == GoalStatus.STATUS_ABORTED and 'stop' in result.message
    assert c.wait_state(holding, 2.0) is not None
    assert c.call('enable', SetBool.Request(data=False)).success
    s = c.wait_state(lambda s: s.mode == AxisState.MODE_DISABLED, 2.0)
    assert s is not None and s.clamp_signal == 0.0
    status, result, _ = c.move(start)
    assert status == GoalStatus.STATUS_ABORTED and 'disabled' in result.message
    assert c.call('enable', SetBool.Request(data=True)).success
    assert c.wait_state(holding, 2.0) is not None


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_shutdown_is_clean_and_fast(sig, tmp_path):
    name = 'x_shutdown_%d' % sig
    # the installed config, its x section renamed for this node
    text = CONFIG.read_text()
    assert '\nx:\n' in text
    params_file = tmp_path / 'stage.yaml'
    params_file.write_text(text.replace('\nx:\n', '\n%s:\n' % name, 1))
    proc = start_node(name, params_file=params_file)
    client = AxisClient(name)
    try:
        first = client.wait_state(lambda s: True, READY_TIMEOUT)
        assert first is not None, stop_process(proc)[1]
        seconds, out = stop_process(proc, sig)
    finally:
        client.close()
    assert proc.returncode == 0, out
    assert seconds < 2.0, (seconds, out)
    assert 'Traceback' not in out, out


@pytest.fixture
def idle_node():
    """Start an axis node with ``idle_rate_hz`` 10; yield a client that takes its samples."""
    client = AxisClient('x', samples=True)
    proc = start_node('x', 'idle_rate_hz:=10.0')
    try:
        if client.wait_state(holding, READY_TIMEOUT) is None:
            _, out = stop_process(proc)
            pytest.fail(f'axis_node x not ready within {READY_TIMEOUT} s:\n{out}')
        yield client
    finally:
        client.close()
        stop_process(proc)


# timing: the full rates after a command are a wall-clock bound. A process of its own: in the
# test's process (node tier) the output thread's reads of the loop's shared memory and its
# publishes stalled by up to a second when other threads ran, which a node process of its
# own does not show.
@pytest.mark.timing
def test_at_rest_the_outputs_slow_to_the_idle_rate_and_a_command_restores_them(idle_node):
    """idle_rate_hz: 10 Hz of states and of samples messages (every sample still) at rest."""
    c = idle_node
    # at rest from IDLE_AFTER after the last command (none since the start)
    time.sleep(IDLE_AFTER + 0.3)
    t0 = time.monotonic()
    time.sleep(1.5)
    states = c.received(c.states, t0)
    samples = c.received(c.samples, t0)
    stamps = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in states])
    modes = [m.mode for m in states]
    assert len(stamps) >= 10 and np.median(np.diff(stamps)) >= 0.08, (np.diff(stamps), modes)
    sizes = [len(m.position) for m in samples]
    assert len(sizes) >= 10 and np.median(sizes) >= 800, (sizes, modes)
    for prev, m in zip(samples, samples[1:]):   # every sample still
        assert m.first_index == prev.first_index + len(prev.position) and m.gap == 0
    commanded = states[-1].setpoint + 10e-6
    sent = time.monotonic()
    c.setpoint_pub.publish(Float64(data=commanded))    # a command: the full rates again
    # from the first state that reports the command taken (a 28 ms ramp: its setpoint at the
    # end), until the full rates may end (IDLE_AFTER after the command)
    taken = c.wait_seen(lambda s: abs(s.setpoint - commanded) < 1e-9, sent, timeout=5.0)
    assert taken is not None, 'no state reported the commanded setpoint'
    with c.lock:
        t_taken = next(t for t, m in c.states if m is taken)
    assert t_taken - sent < 0.15, f'the command took {t_taken - sent:.3f} s to show in a state'
    end = sent + IDLE_AFTER - 0.05
    time.sleep(max(0.0, end - time.monotonic()))   # the whole full-rate window
    with c.lock:
        full = np.array([t for t, m in c.states if t_taken < t < end])
    # a state per loop batch (5 ms moving, 10 ms once the loop rests), never 10 Hz
    assert len(full) >= 30 and np.diff(full).max() < 0.05, np.round(np.diff(full), 4)
