"""
The stage node when a process dies or stops: installed executables as processes, over DDS.

Each test starts its own x, y and stage (config/stage.yaml; defaults, so `axis_timeout` is
the configured one) and kills or stops one of them with a signal mid-job. Every wait is
bounded.
"""
import os
import signal
import threading
import time

from action_msgs.msg import GoalStatus
from conftest import REPO_ROOT
import numpy as np
from piezoworm_interfaces.action import FollowProfile, MoveStage
from piezoworm_interfaces.msg import AxisState, StageState
from piezoworm_ros.action_client import ActionClient
from piezoworm_ros.launch_free import NodeSet
from piezoworm_ros.ros_time import seconds, to_duration
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

pytestmark = pytest.mark.system

CONFIG = REPO_ROOT / 'config' / 'stage.yaml'
WAIT = 30.0
LOOKAHEAD = 0.5        # s, config/stage.yaml
AXIS_TIMEOUT = 0.45    # s, config/stage.yaml


class Client:

    def __init__(self):
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('stage_faults_client', context=self.context)
        self.lock = threading.Lock()
        self.states = {'x': [], 'y': []}     # (receipt time, AxisState)
        self.stage = None
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
        for a in 'xy':
            self.node.create_subscription(AxisState, f'/{a}/state',
                                          lambda m, a=a: self._on_state(a, m), qos)
        self.node.create_subscription(StageState, '/stage/state', self._on_stage, 10)
        self.follow = ActionClient(self.node, FollowProfile, '/stage/follow_profile')
        self.move = ActionClient(self.node, MoveStage, '/stage/move_to')
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on_state(self, a, m):
        with self.lock:
            self.states[a].append((time.time(), m))

    def _on_stage(self, m):
        with self.lock:
            self.stage = m

    def latest(self, a):
        with self.lock:
            return self.states[a][-1][1]

    def until(self, predicate, timeout=WAIT, what='condition'):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.005)
        raise AssertionError(f'{what} not reached within {timeout} s')

    def wait(self, future, timeout=WAIT):
        self.until(future.done, timeout, 'answer')
        return future.result()

    def send_profile(self, t, xs, ys):
        goal = FollowProfile.Goal(profile=JointTrajectory(joint_names=['x', 'y']))
        goal.profile.points = [JointTrajectoryPoint(positions=[float(a), float(b)],
                                                    time_from_start=to_duration(float(ti)))
                               for ti, a, b in zip(t, xs, ys)]
        assert self.follow.wait_for_server(timeout_sec=WAIT)
        handle = self.wait(self.follow.send_goal_async(goal))
        assert handle.accepted
        return handle

    def close(self):
        self.follow.destroy()
        self.move.destroy()
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture
def rig(tmp_path):
    nodes = NodeSet(log_dir=tmp_path)
    for a in 'xy':
        nodes.add('axis_node', a, params_file=CONFIG)
    nodes.add('stage_node', 'stage', params_file=CONFIG,
              ready_when=lambda m: m.mode == StageState.MODE_HOLDING)
    client = None
    try:
        nodes.start()
        client = Client()
        client.until(lambda: client.stage is not None and all(client.states[a] for a in 'xy'),
                     what='states')
        yield nodes, client
    finally:
        if client is not None:
            client.close()
        nodes.stop()


def ramp(client, distance=200e-6, duration=2.0):
    """Build a y ramp from where the axes hold (1 kHz points)."""
    x0, y0 = client.latest('x').setpoint, client.latest('y').setpoint
    t = np.linspace(0.0, duration, int(duration * 1000) + 1)
    return t, np.full(t.size, x0), y0 + distance * t / duration


def started(client, axis='y', by=5e-6, since=None):
    base = client.latest(axis).setpoint if since is None else since
    client.until(lambda: abs(client.latest(axis).setpoint - base) > by, 10.0, 'motion')


def test_axis_killed_mid_profile_aborts_with_the_reason_and_the_other_axis_holds(rig):
    nodes, client = rig
    t, xs, ys = ramp(client)
    handle = client.send_profile(t, xs, ys + 0.0)
    started(client, 'y')
    time.sleep(0.5)
    nodes['x'].proc.kill()
    killed, killed_at = time.monotonic(), time.time()
    res = client.wait(handle.get_result_async(), 10.0)
    took = time.monotonic() - killed
    assert res.status == GoalStatus.STATUS_ABORTED
    assert res.result.message.startswith('axis x: no state for'), res.result.message
    print(f'goal aborted {took:.3f} s after the SIGKILL of x')
    # the stage's log stamps say whether it saw the silence late or its answer came late
    assert took <= AXIS_TIMEOUT + 0.1, (took, res.result.message, f'killed at {killed_at:.3f}',
                                        nodes['stage'].log(1000))
    # y was stopped: it holds short of the end
    client.until(lambda: client.latest('y').mode == AxisState.MODE_HOLDING, 5.0, 'y holding')
    held = client.latest('y').setpoint
    time.sleep(0.5)
    assert client.latest('y').setpoint == held and held < ys[-1] - 1e-6
    client.until(lambda: client.stage.mode == StageState.MODE_FAULT, 5.0, 'stage fault')
    assert client.stage.fault.startswith('axis x: no state for')


