"""
The stage node when a process dies or stops: installed executables as processes, over DDS.

Each test starts its own x, y and stage (config/stage.yaml; defaults, so `axis_timeout` and
`lone_axis_timeout` are the configured ones) and kills or stops one of them with a signal
mid-job. Every wait is bounded. Goals go through :class:`piezoworm_ros.lab.client.StageClient`;
the tests' own node only watches the states.
"""
import os
import signal
import threading
import time

import numpy as np
from piezoworm_interfaces.msg import AxisState, StageState
from piezoworm_ros.lab.client import StageClient
from piezoworm_ros.lab.launch_free import child_pids, stage_node_set
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.stamps import seconds
import pytest
from rclpy.qos import QoSProfile, ReliabilityPolicy
from support.observers import outcome
from support.paths import CONFIG
from support.processes import pause_process
from support.waiting import wait_for

pytestmark = [pytest.mark.system, pytest.mark.timing]

WAIT = 30.0
LOOKAHEAD = 0.5        # s, config/stage.yaml
AXIS_TIMEOUT = 0.45    # s, config/stage.yaml
ABORTED_WITHIN = 0.5   # s from an axis' SIGKILL to the goal's result at the client


class Watch:
    """The tests' node in its own context: the axis states (with receipt times), the stage's."""

    def __init__(self):
        self.lock = threading.Lock()
        self.states = {'x': [], 'y': []}     # (receipt time, AxisState)
        self.stage = None
        self.ros = RosOwner()
        try:
            self.node = self.ros.create_node('stage_faults_watch')
            qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
            for a in 'xy':
                self.node.create_subscription(AxisState, f'/{a}/state',
                                              lambda m, a=a: self._on_state(a, m), qos)
            self.node.create_subscription(StageState, '/stage/state', self._on_stage, 10)
            self.ros.spin(self.node, name='stage_faults_watch')
        except BaseException:
            self.ros.close()   # what was made, destroyed in order
            raise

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
        wait_for(predicate, what, timeout)

    def close(self):
        self.ros.close()


@pytest.fixture
def rig(request, tmp_path):
    """
    Start x, y and the stage; (the NodeSet, a Watch, a StageClient).

    Parametrised indirectly, the parameter is a dict of stage parameters over
    ``config/stage.yaml``.
    """
    nodes = stage_node_set(CONFIG, stage_parameters=getattr(request, 'param', None),
                           log_dir=tmp_path)
    watch = stage = None
    try:
        # the tests' participants first, matched as the nodes come up: made after, they
        # took ~3 s more to see the nodes (DDS discovery)
        watch = Watch()
        stage = StageClient(timeout=WAIT, node_name='stage_faults_client')
        nodes.start()
        watch.until(lambda: watch.stage is not None and all(watch.states[a] for a in 'xy'),
                    what='states')
        stage.wait_ready(WAIT)
        yield nodes, watch, stage
    finally:
        if stage is not None:
            stage.close()
        if watch is not None:
            watch.close()
        nodes.stop()


def ramp(watch, distance=200e-6, duration=2.0):
    """Build a y ramp from where the axes hold (1 kHz points)."""
    x0, y0 = watch.latest('x').setpoint, watch.latest('y').setpoint
    t = np.linspace(0.0, duration, int(duration * 1000) + 1)
    return t, np.full(t.size, x0), y0 + distance * t / duration


def started(watch, axis='y', by=5e-6, since=None):
    base = watch.latest(axis).setpoint if since is None else since
    watch.until(lambda: abs(watch.latest(axis).setpoint - base) > by, 10.0, 'motion')


def test_axis_killed_mid_profile_aborts_with_the_reason_and_the_other_axis_holds(rig):
    nodes, watch, stage = rig
    t, xs, ys = ramp(watch)
    job = stage.follow_async((t, xs, ys + 0.0)).wait_accepted(WAIT)
    started(watch, 'y')
    time.sleep(0.5)
    nodes['x'].proc.kill()
    killed, killed_at = time.monotonic(), time.time()
    res = outcome(job, 10.0)
    took = time.monotonic() - killed
    assert res.status == 'aborted'
    assert res.message.startswith('axis x: no state for'), res.message
    print(f'goal aborted {took:.3f} s after the SIGKILL of x')
    # the stage's log stamps say whether it saw the silence late or its answer came late
    assert took <= ABORTED_WITHIN, (took, res.message, f'killed at {killed_at:.3f}',
                                    nodes['stage'].log(1000))
    # y was stopped: it holds short of the end
    watch.until(lambda: watch.latest('y').mode == AxisState.MODE_HOLDING, 5.0, 'y holding')
    held = watch.latest('y').setpoint
    time.sleep(0.5)
    assert watch.latest('y').setpoint == held and held < ys[-1] - 1e-6
    watch.until(lambda: watch.stage.mode == StageState.MODE_FAULT, 5.0, 'stage fault')
    assert watch.stage.fault.startswith('axis x: no state for')


