"""
piezoworm_ros.lab.client.StageClient against the installed x, y and stage nodes, as processes.

One node set for the module (launch-free, simulated backends). Every method is used once
against the real nodes, plus a refused goal, a timeout, a cancel and a stage that is absent.
"""
import time

import numpy as np
from piezoworm_interfaces.msg import AxisState, StageState
from piezoworm_ros.lab.client import (Job, Result, StageClient, StageClientError,
                                      trajectory_from_arrays)
from piezoworm_ros.lab.launch_free import stage_node_set
import pytest
from support.paths import CONFIG
from support.processes import assert_exited_cleanly
from support.waiting import wait_for, wait_until

pytestmark = [pytest.mark.system, pytest.mark.timeout(300)]


@pytest.fixture(scope='module')
def stage(tmp_path_factory):
    nodes = stage_node_set(CONFIG, log_dir=tmp_path_factory.mktemp('client_nodes'))
    client = None
    try:
        # the client first, matched as the nodes come up: made after, it took ~3 s more to
        # see them (DDS discovery)
        client = StageClient(timeout=30.0)
        nodes.start()
        yield client
    finally:
        if client is not None:
            client.close()
        statuses = nodes.stop()
    assert_exited_cleanly(nodes, statuses)


def holding(stage):
    """Wait until the stage holds again; the current setpoints (x, y)."""
    def held():
        snap = stage.state()
        return snap if snap.stage.mode == StageState.MODE_HOLDING and all(
            s.mode == AxisState.MODE_HOLDING for s in snap.axes.values()) else None
    snap = wait_until(held, 30.0)
    if snap is None:
        raise AssertionError(f'stage not holding: {stage.state().mode_name}')
    return snap.axes['x'].setpoint, snap.axes['y'].setpoint


def wait_feedback(job):
    """Wait for the job's first feedback (within 30 s)."""
    wait_for(lambda: job.feedback() is not None, 'feedback', 30.0)
    return job.feedback()


def line_profile(start, length=2e-5, duration=1.0, rate=1000.0):
    t = np.arange(0.0, duration + 1e-9, 1.0 / rate)
    s = length * (1.0 - np.cos(np.pi * t / duration)) / 2.0
    return t, start[0] + s, start[1] - s


def test_wait_ready_and_state(stage):
    snap = stage.wait_ready(60.0)
    assert snap.stage.mode == StageState.MODE_HOLDING
    assert set(snap.axes) == {'x', 'y'}
    assert snap.mode_name == 'HOLDING'
    state = stage.state()
    assert state.axes['x'].axis == 'x' and state.axes['y'].axis == 'y'


def test_a_client_without_axis_states_moves_and_takes_no_axis_state(stage):
    x0, y0 = holding(stage)
    with StageClient(timeout=30.0, node_name='no_axis_states', axis_states=False) as lean:
        snap = lean.wait_ready(60.0)
        assert snap.stage.mode == StageState.MODE_HOLDING and snap.axes == {}
        topics = {sub.topic_name for sub in lean.node.subscriptions}
        assert '/stage/state' in topics
        assert not topics & {'/x/state', '/y/state'}, topics
        res = lean.move_to(x0 + 2e-6, y0)
        assert res.success and res.final_x == pytest.approx(x0 + 2e-6, abs=1e-7)
    stage.move_to(x0, y0)


def test_move_to_arrives_and_reports_figures(stage):
    x0, y0 = holding(stage)
    target = (x0 + 1e-4, y0 - 5e-5)
    res = stage.move_to(*target, max_velocity=5e-4, tolerance=2e-7)
    assert isinstance(res, Result) and res.success and res.status == 'succeeded'
    assert (res.final_x, res.final_y) == pytest.approx(target, abs=2e-7)
    assert res.final_error <= 2e-7
    assert res.elapsed > 0.1  # 100 um at <= 0.5 mm/s
    with pytest.raises(AttributeError, match='no figure'):
        res.rms_error


def test_move_to_async_gives_feedback_then_the_result(stage):
    x0, y0 = holding(stage)
    job = stage.move_to_async(x0 - 2e-4, y0)
    assert isinstance(job, Job)
    assert job.wait_accepted(30.0) is job
    assert wait_feedback(job).remaining >= 0.0
    res = job.result(30.0)
    assert job.done() and res.success
    assert res.final_x == pytest.approx(x0 - 2e-4, abs=1e-7)


