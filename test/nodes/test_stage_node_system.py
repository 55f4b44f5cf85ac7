"""
The stage node against the INSTALLED axis and stage executables, as processes, over DDS.

One set of node processes (x, y: simulated backends; stage) for the whole module, started
launch-free by :mod:`piezoworm_ros.lab.launch_free`. The tests run in file order: the
nanometre-scale profile comes first, from the axes' start-up state (extender mid-stroke, as
in the core benchmark), and the axis-fault test comes last. Every wait is bounded.

Goals, cancels and ``/stage/stop`` go through :class:`piezoworm_ros.lab.client.StageClient`, the
one way to drive the stage from Python; the tests' own node only watches (states,
diagnostics, samples), publishes on the topic interfaces and sets parameters.
"""
import math
import time

from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
from piezoworm_interfaces.msg import AxisSamples, AxisState, StageState
from piezoworm_ros.core.control.metrics import pooled_rms, rms, tracking_error
from piezoworm_ros.core.planning.paper_profiles import regime_profile
from piezoworm_ros.core.planning.planner import MoveLimits, time_parameterise_path, TimedProfile
from piezoworm_ros.lab.launch_free import stage_node_set
from piezoworm_ros.ros.stamps import seconds, to_duration, to_time
import pytest
from support.observers import (check_every_bad_input_is_refused, outcome, regime, rejected,
                               StageObserver, stamp, trajectory, WAIT)
from support.paths import CONFIG
from support.processes import assert_exited_cleanly, pause_process
from support.ros import received
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

pytestmark = pytest.mark.system

AXIS_RATE = 100.0    # Hz, axis state rate used here (the default; less load)
SYNC_SLACK = 0.03     # s, see test_coordinated_move_starts_and_arrives_together


@pytest.fixture(scope='module')
def stage_nodes(tmp_path_factory):
    """Describe the x, y and stage processes (module scope; started by ``stage``)."""
    from piezoworm_ros.core.model.params import AxisParameters
    from piezoworm_ros.core.simulation import lower_axis_plant
    axis_parameters = {axis: {'state_rate_hz': AXIS_RATE} for axis in ('x', 'y')}
    # x carries y, as in the core's StageSimulation
    axis_parameters['x']['plant.slide_mass'] = lower_axis_plant(AxisParameters()).slide_mass
    return stage_node_set(CONFIG, axis_parameters=axis_parameters,
                          log_dir=tmp_path_factory.mktemp('stage_nodes'))


@pytest.fixture(scope='module')
def stage(stage_nodes):
    nodes = stage_nodes
    client = None
    try:
        # the tests' participants first, matched as the nodes come up: made after, they
        # took ~3 s more to see the nodes (DDS discovery)
        client = StageObserver()
        nodes.start()
        client.until(lambda: client.stage and all(client.axis[a] for a in 'xy'),
                     what='states at the client')
        client.client.wait_ready(WAIT)   # the actions and ~/stop discovered once, here
        time.sleep(2.0)  # let the fresh nodes settle before the first (nm) profile
        yield client
    finally:
        if client is not None:
            client.close()
        statuses = nodes.stop()
    assert_exited_cleanly(nodes, statuses)


@pytest.fixture(autouse=True)
def no_axis_left_in_fault(request):
    """
    After each test: an axis left in fault fails that test (at teardown) and is reset.

    So one failure does not take the following tests with it.
    """
    yield
    if 'stage' not in request.fixturenames:
        return
    client = request.getfixturevalue('stage')
    faults = {a: client.latest(a).fault for a in 'xy'
              if client.latest(a).mode == AxisState.MODE_FAULT}
    for a in faults:
        client.set_parameter(a, 'sim.load_force', 0.0)
        client.reset_fault(a)
    assert not faults, f'the test left axes in fault (now reset): {faults}'


def in_process_rms(times, xs, ys):
    """RMS of eq. 11 of the same profile on the core's StageSimulation (10 kHz, from rest)."""
    from piezoworm_ros.core.model.params import AxisParameters
    from piezoworm_ros.core.simulation import StageSimulation
    params = AxisParameters()
    prof = TimedProfile(times, np.column_stack([xs, ys]))
    t = np.arange(0.0, times[-1] + 1e-12, params.sample_time)
    ref = prof.sample(t)
    sim = StageSimulation(params, params, seed=0)
    tx, ty = sim.run(ref[0] - ref[0][0], ref[1] - ref[1][0])
    return rms(tracking_error(tx.error, ty.error))


def event_window(t, after):
    """(last sample time before, first sample time at) the first sample where ``after``."""
    k = int(np.flatnonzero(after)[0])
    return (t[k - 1] if k > 0 else -math.inf), t[k]