def stall_x_mid_move(rig, pids):
    """
    Move x 2 mm (y holds) and stop the processes ``pids`` with SIGSTOP for 2 s mid-move.

    Returns x's and y's setpoints before the move, x's setpoint at the stop (of its newest
    state stamped before the SIGSTOP), the job's result and the time of the resume (SIGCONT,
    in reverse order).
    """
    nodes, watch, stage = rig
    x0, y0 = watch.latest('x').setpoint, watch.latest('y').setpoint
    job = stage.move_to_async(x0 + 2e-3, y0).wait_accepted(WAIT)
    started(watch, 'x', by=2e-4, since=x0)
    stopped = time.time()
    for pid in pids:
        os.kill(pid, signal.SIGSTOP)
    try:
        res = outcome(job, 5.0)
        time.sleep(2.0 - AXIS_TIMEOUT)
    finally:
        for pid in reversed(pids):
            os.kill(pid, signal.SIGCONT)
    resumed = time.time()
    # by stamp, once the states sent before the stop are in: this process can receive the
    # states late, and its newest one at the SIGSTOP can be from well before it
    watch.until(lambda: seconds(watch.latest('x').header.stamp) > resumed, 10.0,
                'a state sampled after resuming')
    with watch.lock:
        at_stop = [m.setpoint for _, m in watch.states['x']
                   if seconds(m.header.stamp) <= stopped][-1]
    return x0, y0, at_stop, res, resumed


def test_axis_stopped_for_2_s_does_not_move_on_the_aborted_job_when_it_resumes(rig):
    """
    SIGSTOP of x's node for 2 s mid-move: the stage aborts; x does not move on when resumed.

    x's control loop, a process of its own, runs on at most the points it already holds
    (the lookahead, as when the stage dies) and then holds; when the node resumes, x does
    not move any further.
    """
    nodes, watch, stage = rig
    _, _, at_stop, res, resumed = stall_x_mid_move(rig, [nodes['x'].proc.pid])
    assert res.status == 'aborted'
    assert res.message.startswith('axis x: no state for'), res.message
    # the first state stamped after the resume (stall_x_mid_move waits for it), not the
    # first received: a state published just before the SIGSTOP can still be in the node's
    # send queue and arrive after the resume, with the position of then
    with watch.lock:
        at_resume = next(m.setpoint for _, m in watch.states['x']
                         if seconds(m.header.stamp) > resumed)
    watch.until(lambda: watch.latest('x').mode == AxisState.MODE_HOLDING
                and watch.states['x'][-1][0] > time.time() - 0.05, 10.0, 'x holding')
    time.sleep(0.3)
    after = watch.latest('x').setpoint
    # nothing of the aborted job after the resume: at most the controlled stop (at 1 mm/s
    # and 0.05 m/s^2: 10 um) if the loop was still on the stream when the stop came in
    assert abs(after - at_resume) <= 11e-6, (at_resume, after)
    # during the stop the loop ran no further than the stream it held: the lookahead at
    # 1 mm/s (the stop point is the newest state stamped before the SIGSTOP, 10 ms old at
    # 100 Hz, more if best-effort lost some)
    assert after - at_stop <= LOOKAHEAD * 1e-3 + 30e-6, (at_stop, after)


def loop_pid(nodes, axis):
    """Return the pid of an axis node's loop process (its one child)."""
    children = child_pids(nodes[axis].proc.pid)
    assert len(children) == 1, children
    return children[0]


