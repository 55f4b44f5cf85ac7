"""
The stage's timing seen from outside, over DDS: a topic profile's start, one axis node stopped.

One set of node processes (x, y: simulated backends; the stage; ``config/stage.yaml``) for the
module. The tests' own node (:class:`support.observers.StageObserver`) publishes on
``/stage/profile`` and receives the axes' states with their arrival times. x publishes its
states at the full rate at rest too (``idle_rate_hz`` 0), so that a gap in its stream is a gap
and not its idle rate.
"""
import gc
import time

import numpy as np
from piezoworm_interfaces.msg import AxisState
from piezoworm_ros.lab.launch_free import stage_node_set
from piezoworm_ros.ros.stamps import seconds
import pytest
from support.observers import outcome, StageObserver, stamp, trajectory, WAIT
from support.paths import CONFIG
from support.processes import assert_exited_cleanly, pause_process
from support.waiting import wait_for, wait_until
import yaml

pytestmark = [pytest.mark.system, pytest.mark.timing]

#: the stage's start_delay in the parameters file the nodes run with, s
START_DELAY = yaml.safe_load(CONFIG.read_text())['stage']['ros__parameters']['start_delay']
#: s, how much later than start_delay after its publish a topic profile may start moving
START_SLACK = 0.05
#: m, how far from its rest an axis' measured position must be to count as moving (a few
#: encoder steps of the simulated plant)
MOVED = 25e-9
#: s, the longest gap in the states of an axis whose node runs while another is stopped
STREAM_GAP = 0.05
#: s, how long the other axis node is stopped
PAUSE = 2.0


@pytest.fixture(scope='module')
def stage(tmp_path_factory):
    """Start x, y and the stage; the tests' StageObserver on them."""
    nodes = stage_node_set(CONFIG, axis_parameters={'x': {'idle_rate_hz': 0.0}},
                           log_dir=tmp_path_factory.mktemp('timing_nodes'))
    observer = None
    try:
        # the tests' participants first, matched as the nodes come up: made after, they
        # took ~3 s more to see the nodes (DDS discovery)
        observer = StageObserver()
        nodes.start()
        observer.until(lambda: observer.stage and all(observer.axis[a] for a in 'xy'),
                       what='states at the observer')
        observer.client.wait_ready(WAIT)
        observer.nodes = nodes
        yield observer
    finally:
        if observer is not None:
            observer.close()
        statuses = nodes.stop()
    assert_exited_cleanly(nodes, statuses)


def ramp(x0, y0, dx, dy, duration):
    """Build a JointTrajectory from (x0, y0) by (dx, dy) in ``duration`` s, 1 kHz points."""
    t = np.linspace(0.0, duration, int(round(duration * 1000)) + 1)
    return trajectory(t, x0 + dx * t / duration, y0 + dy * t / duration)


def first_moved(states, rest):
    """Return the first of ``states`` whose measured position is over MOVED from ``rest``."""
    return next((m for m in states if abs(m.position - rest) > MOVED), None)


def test_a_profile_topic_starts_moving_within_start_delay_of_its_publish(stage):
    """
    A zero-stamped profile on /stage/profile: x's first moved state within start_delay + 50 ms.

    Measured from the publish to the stamp of x's first state (the ROS time of its newest
    sample) whose position has left the rest, five times, there and back.
    """
    took = []
    for trial in range(5):
        stage.holding()
        x0, y0 = stage.here()
        rest = stage.latest('x').position
        msg = ramp(x0, y0, 50e-6 if trial % 2 == 0 else -50e-6, 0.0, 0.5)
        mark = stage.mark()
        published = time.time()
        stage.profile_pub.publish(msg)
        moved = wait_until(lambda: first_moved(stage.since(mark)['x'], rest), 5.0)
        assert moved, f'x did not move; the stage said:\n{stage.nodes["stage"].log(1500)}'
        took.append(stamp(moved) - published)
        end = msg.points[-1].positions[0]
        stage.until(lambda: abs(stage.latest('x').setpoint - end) < 1e-12, 10.0,
                    'x at the end of the profile')
    print('profile topic, publish to the first moved state of x: '
          + ', '.join(f'{1e3 * t:.1f}' for t in took) + f' ms (start_delay {START_DELAY} s)')
    assert max(took) <= START_DELAY + START_SLACK, took


def receipt_gaps(stage, axis, since, until):
    """Return the largest gap between arrivals of ``axis``' states in [since, until] (s)."""
    with stage.lock:
        arrivals = np.array([t for t in stage.arrivals[axis] if since <= t <= until])
    assert arrivals.size >= 2, f'no {axis} states between {since:.3f} and {until:.3f}'
    return float(np.diff(arrivals).max())


@pytest.mark.parametrize('during', ['rest', 'profile'])
def test_an_axis_node_stopped_for_2_s_leaves_the_other_axis_streaming(stage, during):
    """
    SIGSTOP of y's node for 2 s: x's states keep arriving without a gap over 50 ms.

    At rest, or while a profile moves both axes (the stage then aborts it, naming y, and
    stops x). After the SIGCONT the stage holds again and takes a move.
    """
    stage.holding()
    x0, y0 = stage.here()
    job = None
    if during == 'profile':
        job = stage.client.follow_async(ramp(x0, y0, 100e-6, 100e-6, 2.0)).wait_accepted(WAIT)
        wait_for(lambda: abs(stage.latest('y').setpoint - y0) > 5e-6, 'y moving', 10.0)
    # this process' own full collection (a module's worth of state messages: 90 ms on a
    # quiet machine, twice that beside the nodes) would read as a gap in x's arrivals
    gc.collect()
    gc.freeze()
    try:
        stopped = time.monotonic()
        pause_process(stage.nodes['y'].proc.pid, PAUSE)
        resumed, resumed_at = time.monotonic(), time.time()
    finally:
        gc.unfreeze()
    # the second before the stop shows what the machine gives when nothing is stopped
    baseline = receipt_gaps(stage, 'x', stopped - 1.0, stopped)
    gap = receipt_gaps(stage, 'x', stopped, resumed)
    assert gap <= STREAM_GAP, (f'x states {gap * 1e3:.1f} ms apart while y was stopped '
                               f'({baseline * 1e3:.1f} ms at most in the second before)')
    if job is not None:
        res = outcome(job, 10.0)
        assert res.status == 'aborted' and res.message.startswith('axis y: no state for'), \
            res.message
    # y is back: states sampled after the resume and on time, then the stage holds
    stage.until(lambda: seconds(stage.latest('y').header.stamp) > resumed_at + 1.2
                and stage.latest('y').mode == AxisState.MODE_HOLDING, 10.0, 'y on time')
    stage.holding()
    here = stage.here()
    result = stage.client.move_to(here[0] - 20e-6, here[1] - 20e-6)
    assert result.success, result.message
