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
import threading
import time

from conftest import assert_exited_cleanly, outcome, received, REPO_ROOT, Spinners, stop_process
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
import numpy as np
from piezoworm_interfaces.msg import AxisSamples, AxisState, StageState
from piezoworm_ros.core.control.metrics import pooled_rms, rms, tracking_error
from piezoworm_ros.core.planning.paper_profiles import regime_profile
from piezoworm_ros.core.planning.planner import MoveLimits, time_parameterise_path, TimedProfile
from piezoworm_ros.lab.client import StageClient, StageClientError
from piezoworm_ros.lab.launch_free import NodeSet
from piezoworm_ros.ros.context import events_executor
from piezoworm_ros.ros.stamps import seconds, to_duration, to_time
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

pytestmark = pytest.mark.system

CONFIG = REPO_ROOT / 'config' / 'stage.yaml'
AXIS_RATE = 200.0    # Hz, axis state rate used here (the default; less load)
WAIT = 30.0          # s, bound on goal acceptance, results after their planned duration
PROFILE_RATE = 1000.0
SYNC_SLACK = 0.03     # s, see test_coordinated_move_starts_and_arrives_together


def trajectory(times, xs, ys, names=('x', 'y')):
    msg = JointTrajectory(joint_names=list(names))
    msg.points = [JointTrajectoryPoint(positions=[float(a), float(b)],
                                       time_from_start=to_duration(float(t)))
                  for t, a, b in zip(times, xs, ys)]
    return msg


def stamp(msg):
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


class Observer:
    """
    The tests' node in its own context, spun by an events executor in a thread.

    It watches and publishes on the topic interfaces; ``client`` (a StageClient, without
    an axis-state subscription of its own) drives. This process shares two cores with the
    five it tests: with a multi-threaded executor and the client's subscriptions to both
    axes' 200 Hz states as well, it took 33-39 % of a core.
    """

    def __init__(self, timeout=WAIT, use_sim_time=False):
        self.context = Context()
        rclpy.init(context=self.context)
        # on the clock the nodes stamp with: the system's, or (use_sim_time) /clock
        self.node = rclpy.create_node(
            'stage_system_test', context=self.context,
            parameter_overrides=[Parameter('use_sim_time', value=use_sim_time)])
        self.lock = threading.Lock()
        self.axis = {'x': [], 'y': []}
        self.stage = []
        self.diagnostics = []
        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT)
        for a in ('x', 'y'):
            self.node.create_subscription(AxisState, f'/{a}/state',
                                          lambda m, a=a: self._add(self.axis[a], m), qos)
        self.node.create_subscription(StageState, '/stage/state',
                                      lambda m: self._add(self.stage, m), 50)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 50)
        self.profile_pub = self.node.create_publisher(JointTrajectory, '/stage/profile', 10)
        self.path_pub = self.node.create_publisher(Path, '/stage/path', 10)
        # Publishers and subscriptions live as long as the node: rclpy's executor thread
        # dies (InvalidHandle, ros2/rclpy#1142) when one is destroyed while it builds its
        # wait set, and every later wait of the module then fails.
        self.x_trajectory_pub = self.node.create_publisher(JointTrajectory, '/x/trajectory', 10)
        self.executor = events_executor(self.context)
        self.executor.add_node(self.node)
        self.spinners = Spinners(self.executor)
        self.client = StageClient(timeout=timeout, node_name='stage_system_client',
                                  axis_states=False)

    def _on_diag(self, msg):
        self._add(self.diagnostics, msg)

    def _add(self, store, msg):
        with self.lock:
            store.append(msg)
            if len(store) > 100000:
                del store[:50000]

    def close(self):
        self.client.close()
        self.spinners.close()
        self.node.destroy_node()
        self.context.try_shutdown()

    # -- helpers
    def wait(self, future, timeout=WAIT):
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.005)
        assert future.done(), f'no answer within {timeout} s'
        return future.result()

    def until(self, predicate, timeout=WAIT, what='condition'):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.01)
        raise AssertionError(f'{what} not reached within {timeout} s')

    def last_refusal(self, since=0):
        """Return the stage's 'last refusal' in the newest of /diagnostics[since:]."""
        with self.lock:
            arrays = list(self.diagnostics[since:])
        for arr in reversed(arrays):
            for st in arr.status:
                if st.name.startswith('stage'):
                    return {v.key: v.value for v in st.values}.get('last refusal', '')
        return ''

    def latest(self, axis):
        with self.lock:
            return self.axis[axis][-1]

    def stage_state(self):
        with self.lock:
            return self.stage[-1]

    def here(self):
        return self.latest('x').setpoint, self.latest('y').setpoint

    def mark(self):
        with self.lock:
            return {a: len(v) for a, v in self.axis.items()}

    def since(self, mark):
        with self.lock:
            return {a: list(v[mark[a]:]) for a, v in self.axis.items()}

    def holding(self):
        """Wait until the stage and both axes hold, seen in states stamped from now on."""
        # stamped after the call: this process can receive the states late, and a hold
        # between the runs of the previous test, received after it ended, is not this one
        now = self.node.get_clock().now().nanoseconds * 1e-9

        def still():
            faults = {a: self.latest(a).fault for a in 'xy'
                      if self.latest(a).mode == AxisState.MODE_FAULT}
            assert not faults, f'axis fault (an earlier test left it): {faults}'
            return (self.stage and self.stage_state().mode == StageState.MODE_HOLDING
                    and stamp(self.stage_state()) > now
                    and all(self.latest(a).mode == AxisState.MODE_HOLDING
                            and stamp(self.latest(a)) > now for a in 'xy'))
        try:
            self.until(still, what='stage and axes holding')
        except AssertionError as exc:   # what they showed instead
            with self.lock:
                seen = {a: (v[-1].mode, stamp(v[-1]), v[-1].setpoint)
                        for a, v in self.axis.items()}
                stage = (self.stage[-1].mode, stamp(self.stage[-1])) if self.stage else None
            raise AssertionError(f'{exc}: latest (mode, stamp, setpoint) {seen}, stage '
                                 f'(mode, stamp) {stage}, now {time.time():.3f}') from None

    def set_parameter(self, node, name, value):
        cli = self.node.create_client(SetParameters, f'/{node}/set_parameters')
        try:
            assert cli.wait_for_service(timeout_sec=WAIT)
            if isinstance(value, float):
                pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
            else:
                pv = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(value))
            req = SetParameters.Request(parameters=[ParameterMsg(name=name, value=pv)])
            return self.wait(cli.call_async(req)).results[0]
        finally:
            self.node.destroy_client(cli)

    def reset_fault(self, axis):
        """Call ``/<axis>/reset_fault``: an axis' own service (the stage has no reset)."""
        cli = self.node.create_client(Trigger, f'/{axis}/reset_fault')
        try:
            assert cli.wait_for_service(timeout_sec=WAIT)
            return self.wait(cli.call_async(Trigger.Request()))
        finally:
            self.node.destroy_client(cli)