def failure(job, timeout=WAIT):
    """Wait for ``job`` to end unsuccessfully; the stage's Result (its status, its message)."""
    res = outcome(job, timeout)
    assert not res.success, f'{job.what} {res.status}: {res.message}'
    return res


# ----------------------------------------------------------------------------- tests

def test_nanometre_profile_tracks_without_a_clamp_switch(stage, bench):
    """
    Three runs of the 0.2 s, 200 nm circle, pooled as the demo pools five.

    One run has about 20 states per axis at 100 Hz, and far fewer get paired on a loaded
    machine.
    """
    stage.holding()
    before = {a: stage.latest(a).switch_count for a in 'xy'}
    runs = []
    for _ in range(3):
        res = stage.client.follow(regime('nm', stage.here()))   # raises unless it succeeded
        assert res.duration == pytest.approx(0.2, abs=1e-3)
        assert res.max_error >= res.rms_error
        runs.append((res.rms_error, res.samples))
    after = {a: stage.latest(a).switch_count for a in 'xy'}
    assert after == before, 'a clamp switched during a 200 nm circle'
    samples = sum(n for _, n in runs)
    assert samples >= 10, runs
    pooled = pooled_rms([r for r, _ in runs], [n for _, n in runs])
    # nanometre tracking; the demo compares it with the benchmark closely (more samples)
    assert pooled <= 2.0 * bench['nm']['rms_error_m'] + 2e-9, (runs, bench['nm'])


def test_coordinated_move_starts_and_arrives_together(stage):
    stage.holding()
    x0, y0 = stage.here()
    target = (x0 + 2e-4, y0 - 1e-4)
    mark = stage.mark()
    res = stage.client.move_to(*target)
    assert res.final_error <= 1e-7
    assert (res.final_x, res.final_y) == pytest.approx(target, abs=1e-7)
    try:
        stage.until(lambda: stage.here() == pytest.approx(target, abs=1e-12), 5.0, 'arrived')
    except AssertionError as exc:
        raise AssertionError(f'{exc}: setpoints {stage.here()}, target {target}') from None
    seen = stage.since(mark)
    starts, ends = [], []
    for a, p0, p1 in (('x', x0, target[0]), ('y', y0, target[1])):
        t = np.array([stamp(m) for m in seen[a]])
        sp = np.array([m.setpoint for m in seen[a]])
        starts.append(event_window(t, np.abs(sp - p0) > 1e-9))
        ends.append(event_window(t, np.abs(sp - p1) < 1e-9))
    # the axes' start (arrival) windows overlap: they start (arrive) together on the axes'
    # time base (state stamps), to within the state sampling and SYNC_SLACK (an axis loop
    # that falls behind pauses its time base, which shifts its stamps against the stream)
    for (a0, a1), (b0, b1) in (starts, ends):
        assert a0 - SYNC_SLACK <= b1 and b0 - SYNC_SLACK <= a1, (starts, ends)


def stage_states_in_a_second(stage):
    """Count the stage's states stamped in the next second of its clock."""
    # counted by stamp over one second of the stage's clock, once that second has arrived:
    # this process's executor can fall behind its subscriptions on a loaded machine
    start = time.time()
    stage.until(lambda: stamp(stage.stage_state()) > start + 1.0, 10.0, 'a second of states')
    with stage.lock:
        stamps = [stamp(m) for m in stage.stage]
    return [t for t in stamps if start <= t < start + 1.0]


def test_stage_state_at_its_rate(stage):
    # at rest the stage slows to idle_rate_hz (10 Hz in stage.yaml); without it, the full rate
    result = stage.set_parameter('stage', 'idle_rate_hz', 0.0)
    assert result.successful, result.reason
    try:
        in_window = stage_states_in_a_second(stage)
        assert len(in_window) >= 0.6 * 50.0, np.diff(in_window)  # state_rate_hz 50
    finally:
        assert stage.set_parameter('stage', 'idle_rate_hz', 10.0).successful
    time.sleep(0.6)   # at rest for IDLE_AFTER
    resting = stage_states_in_a_second(stage)
    assert 0.6 * 10.0 <= len(resting) <= 2 * 10.0, np.diff(resting)
    st = stage.stage_state()
    assert st.mode == StageState.MODE_HOLDING and st.fault == ''
    assert st.x == stage.latest('x').position or abs(st.x - stage.latest('x').position) < 1e-6


