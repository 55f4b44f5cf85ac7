"""
The system tests' own nodes, and the stage checks that more than one test file runs.

:class:`AxisClient` talks to one axis node; :class:`StageObserver` watches the stage and its
axes and drives them through a :class:`~piezoworm_ros.lab.client.StageClient`. Each lives in
a context of its own, spun in a thread, and waits with bounds (:mod:`support.waiting`).
"""
import math
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path
from piezoworm_interfaces.action import MoveAxis
from piezoworm_interfaces.msg import AxisSamples, AxisState, StageState
from piezoworm_ros.core.planning.paper_profiles import regime_profile
from piezoworm_ros.lab.client import StageClient, StageClientError
from piezoworm_ros.ros.action_client import ActionClient
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.stamps import to_duration
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger
from support.waiting import wait_for, wait_future, wait_until
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

#: s, the stage system tests' bound on goal acceptance, on results after their planned duration
WAIT = 30.0
#: Hz, the points of the regime profiles the stage follows
PROFILE_RATE = 1000.0


def set_parameters_request(name, value):
    """Build the SetParameters request of one parameter: a float as a double, else a string."""
    if isinstance(value, float):
        pv = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    else:
        pv = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(value))
    return SetParameters.Request(parameters=[ParameterMsg(name=name, value=pv)])


class AxisClient:
    """
    A test-side node of an axis, in its own context, spun in a background thread.

    It watches the axis' state, /joint_states and /diagnostics, publishes on its topics and
    calls its action, services and parameters.
    """

    def __init__(self, axis='x', samples=False):
        self.axis = axis
        self.ros = RosOwner()
        try:
            self._build(axis, samples)
        except BaseException:
            self.ros.close()   # what was made, destroyed in order
            raise

    def _build(self, axis, samples):
        self.node = self.ros.create_node(f'test_client_{axis}')
        self.states, self.joints, self.diags, self.samples = [], [], [], []
        self.lock = threading.Lock()
        n = self.node
        n.create_subscription(AxisState, f'/{axis}/state', self._add(self.states), 50)
        if samples:   # every control sample (400 kB a second): only for the tests that read them
            n.create_subscription(AxisSamples, f'/{axis}/samples', self._add(self.samples), 50)
        n.create_subscription(JointState, '/joint_states', self._add(self.joints), 50)
        n.create_subscription(DiagnosticArray, '/diagnostics', self._add(self.diags), 10)
        self.setpoint_pub = n.create_publisher(Float64, f'/{axis}/setpoint', 10)
        self.traj_pub = n.create_publisher(JointTrajectory, f'/{axis}/trajectory', 10)
        self.move_client = ActionClient(n, MoveAxis, f'/{axis}/move_to')
        self.services = {name: n.create_client(kind, f'/{axis}/{name}') for name, kind in
                         (('enable', SetBool), ('stop', Trigger), ('reset_fault', Trigger))}
        self.param_client = n.create_client(SetParameters, f'/{axis}/set_parameters')
        self.ros.spin(n, events=False)

    def _add(self, store):
        def cb(msg):
            with self.lock:
                store.append((time.monotonic(), msg))
                if len(store) > 5000:
                    del store[:1000]
        return cb

    def close(self):
        self.ros.close()

    # -- helpers -----------------------------------------------------------------
    def state(self):
        with self.lock:
            return self.states[-1][1] if self.states else None

    def wait_state(self, pred, timeout=5.0):
        """Return the newest state once ``pred`` holds for it; None after ``timeout`` s."""
        def matching():
            s = self.state()
            return s if s is not None and pred(s) else None
        return wait_until(matching, timeout)

    def wait_seen(self, pred, since, timeout=5.0):
        """
        Return the first state received from ``since`` (monotonic) on for which ``pred`` holds.

        For a mode the axis is in only briefly: the newest state alone can have left it by
        the time a loaded test process looks.
        """
        def seen():
            with self.lock:
                return next((m for t, m in self.states if t >= since and pred(m)), None)
        return wait_until(seen, timeout)

    wait_future = staticmethod(wait_future)

    def send_goal(self, target, **fields):
        assert self.move_client.wait_for_server(timeout_sec=10.0)
        feedback = []
        fut = self.move_client.send_goal_async(MoveAxis.Goal(target=target, **fields),
                                               feedback_callback=feedback.append)
        handle = self.wait_future(fut)
        assert handle.accepted
        return handle, feedback

    def result(self, handle, timeout=30.0):
        res = self.wait_future(handle.get_result_async(), timeout)
        return res.status, res.result

    def move(self, target, timeout=30.0, **fields):
        handle, feedback = self.send_goal(target, **fields)
        status, result = self.result(handle, timeout)
        return status, result, feedback

    def call(self, name, request=None, timeout=5.0):
        client = self.services[name]
        assert client.wait_for_service(timeout_sec=5.0)
        if request is None:
            request = SetBool.Request(data=True) if name == 'enable' else Trigger.Request()
        return self.wait_future(client.call_async(request), timeout)

    def set_param(self, name, value):
        assert self.param_client.wait_for_service(timeout_sec=5.0)
        req = set_parameters_request(name, value)
        return self.wait_future(self.param_client.call_async(req)).results[0]

    def received(self, store, since):
        """Return the messages of ``store`` (``self.states``, ...) received from ``since`` on."""
        with self.lock:
            return [m for t, m in store if t >= since]

    def diag_values(self, since):
        for msg in reversed(self.received(self.diags, since)):
            for st in msg.status:
                if st.hardware_id == self.axis:
                    return {kv.key: kv.value for kv in st.values}
        return None