def test_axis_node_and_loop_stopped_for_2_s_then_the_next_move_starts_from_the_stop(rig):
    """
    SIGSTOP of x's node *and* its loop for 2 s mid-move: the stage aborts; the next move works.

    On resume the loop catches up (up to 1 s) on the points it holds, then pauses its time
    base; the node then works through the chunks and the stop queued for it. The next job
    plans only once x reports its own stop carried out, so it starts from where x stopped,
    not from a hold that chunks still queued for x then move on from.
    """
    nodes, watch, stage = rig
    x0, y0, at_stop, res, resumed = stall_x_mid_move(
        rig, [nodes['x'].proc.pid, loop_pid(nodes, 'x')])
    assert res.status == 'aborted'
    assert res.message.startswith('axis x: no state for'), res.message
    # x's states are late while its loop catches up, and the stage refuses jobs until a
    # second of them has come in on time (max_clock_offset): wait for that, as a lab
    # script would on that refusal
    watch.until(lambda: seconds(watch.latest('x').header.stamp) > resumed + 1.2
                and watch.latest('x').mode == AxisState.MODE_HOLDING, 10.0,
                'x holding, on time')
    result = stage.move_to(x0, y0)   # raises unless it succeeded
    assert result.success
    x = watch.latest('x')
    assert x.setpoint == pytest.approx(x0, abs=1e-12) and abs(x.position - x0) <= 1e-7
    # x reports the stop the stage sent it for the move back (stamped on the stage's clock)
    assert seconds(x.stop_stamp) > resumed
    # x ran no further than the stream it held: the lookahead at 1 mm/s
    assert seen_max(watch, 'x') - at_stop <= LOOKAHEAD * 1e-3 + 30e-6


def seen_max(watch, axis):
    """Return the largest setpoint of the axis' states received so far."""
    with watch.lock:
        return max(m.setpoint for _, m in watch.states[axis])


def test_stage_stopped_near_a_profile_end_never_reports_a_false_success(rig):
    nodes, watch, stage = rig
    outcomes = []
    for trial in range(3):
        t, xs, ys = ramp(watch, 200e-6 if trial % 2 == 0 else -200e-6)
        job = stage.follow_async((t, xs, ys)).wait_accepted(WAIT)
        started(watch, 'y')
        # the profile started about now: stop the stage 0.55 s before its end, for 0.7 s
        time.sleep(max(0.0, t[-1] - 0.55 - 0.05))
        pause_process(nodes['stage'].proc.pid, 0.7)
        res = outcome(job, 20.0)
        time.sleep(0.2)
        y = watch.latest('y')
        if res.status == 'succeeded':
            assert y.setpoint == pytest.approx(ys[-1], abs=1e-12)
            assert abs(y.position - ys[-1]) <= 1e-7
        else:
            assert res.message
        outcomes.append((res.status, res.message, y.setpoint - ys[-1]))
        watch.until(lambda: watch.stage.mode == StageState.MODE_HOLDING, 10.0, 'holding')
    print(outcomes)


@pytest.mark.parametrize('rig', [{'lookahead': 1.5}], indirect=True)
def test_stage_stopped_for_1_s_mid_move_rides_it_out_with_a_lookahead_over_1_s(rig):
    """
    SIGSTOP of the stage for 1 s mid-move, with a lookahead of 1.5 s: the move succeeds.

    The 1 s is how long Fast DDS holds a process whose message meets a shared-memory port
    locked by a process that died or stopped; the axes run on the points they hold, and the
    stage, resumed, streams on from where it was and judges the axes on fresh states.
    """
    nodes, watch, stage = rig
    x0, y0 = watch.latest('x').setpoint, watch.latest('y').setpoint
    job = stage.move_to_async(x0 + 2e-3, y0).wait_accepted(WAIT)
    started(watch, 'x', by=2e-4, since=x0)
    pause_process(nodes['stage'].proc.pid, 1.0)
    res = outcome(job, 10.0)
    assert res.status == 'succeeded', res.message
    x = watch.latest('x')
    assert x.setpoint == pytest.approx(x0 + 2e-3, abs=1e-12)
    assert abs(x.position - (x0 + 2e-3)) <= 1e-7


def test_stage_killed_mid_profile_the_axes_hold_within_the_lookahead(rig):
    nodes, watch, stage = rig
    t, xs, ys = ramp(watch, 300e-6, 3.0)
    stage.follow_async((t, xs, ys)).wait_accepted(WAIT)
    started(watch, 'y')
    time.sleep(0.5)
    nodes['stage'].proc.kill()
    killed = time.time()
    time.sleep(LOOKAHEAD + 1.0)
    # judged on y's states up to 1 s after the kill, once they are here (this process may
    # receive them late)
    watch.until(lambda: seconds(watch.latest('y').header.stamp) > killed + LOOKAHEAD + 0.5,
                10.0, 'y states after the lookahead')
    with watch.lock:
        seen = [(rx, m) for rx, m in watch.states['y'] if rx >= killed - 0.01]
    stamps = np.array([seconds(m.header.stamp) for _, m in seen])
    sp = np.array([m.setpoint for _, m in seen])
    moving = np.flatnonzero(np.abs(np.diff(sp)) > 0.0)
    last_change = stamps[moving[-1] + 1] if moving.size else stamps[0]
    assert last_change - killed <= LOOKAHEAD + 0.05, last_change - killed
    assert seen[-1][1].mode == AxisState.MODE_HOLDING