def test_axis_stopped_for_2_s_does_not_move_on_the_aborted_job_when_it_resumes(rig):
    """
    SIGSTOP of x's node for 2 s mid-move: the stage aborts; x does not move on when resumed.

    x's control loop, a process of its own, runs on at most the points it already holds
    (the lookahead, as when the stage dies) and then holds; when the node resumes, x does
    not move any further.
    """
    nodes, client = rig
    x0 = client.latest('x').setpoint
    assert client.move.wait_for_server(timeout_sec=WAIT)
    handle = client.wait(client.move.send_goal_async(
        MoveStage.Goal(x=x0 + 2e-3, y=client.latest('y').setpoint)))
    assert handle.accepted
    started(client, 'x', by=2e-4, since=x0)
    pid = nodes['x'].proc.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        at_stop = client.latest('x').setpoint
        res = client.wait(handle.get_result_async(), 5.0)
        time.sleep(2.0 - AXIS_TIMEOUT)
    finally:
        os.kill(pid, signal.SIGCONT)
    resumed = time.time()
    assert res.status == GoalStatus.STATUS_ABORTED
    assert res.result.message.startswith('axis x: no state for'), res.result.message
    # by its stamp, not its receipt: a state published just before the SIGSTOP can still be
    # in the node's send queue and arrive after the resume, with the position of then
    client.until(lambda: seconds(client.latest('x').header.stamp) > resumed, 10.0,
                 'a state sampled after resuming')
    at_resume = client.latest('x').setpoint
    client.until(lambda: client.latest('x').mode == AxisState.MODE_HOLDING
                 and client.states['x'][-1][0] > time.time() - 0.05, 10.0, 'x holding')
    time.sleep(0.3)
    after = client.latest('x').setpoint
    # nothing of the aborted job after the resume: at most the controlled stop (at 1 mm/s
    # and 0.05 m/s^2: 10 um) if the loop was still on the stream when the stop came in
    assert abs(after - at_resume) <= 11e-6, (at_resume, after)
    # during the stop the loop ran no further than the stream it held: the lookahead at
    # 1 mm/s (the stop point is the newest state before the SIGSTOP, up to 20 ms old)
    assert after - at_stop <= LOOKAHEAD * 1e-3 + 30e-6, (at_stop, after)


def test_stage_stopped_near_a_profile_end_never_reports_a_false_success(rig):
    nodes, client = rig
    outcomes = []
    for trial in range(3):
        t, xs, ys = ramp(client, 200e-6 if trial % 2 == 0 else -200e-6)
        handle = client.send_profile(t, xs, ys)
        started(client, 'y')
        # the profile started about now: stop the stage 0.55 s before its end, for 0.7 s
        time.sleep(max(0.0, t[-1] - 0.55 - 0.05))
        pid = nodes['stage'].proc.pid
        os.kill(pid, signal.SIGSTOP)
        time.sleep(0.7)
        os.kill(pid, signal.SIGCONT)
        res = client.wait(handle.get_result_async(), 20.0)
        time.sleep(0.2)
        y = client.latest('y')
        if res.status == GoalStatus.STATUS_SUCCEEDED:
            assert y.setpoint == pytest.approx(ys[-1], abs=1e-12)
            assert abs(y.position - ys[-1]) <= 1e-7
        else:
            assert res.result.message
        outcomes.append((res.status, res.result.message, y.setpoint - ys[-1]))
        client.until(lambda: client.stage.mode == StageState.MODE_HOLDING, 10.0, 'holding')
    print(outcomes)


def test_stage_killed_mid_profile_the_axes_hold_within_the_lookahead(rig):
    nodes, client = rig
    t, xs, ys = ramp(client, 300e-6, 3.0)
    client.send_profile(t, xs, ys)
    started(client, 'y')
    time.sleep(0.5)
    nodes['stage'].proc.kill()
    killed = time.time()
    time.sleep(LOOKAHEAD + 1.0)
    with client.lock:
        seen = [(rx, m) for rx, m in client.states['y'] if rx >= killed - 0.01]
    stamps = np.array([seconds(m.header.stamp) for _, m in seen])
    sp = np.array([m.setpoint for _, m in seen])
    moving = np.flatnonzero(np.abs(np.diff(sp)) > 0.0)
    last_change = stamps[moving[-1] + 1] if moving.size else stamps[0]
    assert last_change - killed <= LOOKAHEAD + 0.05, last_change - killed
    assert seen[-1][1].mode == AxisState.MODE_HOLDING