def trajectory(times, xs, ys, names=('x', 'y')):
    """Build a JointTrajectory of the (x, y) points at ``times`` (s from its start)."""
    msg = JointTrajectory(joint_names=list(names))
    msg.points = [JointTrajectoryPoint(positions=[float(a), float(b)],
                                       time_from_start=to_duration(float(t)))
                  for t, a, b in zip(times, xs, ys)]
    return msg


def stamp(msg):
    """Return the header stamp of ``msg`` in seconds."""
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


class StageObserver:
    """
    The tests' node in its own context, spun by an events executor in a thread.

    It watches and publishes on the topic interfaces; ``client`` (a StageClient, without
    an axis-state subscription of its own) drives. One events executor and no second
    subscription to the axes' states keep this process light: it shares the machine with
    the processes it tests.
    """

    def __init__(self, timeout=WAIT, use_sim_time=False):
        self.client = None
        self.ros = RosOwner()
        try:
            self._build(timeout, use_sim_time)
        except BaseException:
            self.close()   # what was made, destroyed in order
            raise

    def _build(self, timeout, use_sim_time):
        # on the clock the nodes stamp with: the system's, or (use_sim_time) /clock
        self.node = self.ros.create_node(
            'stage_system_test',
            parameter_overrides=[Parameter('use_sim_time', value=use_sim_time)])
        self.lock = threading.Lock()
        self.axis = {'x': [], 'y': []}
        self.arrivals = {'x': [], 'y': []}     # time.monotonic() of each axis state's arrival
        self.stage = []
        self.diagnostics = []
        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT)
        for a in ('x', 'y'):
            self.node.create_subscription(AxisState, f'/{a}/state',
                                          lambda m, a=a: self._on_axis_state(a, m), qos)
        self.node.create_subscription(StageState, '/stage/state',
                                      lambda m: self._add(self.stage, m), 50)
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 50)
        self.profile_pub = self.node.create_publisher(JointTrajectory, '/stage/profile', 10)
        self.path_pub = self.node.create_publisher(Path, '/stage/path', 10)
        # Publishers and subscriptions live as long as the node: rclpy's executor thread
        # dies (InvalidHandle, ros2/rclpy#1142) when one is destroyed while it builds its
        # wait set, and every later wait of the module then fails.
        self.x_trajectory_pub = self.node.create_publisher(JointTrajectory, '/x/trajectory', 10)
        self.ros.spin(self.node, name='stage_system_test')
        self.client = StageClient(timeout=timeout, node_name='stage_system_client',
                                  axis_states=False)

    def _on_diag(self, msg):
        self._add(self.diagnostics, msg)

    def _on_axis_state(self, axis, msg):
        self._add(self.arrivals[axis], time.monotonic())
        self._add(self.axis[axis], msg)

    def _add(self, store, msg):
        with self.lock:
            store.append(msg)
            if len(store) > 100000:
                del store[:50000]

    def close(self):
        try:
            if self.client is not None:
                self.client.close()
        finally:
            self.ros.close()

    # -- helpers
    def wait(self, future, timeout=WAIT):
        return wait_future(future, timeout)

    def until(self, predicate, timeout=WAIT, what='condition'):
        wait_for(predicate, what, timeout)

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
            return self.wait(cli.call_async(set_parameters_request(name, value))).results[0]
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


def regime(scale, start):
    """Build the core's regime circle from ``start``: (t, x, y) for StageClient.follow."""
    t, x, y = regime_profile(scale, PROFILE_RATE)
    return t, start[0] + x, start[1] + y


def rejected(request, what=''):
    """Call ``request`` (a StageClient call); assert the stage rejected the goal up front."""
    try:
        res = request()
    except StageClientError as exc:
        assert exc.result is not None and exc.result.status == 'rejected', (what, str(exc))
        return
    raise AssertionError(f'{what}: accepted, {res.status}: {res.message}')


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


def check_every_bad_input_is_refused(stage):
    """
    Check that the stage refuses each bad goal, topic message and parameter, with a reason.

    ``stage`` is a :class:`StageObserver` on a holding stage; nothing moves.
    """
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
        stage.until(lambda: reason in stage.last_refusal(n), 5.0,
                    f'refusal {reason!r} in /diagnostics')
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


def outcome(job, timeout):
    """Wait for the end of a StageClient ``job``; the stage's Result, succeeded or not."""
    try:
        return job.result(timeout)
    except StageClientError as exc:
        assert exc.result is not None, f'no answer within {timeout} s: {exc}'
        return exc.result