def test_circle_profile_rms_within_the_core_benchmark(stage, bench):
    stage.holding()
    began = time.monotonic()
    job = stage.client.follow_async(regime('um', stage.here()))
    res = job.result()
    elapsed = time.monotonic() - began
    feedback = job.feedback_history()
    assert len(feedback) >= 10.0 * 0.8 * elapsed, (len(feedback), elapsed)  # >= 10 Hz
    # the final feedback (progress 1) is sent before the result, on another channel
    stage.until(lambda: job.feedback().progress == pytest.approx(1.0, abs=1e-6), 2.0,
                'final feedback')
    b = bench['um']['rms_error_m']
    assert res.rms_error <= 1.1 * b, (res.rms_error, b)
    assert res.samples >= 100


def test_polyline_profile_rms_within_the_core_simulation_of_it(stage):
    stage.holding()
    x0, y0 = stage.here()
    side, t_side = 20e-6, 1.0
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]) * side
    # 25 points per side: a straight polyline with rests at the corners
    times, pts = [], []
    for k in range(4):
        for s in np.linspace(0.0, 1.0, 26)[:-1] if k < 3 else np.linspace(0.0, 1.0, 26):
            u = 0.5 - 0.5 * math.cos(math.pi * s)  # rest at each corner
            times.append((k + s) * t_side)
            pts.append(corners[k] + u * (corners[k + 1] - corners[k]))
    times, pts = np.array(times), np.array(pts)
    expected = in_process_rms(times, pts[:, 0], pts[:, 1])
    res = stage.client.follow((times, x0 + pts[:, 0], y0 + pts[:, 1]))
    assert res.rms_error <= 1.1 * expected + 2e-9, (res.rms_error, expected)
    stage.until(lambda: stage.here() == pytest.approx((x0, y0), abs=1e-12), 5.0, 'back')


def test_path_at_a_speed(stage):
    stage.holding()
    speed = 5e-5
    assert stage.set_parameter('stage', 'path_speed', speed).successful
    x0, y0 = stage.here()
    verts = np.array([[x0, y0], [x0 + 3e-5, y0], [x0 + 3e-5, y0 + 3e-5]])
    limits = [MoveLimits(1e-3, 1e-2, 1.0)] * 2
    expected = time_parameterise_path(verts, speed, limits).duration
    msg = Path()
    for vx, vy in verts:
        pose = PoseStamped()
        pose.pose.position.x, pose.pose.position.y = float(vx), float(vy)
        msg.poses.append(pose)
    mark = stage.mark()
    stage.path_pub.publish(msg)
    stage.until(lambda: stage.stage_state().mode == StageState.MODE_PROFILE, 5.0, 'profile')
    stage.until(lambda: stage.stage_state().mode == StageState.MODE_HOLDING, expected + 10,
                'path done')
    stage.until(lambda: stage.here() == pytest.approx((x0 + 3e-5, y0 + 3e-5), abs=1e-12),
                5.0, 'at the last pose')
    seen = stage.since(mark)
    t = np.array([stamp(m) for m in seen['x']])
    sx = np.array([m.setpoint for m in seen['x']])
    ty = np.array([stamp(m) for m in seen['y']])
    sy = np.array([m.setpoint for m in seen['y']])
    start = event_window(t, np.abs(sx - x0) > 1e-10)
    end = event_window(ty, np.abs(sy - (y0 + 3e-5)) < 1e-10)
    # the duration lies between the shortest and the longest reading the samples allow
    assert end[0] - start[1] - SYNC_SLACK <= expected <= end[1] - start[0] + SYNC_SLACK, (
        start, end)
    dt = np.diff(t)
    vx = np.abs(np.diff(sx))[dt > 1e-4] / dt[dt > 1e-4]
    assert vx.max() <= speed * 1.1


def test_new_goal_preempts_the_active_one(stage):
    stage.holding()
    x0, y0 = stage.here()
    first = stage.client.move_to_async(x0 + 2e-3, y0, max_velocity=5e-4).wait_accepted(WAIT)
    stage.until(lambda: stage.latest('x').setpoint > x0 + 2e-5, 10.0, 'moving')
    res = stage.client.move_to(x0, y0 + 1e-5)   # raises unless it succeeded
    old = failure(first)
    assert old.status == 'aborted'
    assert 'preempted' in old.message
    assert (res.final_x, res.final_y) == pytest.approx((x0, y0 + 1e-5), abs=1e-7)


def test_cancel_stops_both_axes_controlled(stage):
    stage.holding()
    x0, y0 = stage.here()
    job = stage.client.move_to_async(x0 + 2e-3, y0 + 2e-3, max_velocity=5e-4).wait_accepted(WAIT)
    stage.until(lambda: stage.latest('x').setpoint > x0 + 5e-5, 10.0, 'moving')
    res = job.cancel(WAIT)
    assert res.status == 'canceled'
    assert 'canceled' in res.message
    stage.holding()
    here = stage.here()
    time.sleep(0.3)
    assert stage.here() == here  # holds
    assert 1e-5 < here[0] - x0 < 1.5e-3  # stopped on the way, not at the goal