@pytest.fixture(scope='module')
def stage_nodes(tmp_path_factory):
    """Start the x, y and stage processes (module scope; see ``stage``)."""
    return NodeSet(log_dir=tmp_path_factory.mktemp('stage_nodes'))


@pytest.fixture(scope='module')
def stage(stage_nodes):
    nodes = stage_nodes
    from piezoworm_ros.core.model.params import AxisParameters
    from piezoworm_ros.core.model.simulation import lower_axis_plant
    for axis in ('x', 'y'):
        params = {'state_rate_hz': AXIS_RATE}
        if axis == 'x':  # x carries y, as in the core's StageSimulation
            params['plant.slide_mass'] = lower_axis_plant(AxisParameters()).slide_mass
        nodes.add('axis_node', axis, params_file=CONFIG, parameters=params)
    nodes.add('stage_node', 'stage', params_file=CONFIG,
              ready_when=lambda m: m.mode == StageState.MODE_HOLDING)
    client = None
    try:
        nodes.start()
        client = Observer()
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


@pytest.fixture(scope='module')
def bench():
    """Compute the core benchmark's in-process regime figures (same code as piezoworm_bench)."""
    from piezoworm_ros.core.model.params import AxisParameters
    from piezoworm_ros.lab import bench as core_bench
    params = AxisParameters()
    return {s: core_bench.run_regime(params, s, quick=False)[0] for s in ('nm', 'um')}


def in_process_rms(times, xs, ys):
    """RMS of eq. 11 of the same profile on the core's StageSimulation (10 kHz, from rest)."""
    from piezoworm_ros.core.model.params import AxisParameters
    from piezoworm_ros.core.model.simulation import StageSimulation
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


def regime(scale, start):
    """Build the core's regime circle from ``start``: (t, x, y) for StageClient.follow."""
    t, x, y = regime_profile(scale, PROFILE_RATE)
    return t, start[0] + x, start[1] + y