@pytest.mark.parametrize('form', ['arrays', 'rows', 'trajectory'])
def test_follow_a_profile_in_each_form(stage, form):
    start = holding(stage)
    t, x, y = line_profile(start)
    profile = {'arrays': (t, x, y), 'rows': np.column_stack([t, x, y]),
               'trajectory': trajectory_from_arrays(t, x, y)}[form]
    res = stage.follow(profile)
    assert res.success, res.message
    assert res.duration == pytest.approx(1.0, abs=1e-3)
    assert res.samples > 10
    assert 0.0 < res.rms_error <= res.max_error < 2e-6


def test_follow_path_travels_a_square(stage):
    x0, y0 = holding(stage)
    side = 1e-5
    points = np.array([[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side],
                       [x0, y0]])
    res = stage.follow_path(points, speed=1e-4)
    assert res.success, res.message
    assert res.duration >= 4 * side / 1e-4  # four sides at <= 0.1 mm/s, stopping at corners
    assert res.samples > 10
    after = holding(stage)
    assert after == pytest.approx((x0, y0), abs=1e-9)


def test_a_refused_goal_raises_with_the_stage_reason(stage):
    holding(stage)
    with pytest.raises(StageClientError, match='travel') as exc:
        stage.move_to(1.0, 0.0)  # 1 m: beyond the 25 mm soft travel
    assert exc.value.result is not None
    assert exc.value.result.status == 'rejected' and not exc.value.result.success


def test_wait_accepted_raises_for_a_rejected_goal_with_the_stage_reason(stage):
    holding(stage)
    job = stage.move_to_async(1.0, 0.0)  # beyond the soft travel
    with pytest.raises(StageClientError, match='travel') as exc:
        job.wait_accepted(30.0)
    assert exc.value.result is not None and exc.value.result.status == 'rejected'
    assert job.done()
    with pytest.raises(StageClientError, match='travel'):
        job.result(0.0)


def test_the_feedback_history_is_every_feedback_in_order(stage):
    start = holding(stage)
    job = stage.follow_async(line_profile(start))  # 1 s
    job.wait_accepted(30.0)
    assert not job.done()  # accepted, running: the profile takes 1 s
    res = job.result(30.0)
    assert res.success, res.message
    # the last feedback (progress 1) is sent before the result, on another channel
    deadline = time.monotonic() + 2.0
    while job.feedback().progress < 1.0 and time.monotonic() < deadline:
        time.sleep(0.01)
    history = job.feedback_history()
    assert history[-1] is job.feedback()
    progress = [f.progress for f in history]
    assert progress == sorted(progress) and progress[-1] == pytest.approx(1.0, abs=1e-6)
    assert len(history) >= 5, progress  # 10 Hz over the 1 s profile


def test_a_bad_profile_raises_before_anything_is_sent(stage):
    with pytest.raises(StageClientError, match='not finite'):
        stage.follow(([0.0, 1.0], [0.0, float('nan')], [0.0, 0.0]))
    with pytest.raises(StageClientError, match='one length'):
        stage.follow(([0.0, 1.0], [0.0], [0.0, 0.0]))


def test_a_timeout_raises_and_cancels_the_goal(stage):
    start = holding(stage)
    t, x, y = line_profile(start, duration=5.0)
    with pytest.raises(StageClientError, match='no result within 1 s'):
        stage.follow((t, x, y), timeout=1.0)
    # canceled: the stage stopped early in the 20 um line (at 1 s of 5 s: about 2 um along)
    x_end, _ = holding(stage)
    assert x_end - start[0] < 10e-6, (start, x_end)


def test_cancel_ends_the_goal_canceled(stage):
    start = holding(stage)
    job = stage.follow_async(line_profile(start, duration=5.0))
    wait_feedback(job)
    res = job.cancel()
    assert job.done()
    assert res.status == 'canceled' and not res.success
    with pytest.raises(StageClientError, match='canceled'):
        job.result(0.0)
    holding(stage)


def test_stop_aborts_the_running_job(stage):
    start = holding(stage)
    job = stage.follow_async(line_profile(start, duration=5.0))
    wait_feedback(job)
    res = stage.stop()
    assert res.success and res.status == 'done'
    with pytest.raises(StageClientError, match='aborted'):
        job.result(10.0)
    holding(stage)


def test_home_references_both_axes(stage):
    holding(stage)
    res = stage.home(max_velocity=1e-3, timeout=30.0)
    assert res.success, res.message
    assert 'homed x index at' in res.message and 'y index at' in res.message
    holding(stage)


def test_an_absent_stage_times_out_clearly():
    with StageClient(stage='no_such_stage', timeout=1.0) as client:
        began = time.monotonic()
        with pytest.raises(StageClientError, match='no action server'):
            client.wait_ready(1.0)
        with pytest.raises(StageClientError, match='no action server'):
            client.move_to(0.0, 0.0)
        assert time.monotonic() - began < 10.0