def test_stop_service_aborts_the_goal(stage):
    stage.holding()
    x0, y0 = stage.here()
    job = stage.client.move_to_async(x0 - 1e-3, y0, max_velocity=5e-4).wait_accepted(WAIT)
    stage.until(lambda: stage.latest('x').setpoint < x0 - 2e-5, 10.0, 'moving')
    answer = stage.client.stop()   # raises if the stage answers it failed
    assert answer.success, answer.message
    res = failure(job)
    assert res.status == 'aborted'
    assert 'stopped by ~/stop' in res.message
    stage.holding()


def test_every_bad_input_is_refused_with_a_message_and_nothing_moves(stage):
    check_every_bad_input_is_refused(stage)


def test_profile_stamped_in_the_future_starts_at_its_stamp(stage):
    """
    header.stamp 2 s ahead: the setpoint leaves the first point within 1 ms of the stamp.

    Seen in the axes' every-sample stream (a ramp: the first sample off it is the start).
    """
    stage.holding()
    x0, y0 = stage.here()
    with received(AxisSamples, '/y/samples') as (samples, lock):
        # matched before the profile is sent: its first samples must not be missed
        stage.until(lambda: len(samples) > 0, 10.0, '/y/samples received')
        t = np.linspace(0.0, 0.5, 501)
        msg = trajectory(t, np.full(t.size, x0), y0 + 20e-6 * t / 0.5)
        start = time.time() + 2.0
        msg.header.stamp = to_time(start)
        stage.client.follow(msg)   # raises unless it succeeded
        # the result can overtake the samples on their way to this process
        end = start + 0.5

        def at_end():
            with lock:
                return samples and seconds(samples[-1].header.stamp) >= end
        stage.until(at_end, 15.0, "the samples of the profile's end")
        with lock:
            kept = list(samples)
    times = np.concatenate([seconds(m.first_sample_time) + m.sample_period
                            * np.arange(len(m.setpoint)) for m in kept])
    setpoint = np.concatenate([np.asarray(m.setpoint) for m in kept])
    first_off = times[np.argmax(np.abs(setpoint - y0) > 1e-12)]
    print(f'first sample off the first point {(first_off - start) * 1e3:+.3f} ms from the stamp')
    assert abs(first_off - start) <= 1e-3, first_off - start


def test_profile_stamped_wholly_in_the_past_is_rejected(stage):
    t = np.linspace(0.0, 0.5, 51)
    x0, y0 = stage.here()
    msg = trajectory(t, np.full(t.size, x0), np.full(t.size, y0))
    msg.header.stamp = to_time(time.time() - 5.0)
    n = len(stage.diagnostics)
    rejected(lambda: stage.client.follow(msg))
    stage.until(lambda: 'ended' in stage.last_refusal(n), 5.0, 'refusal shown')


def test_a_far_future_trajectory_on_an_axis_does_not_lock_the_stage_out(stage):
    """
    /x/trajectory stamped 1000 s ahead leaves x tracking (waiting for it).

    The next stage job stops it first (dropping those points) and runs.
    """
    stage.holding()
    x0, y0 = stage.here()
    pub = stage.x_trajectory_pub
    stage.until(lambda: pub.get_subscription_count() > 0, 5.0, '/x/trajectory subscriber')
    msg = JointTrajectory(joint_names=['x'])
    msg.header.stamp = to_time(time.time() + 1000.0)
    msg.points = [JointTrajectoryPoint(positions=[x0], time_from_start=to_duration(0.0)),
                  JointTrajectoryPoint(positions=[x0 + 1e-6], time_from_start=to_duration(1.0))]
    pub.publish(msg)
    stage.until(lambda: stage.latest('x').mode == AxisState.MODE_TRACKING, 5.0, 'pending')
    stage.client.move_to(x0 + 1e-5, y0)   # each raises unless it succeeded
    stage.client.move_to(x0, y0)


def test_profile_topic_is_executed(stage):
    stage.holding()
    x0, y0 = stage.here()
    t, x, y = regime_profile(10e-6, 200.0, duration=1.0)
    stage.profile_pub.publish(trajectory(t, x0 + x, y0 + y))
    stage.until(lambda: stage.stage_state().mode == StageState.MODE_PROFILE, 5.0, 'profile')
    stage.until(lambda: stage.stage_state().mode == StageState.MODE_HOLDING, 10.0, 'done')
    st = stage.stage_state()
    assert 0.0 < st.rms_error < 1e-6
    stage.until(lambda: stage.here() == pytest.approx((x0, y0), abs=1e-12), 5.0, 'back')