def failure(job, timeout=WAIT):
    """Wait for ``job`` to end unsuccessfully; the stage's Result (its status, its message)."""
    res = outcome(job, timeout)
    assert not res.success, f'{job.what} {res.status}: {res.message}'
    return res


def rejected(request, what=''):
    """Call ``request`` (a StageClient call); assert the stage rejected the goal up front."""
    try:
        res = request()
    except StageClientError as exc:
        assert exc.result is not None and exc.result.status == 'rejected', (what, str(exc))
        return
    raise AssertionError(f'{what}: accepted, {res.status}: {res.message}')


# ----------------------------------------------------------------------------- tests

def test_nanometre_profile_tracks_without_a_clamp_switch(stage, bench):
    """
    Three runs of the 0.2 s, 200 nm circle, pooled as the demo pools five.

    One run has about 40 samples per axis at 200 Hz, and far fewer get paired on a loaded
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


BAD_PROFILES = [
    (('x', 'z'), [(0.0, 0, 0), (1.0, 1e-6, 0)], 'must name the axes'),
    (('x', 'y'), [(0.0, 0, 0)], 'at least 2 points'),
    (('x', 'y'), [(0.0, 0, 0), (1.0, math.inf, 0)], 'must be finite'),
    (('x', 'y'), [(0.0, 0, 0), (1.0, 1e-6, 0), (0.5, 0, 0)], 'strictly increasing'),
    (('x', 'y'), [(0.0, 0, 0), (1.0, 0.0, -0.03)], 'outside travel'),
    (('x', 'y'), [(0.0, 0, 0), (0.001, 1e-4, 0)], 'exceeding max_velocity'),
]
BAD_MOVES = [
    ({'x': math.nan, 'y': 0.0}, 'target x must be finite'),
    ({'x': 0.0, 'y': 0.026}, 'outside travel'),
    ({'x': 0.0, 'y': 0.0, 'max_velocity': -1e-3}, 'max_velocity must be'),
    ({'x': 0.0, 'y': 0.0, 'tolerance': math.nan}, 'tolerance must be'),
    ({'x': 0.0, 'y': 0.0, 'max_velocity': 1e-300}, 'max_velocity must be 0 (default)'),
]


def test_every_bad_input_is_refused_with_a_message_and_nothing_moves(stage):
    stage.holding()
    here = stage.here()
    # the profiles as messages (built here, not by the client, which refuses a non-finite
    # point before sending it): the stage's checks are under test
    goals = [(lambda msg=trajectory([p[0] for p in pts], [p[1] for p in pts],
                                    [p[2] for p in pts], names): stage.client.follow(msg),
              reason) for names, pts, reason in BAD_PROFILES]
    goals += [(lambda fields=fields: stage.client.move_to(**fields), reason)
              for fields, reason in BAD_MOVES]
    for request, reason in goals:
        n = len(stage.diagnostics)
        rejected(request, reason)
        stage.until(lambda: stage.last_refusal(n).endswith(reason) or reason in
                    stage.last_refusal(n), 5.0, f'refusal {reason!r} in /diagnostics')
    # topics: refused, counted in /diagnostics
    n = len(stage.diagnostics)
    stage.profile_pub.publish(trajectory([0.0, 1.0], [0, 1e-6], [0, 0], ('y', 'q')))
    stage.path_pub.publish(Path())
    for name, value, reason in (('lookahead', 0.05, 'twice chunk_period'),
                                ('axis_timeout', -1.0, 'axis_timeout'),
                                ('lone_axis_timeout', 1.0, 'must not exceed axis_timeout'),
                                ('path_speed', 'fast', 'type')):
        result = stage.set_parameter('stage', name, value)
        assert not result.successful and reason in result.reason, result.reason

    def refused():
        for arr in stage.diagnostics[n:]:
            for s in arr.status:
                kv = {v.key: v.value for v in s.values}
                if int(kv.get('refused messages', 0)) >= 2 and 'at least 2 poses' in kv.get(
                        'last refusal', ''):
                    return True
        return False
    stage.until(refused, 5.0, 'refusals counted in /diagnostics')
    time.sleep(0.2)
    assert stage.here() == here
    assert stage.stage_state().mode == StageState.MODE_HOLDING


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
        # the result can overtake the samples on their way to this process (once: the
        # newest sample received was 87 ms before the start when the result came)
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
    stop_process(stage_nodes['x'].proc.pid, 1.5)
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