def test_a_stalled_axis_aborts_the_move_off_plan_and_the_stage_recovers(stage, stage_nodes):
    """
    A stalled axis aborts the move off plan, and the stage recovers.

    x's node process stopped for 1.5 s mid-move: its loop (a process of its own) runs the
    points it holds, 1.3 s (the job's lookahead), then holds; the chunks that come in after
    the stall are stale or do not join, so x stays behind; the stage sees it off the plan,
    aborts with the reason, stops both axes, and the next goal works. (axis_timeout and
    lone_axis_timeout 2 s for this job: a lost axis is test_stage_node_faults_system's.)

    The lookahead outlasts a freeze of y's node: a process stopped while it writes to a
    reader's Fast DDS shared-memory port holds that port's lock, y's next message to the
    same reader (the stage) waits 1 s for it, and rclpy holds the GIL meanwhile, so y takes
    in no chunk for 1 s. With the default 0.5 s y ran dry and was named off the plan in
    about one trial in 12 (with the defaults the stage names the silent x before that). A
    longer stop is no better: after a 2.5 s stop Fast DDS gave up x's port for good in one
    trial of 12, and x never heard the stage again.
    """
    stage.holding()
    x0, y0 = stage.here()
    settings = (('axis_timeout', 2.0, 0.45), ('lone_axis_timeout', 2.0, 0.35),
                ('lookahead', 1.3, 0.5))
    for name, value, _ in settings:
        assert stage.set_parameter('stage', name, value).successful
    try:   # accepted: the job is created, with the settings
        # 6.7 s long: this process may see the motion start a second or two late, and the
        # stall must still come mid-move
        job = stage.client.move_to_async(x0 + 3e-3, y0 + 1.5e-3,
                                         max_velocity=5e-4).wait_accepted(WAIT)
    finally:   # a job keeps the settings it was created with
        for name, _, default in reversed(settings):
            assert stage.set_parameter('stage', name, default).successful
    stage.until(lambda: stage.latest('x').setpoint > x0 + 5e-5, 10.0, 'moving')
    pause_process(stage_nodes['x'].proc.pid, 1.5)
    res = failure(job)
    assert res.status == 'aborted'
    assert 'axis x is off the streamed plan' in res.message, res.message
    stage.holding()
    stage.client.move_to(x0, y0)   # raises unless it succeeded


def test_axis_fault_during_a_profile_aborts_with_the_reason(stage):
    """Last test of the module: the overloaded simulated slide slides away in the fault."""
    stage.holding()
    x0, y0 = stage.here()
    job = stage.client.follow_async(regime('um', (x0, y0))).wait_accepted(WAIT)
    time.sleep(0.5)
    try:
        assert stage.set_parameter('x', 'sim.load_force', 20.0).successful
        stage.until(lambda: stage.latest('x').mode == AxisState.MODE_FAULT, 10.0, 'x fault')
    finally:   # off again at once: the unclamped slide slides while the load is on
        stage.set_parameter('x', 'sim.load_force', 0.0)
    res = failure(job, 10.0)
    assert res.status == 'aborted'
    # the load drags x's setpoint off the plan (its loop falls behind) before the
    # following error faults it: either is the reason, naming x
    assert res.message.startswith(('axis x fault', 'axis x is off the streamed plan')), \
        res.message
    stage.until(lambda: stage.stage_state().mode == StageState.MODE_FAULT, 5.0, 'stage fault')
    assert stage.stage_state().fault.startswith('axis x fault')
    stage.until(lambda: stage.latest('y').mode == AxisState.MODE_HOLDING, 5.0, 'y stopped')
    # a goal while x is faulted is rejected with the reason
    n = len(stage.diagnostics)
    rejected(lambda: stage.client.move_to(x0, y0))
    stage.until(lambda: 'axis x fault' in stage.last_refusal(n), 5.0, 'refusal shown')
    # after the reset the stage holds again
    stage.until(lambda: abs(stage.latest('x').velocity) < 1e-6, 5.0, 'x at rest')
    answer = stage.reset_fault('x')
    assert answer.success, answer.message
    reset_at = time.time()   # the axes stamp their states with the system (ROS) clock
    stage.until(lambda: stamp(stage.latest('x')) > reset_at
                and stage.latest('x').mode == AxisState.MODE_HOLDING, 5.0, 'x holding again')
    stage.holding()
