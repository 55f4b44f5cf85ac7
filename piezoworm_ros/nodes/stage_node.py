"""
``stage_node``: XY moves and profiles for the axis nodes, as actions and topics.

    ros2 run piezoworm_ros stage_node --ros-args -r __node:=stage [--params-file config/stage.yaml]

A thin adapter around :mod:`piezoworm_ros.core.stage.job`: parameters become
:class:`~piezoworm_ros.core.stage.job.JobSettings` and planners, a ``~/move_to`` or
``~/follow_profile`` goal or a ``~/profile`` / ``~/path`` message becomes a
:class:`~piezoworm_ros.core.stage.job.StageJob`, the axes' ``~/state`` and ``~/samples``
become :class:`~piezoworm_ros.core.stage.job.AxisView` s, and one timer steps the active
job and carries out its actions:

- chunks and stops go to ``/<axis>/trajectory`` (one ordered, reliable channel per axis; a
  stop is an empty ``JointTrajectory``, as joint_trajectory_controller treats it);
- feedback and the one terminal call per goal go to the action server; a topic job's outcome
  is logged.

Goals are checked before they are accepted (a bad goal is rejected, the reason logged and
shown in ``/diagnostics`` as the last refusal). One job at a time: a new accepted goal or
message preempts the active job (its goal is aborted with the reason, the axes are stopped,
and the new job plans from where they then hold). ``~/stop`` ends the active job and stops the
axes. All callbacks run on one thread (a single-threaded executor): no locks, no thread per
job, nothing waits on a service.

``~/home`` (Home action) references the axes one after the other, in the order of ``axes``,
through their own ``~/home`` actions (the goal's direction and velocity are passed on);
it is refused while a job runs, and jobs are refused while it runs. It succeeds when every
axis homed; otherwise its result names the axis that failed and why. A cancel or
``~/stop`` ends it (the axis being homed stops, not homed). The sequence is
:class:`~piezoworm_ros.core.stage.homing_sequence.HomingSequence`; the node carries out its
actions.

When an axis first reports, the node reads its limits from its parameter service; while the
stage's own planning limits exceed an axis' limits, jobs are refused with that reason (and
``/diagnostics`` says so). The node measures each axis' clock offset (state receipt time minus
stamp, the least of the last second); beyond ``max_clock_offset`` jobs are refused with the
figure. On ``use_sim_time`` every node reads one ``/clock``, so there is no offset between
clocks to measure (and a receipt time is only as fresh as the last ``/clock`` this node
took, which a long callback delays): the check is off and diagnostics say so.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
import math
import signal
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Path
import numpy as np
from piezoworm_interfaces.action import FollowProfile, Home, MoveStage
from piezoworm_interfaces.msg import AxisSamples, AxisState, StageState
from piezoworm_ros.core.axis.interface import CHUNK_QUEUE_DEPTH
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.parameters import jerk_limit
from piezoworm_ros.core.planning.planner import (MoveLimits, PlanningError, time_parameterise_path,
                                                 TimedProfile)
from piezoworm_ros.core.planning.stage_plan import plan_stage_move, plan_stage_profile
from piezoworm_ros.core.stage.homing_sequence import (CancelAxisHoming, HomeAxis,
                                                      HomingSequence)
from piezoworm_ros.core.stage.job import (axis_problem, AxisView, Feedback, Finish, JobSettings,
                                          MOVE, PROFILE, SampleBlock, SendChunk, StageJob,
                                          StateSchedule, STEP_PERIOD, StepSchedule, StopAxes)
from piezoworm_ros.nodes.parameters import AXES_SPEC, stage_schema
from piezoworm_ros.ros.action_client import ActionClient
from piezoworm_ros.ros.context import (ACTION_RESULT_TIMEOUT, destroy_waitables, events_executor,
                                       freeze_heap, ros_context)
from piezoworm_ros.ros.parameter_schema import declare, node_values, startup_reason
from piezoworm_ros.ros.stamps import now_s, seconds, to_duration, to_time
from rcl_interfaces.msg import ParameterType, SetParametersResult
import rclpy
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.exceptions import InvalidParameterValueException, ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

DIAGNOSTICS_PERIOD = 1.0   # s
AGE_WINDOW = 1000          # receipts kept per axis for the age and clock-offset figures
OFFSET_WINDOW = 1.0        # s of receipts over which the clock offset is taken (least age)
SHUTDOWN_FLUSH = 0.2       # s spun after the last stop at shutdown, so that it leaves
MAX_JOB_DURATION = 3600.0  # s, longest profile or path the stage takes
HOMING_RUNS = 'the stage is homing: wait for ~/home to end, or call ~/stop'

#: the axis node's parameters that bound the stage's: (axis parameter, stage parameter, sign)
_AXIS_LIMITS = [('max_velocity', 'max_velocity', 1), ('max_acceleration', 'max_acceleration', 1),
                ('travel_min', 'travel_min', -1), ('travel_max', 'travel_max', 1)]
#: smallest goal max_velocity taken (below, a move would take longer than MAX_JOB_DURATION)
MIN_GOAL_VELOCITY = 1e-9


def profile_from_trajectory(msg: JointTrajectory, axes: list[str], limits,
                            travel) -> TimedProfile:
    """
    Build a validated :class:`TimedProfile` (columns in ``axes`` order) from a trajectory.

    Joints must name exactly the axes (any order); each point needs one position per
    joint; ``time_from_start`` is relative to the profile's start (``header.stamp``, see
    :meth:`StageNode._profile_spec`). When every point carries one velocity per joint the
    profile is the cubic Hermite through them, otherwise PCHIP; accelerations are ignored.
    Raises PlanningError with the reason.
    """
    names = list(msg.joint_names)
    if len(names) != len(set(names)) or sorted(names) != sorted(axes):
        raise PlanningError(f'joint_names {names} must name the axes {axes} once each '
                            f'(any order)')
    if len(msg.points) < 2:
        raise PlanningError(f'a profile needs at least 2 points, got {len(msg.points)}')
    order = [names.index(a) for a in axes]
    n = len(msg.points)
    times = np.empty(n)
    pos = np.empty((n, len(axes)))
    with_velocities = all(len(pt.velocities) == len(names) for pt in msg.points)
    vel = np.empty((n, len(axes))) if with_velocities else None
    for k, pt in enumerate(msg.points):
        if len(pt.positions) != len(names):
            raise PlanningError(f'point {k} has {len(pt.positions)} positions for '
                                f'{len(names)} joints')
        times[k] = seconds(pt.time_from_start)
        pos[k] = [pt.positions[i] for i in order]
        if vel is not None:
            vel[k] = [pt.velocities[i] for i in order]
    if times[-1] - times[0] > MAX_JOB_DURATION:
        raise PlanningError(f'the profile lasts {times[-1] - times[0]:.6g} s, more than '
                            f'{MAX_JOB_DURATION:g} s')
    return TimedProfile(times, pos, limits, travel, axis_names=axes, velocities=vel)


def profile_from_path(msg: Path, axes: list[str], speed: float, limits, travel,
                      point_period: float) -> TimedProfile:
    """
    Build a :class:`TimedProfile` along a ``nav_msgs/Path`` (pose x, y -> the axes) at ``speed``.

    Stop-at-corner timing of :func:`time_parameterise_path`; orientation, z and the frame
    are ignored. The poses are checked (finite, within travel) and the duration bounded
    before any point is built. Raises PlanningError with the reason.
    """
    if len(axes) != 2:
        raise PlanningError(f'a path needs exactly 2 axes, the stage has {len(axes)}')
    if len(msg.poses) < 2:
        raise PlanningError(f'a path needs at least 2 poses, got {len(msg.poses)}')
    pts = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses], dtype=float)
    for k, row in enumerate(pts):
        for i, (value, (low, high)) in enumerate(zip(row, travel)):
            if not (math.isfinite(value) and low <= value <= high):
                raise PlanningError(f'pose {k}: {axes[i]} = {float(value)!r} m is not within '
                                    f'travel [{low:.9g}, {high:.9g}] m')
    length = float(np.sum(np.hypot(*np.diff(pts, axis=0).T)))
    if length / speed > MAX_JOB_DURATION:
        raise PlanningError(f'the path ({length:.6g} m at {speed:.3g} m/s) would last '
                            f'{length / speed:.6g} s, more than {MAX_JOB_DURATION:g} s')
    prof = time_parameterise_path(pts, speed, limits, sample_period=point_period)
    if prof.times.size < 2:
        raise PlanningError('a path needs at least 2 distinct poses')
    return TimedProfile(prof.times, prof.positions, limits, travel, axis_names=axes)


@dataclass
class AxisLink:
    """What the node knows of one axis."""

    name: str
    view: AxisView | None = None
    samples: list = field(default_factory=list)            # SampleBlocks not yet stepped
    state_ages: deque = field(default_factory=lambda: deque(maxlen=AGE_WINDOW))
    sample_ages: deque = field(default_factory=lambda: deque(maxlen=AGE_WINDOW))
    # (receipt, age) of the last OFFSET_WINDOW, ages increasing: its first is the least
    offset_window: deque = field(default_factory=deque)
    used_ages: deque = field(default_factory=lambda: deque(maxlen=AGE_WINDOW))
    limits: dict | None = None                             # the axis node's own limits
    limits_asked: bool = False
    sample_gaps: int = 0

    def note_receipt(self, received: float, age: float) -> None:
        """Count a state received at ``received`` with ``age`` = receipt - stamp, s."""
        window = self.offset_window
        while window and window[-1][1] >= age:   # never the least while this one is newer
            window.pop()
        window.append((received, age))

    def clock_offset(self, now: float) -> float:
        """Least (receipt - stamp) of the states of the last OFFSET_WINDOW, s (nan: none)."""
        window = self.offset_window
        while window and window[0][0] < now - OFFSET_WINDOW:
            window.popleft()
        return window[0][1] if window else math.nan


def _percentiles(values) -> str:
    if not values:
        return 'none'
    arr = np.asarray(values)
    return f'{np.median(arr) * 1e3:.2f} / {np.percentile(arr, 99) * 1e3:.2f}'


@dataclass
class StageHoming:
    """A ~/home goal in progress: its sequence and the goal handles it is carried out with."""

    goal_handle: object
    sequence: HomingSequence
    axis_goal: object = None         # the goal handle on /<axis>/home of the axis being homed


@dataclass
class ActiveJob:
    """A job and its goal handle (None for a topic job)."""

    job: StageJob
    goal_handle: object = None


class StageNode(Node):
    """The stage node (see the module docstring)."""

    def __init__(self, node_name: str = 'stage', **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        self._active: ActiveJob | None = None
        self._last_job: StageJob | None = None
        self._pending_specs: dict[int, StageJob] = {}      # by id(goal request)
        self._refused = 0
        self._last_refusal = ''
        self._last_abort = ''
        self._jobs_done = 0
        self._chunks_sent = 0
        self._late_chunks = 0
        self._worst_plan_deviation = 0.0
        self._closing = False
        self._homing: StageHoming | None = None

        self.add_on_set_parameters_callback(self._on_set_parameters)
        declare(self, [AXES_SPEC])
        self.axes = list(self.get_parameter('axes').value)
        schema = stage_schema(self.axes)
        # declared with the descriptors' checks only (the callback has no schema yet), then
        # the parameter file's values are checked together
        declare(self, schema)
        reason = startup_reason(self, schema)
        if reason:
            raise ParameterError(reason)
        self._schema = schema
        self._links = [AxisLink(a) for a in self.axes]
        # use_sim_time is ROS's own parameter (startup only here): one /clock for all nodes
        self._sim_time = bool(self.get_parameter('use_sim_time').value)
        # chunks and stops: reliable, in order, as deep as the axis' queue
        reliable = QoSProfile(depth=CHUNK_QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                              history=HistoryPolicy.KEEP_LAST)
        self._create_axis_endpoints(reliable)
        self._create_stage_endpoints(reliable)
        self.get_logger().info(f'stage on axes {self.axes}: streaming chunks every '
                               f'{self._p("chunk_period")} s, {self._p("lookahead")} s ahead')

    def _create_axis_endpoints(self, reliable: QoSProfile) -> None:
        """Create what talks to the axes: chunks out; states, samples, limits, ~/home in."""
        # states: only the newest matters; samples: every one (reliable, as the axes publish
        # them), two seconds deep
        latest = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT,
                            history=HistoryPolicy.KEEP_LAST)
        every = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE,
                           history=HistoryPolicy.KEEP_LAST)
        self._traj_pub = [self.create_publisher(JointTrajectory, f'/{a}/trajectory', reliable)
                          for a in self.axes]
        for i, a in enumerate(self.axes):
            self.create_subscription(AxisState, f'/{a}/state',
                                     lambda msg, i=i: self._on_axis_state(i, msg), latest)
            self.create_subscription(AxisSamples, f'/{a}/samples',
                                     lambda msg, i=i: self._on_axis_samples(i, msg), every)
        self._param_clients = [AsyncParameterClient(self, a) for a in self.axes]
        self._home_clients = [ActionClient(self, Home, f'/{a}/home') for a in self.axes]

    def _create_stage_endpoints(self, reliable: QoSProfile) -> None:
        """Create the stage's own topics, services, action servers and timers."""
        self._state_pub = self.create_publisher(StageState, '~/state', 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        # a rejected goal carries no reason on the wire: each refusal is published here
        # as it happens, so that a client can tell its user why
        self._refusal_pub = self.create_publisher(String, '~/refusals', reliable)
        self.create_subscription(JointTrajectory, '~/profile', self._on_profile_msg, 10)
        self.create_subscription(Path, '~/path', self._on_path_msg, 10)
        self.create_service(Trigger, '~/stop', self._on_stop)
        self._servers = [
            ActionServer(self, MoveStage, '~/move_to', execute_callback=self._execute,
                         goal_callback=lambda req: self._on_goal(req, 'move_to'),
                         handle_accepted_callback=self._on_accepted,
                         cancel_callback=self._on_cancel, result_timeout=ACTION_RESULT_TIMEOUT),
            ActionServer(self, FollowProfile, '~/follow_profile', execute_callback=self._execute,
                         goal_callback=lambda req: self._on_goal(req, 'follow_profile'),
                         handle_accepted_callback=self._on_accepted,
                         cancel_callback=self._on_cancel, result_timeout=ACTION_RESULT_TIMEOUT),
            ActionServer(self, Home, '~/home', execute_callback=self._execute,
                         goal_callback=self._on_home_goal,
                         handle_accepted_callback=self._on_home_accepted,
                         cancel_callback=self._on_home_cancel,
                         result_timeout=ACTION_RESULT_TIMEOUT),
        ]
        # a job steps on fresh axis states, or on this timer when none come
        self._step_schedule = StepSchedule()
        # always running (a no-op without a job): rclpy's events executor can miss a timer
        # that is reset after a cancel, and a job whose step timer never fires would hang,
        # accepted and never moving
        self._step_timer = self.create_timer(STEP_PERIOD, self._on_step_timer)
        # ~/state on the axis states it is made of, and on this timer when none come
        self._state_schedule = StateSchedule(now=time.monotonic())
        self._state_due = True
        self._state_timer = self.create_timer(1.0 / self._p('state_rate_hz'),
                                              self._publish_state_if_due)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics)

    # ------------------------------------------------------------------ parameters

    def _p(self, name: str):
        return self.get_parameter(name).value

    def _on_set_parameters(self, params) -> SetParametersResult:
        proposed = {p.name: p.value for p in params}
        if 'axes' in proposed:
            axes = list(proposed.pop('axes') or [])
            if (len(axes) != 2 or len(set(axes)) != 2
                    or not all(isinstance(a, str) and a.isidentifier() for a in axes)):
                return SetParametersResult(
                    successful=False, reason=f'axes must be 2 distinct names (letters, '
                    f'digits, _), got {axes}')
        schema = getattr(self, '_schema', None)
        if schema is not None:
            reason = schema.check(proposed, node_values(self, schema))
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        if 'state_rate_hz' in proposed and hasattr(self, '_state_timer'):
            self.destroy_timer(self._state_timer)
            self._state_timer = self.create_timer(1.0 / float(proposed['state_rate_hz']),
                                                  self._publish_state_if_due)
        return SetParametersResult(successful=True)

    def limits(self, max_velocity: float = 0.0) -> list[MoveLimits]:
        """Return the axes' MoveLimits (parameters), velocity capped by ``max_velocity`` if > 0."""
        out = []
        for a in self.axes:
            v = self._p(f'{a}.max_velocity')
            if max_velocity > 0.0:
                v = min(v, max_velocity)
            out.append(MoveLimits(v, self._p(f'{a}.max_acceleration'),
                                  jerk_limit(self._p(f'{a}.max_jerk'))))
        return out

    def travel(self) -> list[tuple[float, float]]:
        """Return the axes' soft travel ranges, m."""
        return [(self._p(f'{a}.travel_min'), self._p(f'{a}.travel_max')) for a in self.axes]

    def settings(self) -> JobSettings:
        """Return the job parameters now."""
        names = ('chunk_period', 'lookahead', 'start_delay', 'axis_timeout',
                 'lone_axis_timeout', 'tolerance', 'settle_time', 'settle_timeout',
                 'pair_tolerance', 'plan_tolerance')
        return JobSettings(**{n: float(self._p(n)) for n in names})

    # ------------------------------------------------------------------ axes

    def _on_axis_state(self, index: int, msg: AxisState) -> None:
        self._take_axis_state(index, msg)
        self._publish_state_if_due()

    def _take_axis_state(self, index: int, msg: AxisState) -> None:
        link = self._links[index]
        now = now_s(self)
        stamp = seconds(msg.header.stamp)
        link.state_ages.append(now - stamp)
        link.note_receipt(now, now - stamp)
        if link.view is not None and stamp <= link.view.stamp:
            return    # an older state handled late must not replace a newer one
        if link.view is None or (link.view.mode, link.view.fault) != (msg.mode, msg.fault):
            self._state_due = True     # at rest too: a new mode or fault goes out at once
        link.view = AxisView(stamp, now, msg.setpoint, msg.position, msg.mode, msg.fault,
                             stop_stamp=seconds(msg.stop_stamp))
        if not link.limits_asked:
            self._ask_limits(index)
        if self._active is not None and self._step_schedule.on_state(
                now, [lk.view.received if lk.view is not None else -math.inf
                      for lk in self._links]):
            self._step()

    def _on_axis_samples(self, index: int, msg: AxisSamples) -> None:
        link = self._links[index]
        link.sample_ages.append(now_s(self) - seconds(msg.header.stamp))
        link.sample_gaps += msg.gap
        if self._active is not None and self._active.job.kind == PROFILE:
            link.samples.append(SampleBlock(seconds(msg.first_sample_time), msg.sample_period,
                                            np.asarray(msg.error, dtype=float)))

    def _ask_limits(self, index: int) -> None:
        """
        Read the axis node's limits once, asynchronously.

        The answer comes back as a callback; nothing waits for it.
        """
        link = self._links[index]
        client = self._param_clients[index]
        if not client.services_are_ready():
            return
        link.limits_asked = True
        names = [name for name, _, _ in _AXIS_LIMITS]

        def done(future, link=link, names=names):
            try:
                values = future.result().values
            except Exception:   # the axis went away: ask again when it is back
                link.limits_asked = False
                return
            link.limits = {n: v.double_value for n, v in zip(names, values)
                           if v.type == ParameterType.PARAMETER_DOUBLE}
        client.get_parameters(names).add_done_callback(done)

    def _views(self) -> list[AxisView | None]:
        views = []
        for link in self._links:
            if link.view is not None:
                link.view.samples, link.samples = link.samples, []
            views.append(link.view)
        return views

    def _axis_problem(self, stale: bool = False) -> str:
        """
        Say why a job cannot be taken now ('' if it can).

        ``stale``: an axis silent for ``axis_timeout`` counts too (a job itself waits for
        fresh states before it plans).
        """
        now = now_s(self)
        timeout = self._p('axis_timeout') if stale else math.inf
        limit = self._p('max_clock_offset')
        for link in self._links:
            offset = math.nan if self._sim_time else link.clock_offset(now)
            reason = (axis_problem(link.name, link.view, now, where=f' on /{link.name}/state',
                                   timeout=timeout, clock_offset=offset,
                                   max_clock_offset=limit)
                      or self._limit_problem(link))
            if reason:
                return reason
        return ''

    def _limit_problem(self, link: AxisLink) -> str:
        if link.limits is None:
            return ''
        for axis_name, stage_name, sign in _AXIS_LIMITS:
            if axis_name not in link.limits:
                continue
            mine = self._p(f'{link.name}.{stage_name}')
            theirs = link.limits[axis_name]
            if sign * mine > sign * theirs:
                return (f"{link.name}.{stage_name} = {mine:.6g} exceeds the axis node's "
                        f"{axis_name} = {theirs:.6g}: lower it (or raise the axis')")
        return ''

    # ------------------------------------------------------------------ requests -> jobs

    def _move_spec(self, req) -> tuple:
        """(job, None) for a MoveStage request; PlanningError with the reason if bad."""
        if len(self.axes) != 2:
            raise PlanningError(f'MoveStage needs 2 axes, the stage has {len(self.axes)}')
        target = [float(req.x), float(req.y)]
        v, tol = float(req.max_velocity), float(req.tolerance)
        if not (math.isfinite(v) and (v == 0.0 or v >= MIN_GOAL_VELOCITY)):
            raise PlanningError(f'max_velocity must be 0 (default) or finite and >= '
                                f'{MIN_GOAL_VELOCITY:g} m/s, got {v!r} m/s')
        if not (math.isfinite(tol) and tol >= 0.0):
            raise PlanningError(f'tolerance must be finite and >= 0 (0 = default), '
                                f'got {tol!r} m')
        for a, value, (lo, hi) in zip(self.axes, target, self.travel()):
            if not math.isfinite(value):
                raise PlanningError(f'target {a} must be finite, got {value!r}')
            if not lo <= value <= hi:
                raise PlanningError(f'target {a} = {value:.9g} m is outside travel '
                                    f'[{lo:.9g}, {hi:.9g}] m')
        limits, travel = self.limits(v), self.travel()
        point_period = self._p('point_period')
        axes = self.axes

        def planner(start, t0):
            plan = plan_stage_move(start, target, limits, t0, travel, axes, point_period)
            if plan.duration > MAX_JOB_DURATION:
                raise PlanningError(f'the move would last {plan.duration:.6g} s, more than '
                                    f'{MAX_JOB_DURATION:g} s (max_velocity {v:g} m/s)')
            return plan
        return StageJob(MOVE, 'move_to', planner, self.settings(), len(axes), axes, tol)

    def _profile_job(self, prof: TimedProfile, source: str, start_stamp: float) -> StageJob:
        """Make a profile job; ``start_stamp`` > 0 schedules its time 0 at that ROS time."""
        limits = self.limits()
        dwell, point_period = self._p('approach_dwell'), self._p('point_period')

        def planner(start, t0):
            return plan_stage_profile(start, prof, limits, t0, dwell, point_period,
                                      start_stamp if start_stamp > 0.0 else None)
        return StageJob(PROFILE, source, planner, self.settings(), len(self.axes), self.axes)

    def _profile_spec(self, msg: JointTrajectory, source: str) -> StageJob:
        """
        Make a profile job from a trajectory, by joint_trajectory_controller's conventions.

        ``header.stamp`` 0 starts as soon as possible, a later stamp schedules time 0 of the
        profile at that ROS time, a profile wholly in the past is refused.
        """
        prof = profile_from_trajectory(msg, self.axes, self.limits(), self.travel())
        stamp = seconds(msg.header.stamp)
        if stamp > 0.0:
            now = now_s(self)
            if stamp + prof.end_time < now:
                raise PlanningError(f'the profile stamped {stamp:.6f} s ended '
                                    f'{now - stamp - prof.end_time:.3f} s ago')
        return self._profile_job(prof, source, stamp)

    def _on_goal(self, request, action: str) -> GoalResponse:
        """Accept a goal only if a job can be made of it; else reject with the reason."""
        try:
            if self._homing is not None:
                raise PlanningError(HOMING_RUNS)
            job = (self._move_spec(request) if action == 'move_to'
                   else self._profile_spec(request.profile, 'follow_profile'))
            problem = self._axis_problem()
            if problem:
                raise PlanningError(problem)
        except PlanningError as exc:
            self._refuse(f'{action} goal', str(exc))
            return GoalResponse.REJECT
        self._pending_specs[id(request)] = job
        return GoalResponse.ACCEPT

    def _on_accepted(self, goal_handle) -> None:
        job = self._pending_specs.pop(id(goal_handle.request))
        # the goal is executed (its one terminal call made and its result returned) when
        # its job finishes: an execute callback that awaited the job would be polled by
        # rclpy's executor at every spin (a busy loop of a core while a job runs)
        self._activate(ActiveJob(job, goal_handle), f'preempted by a new {job.source} goal')

    def _on_cancel(self, goal_handle) -> CancelResponse:
        active = self._active
        if active is None or active.goal_handle is not goal_handle:
            return CancelResponse.REJECT
        active.job.cancel('canceled')
        return CancelResponse.ACCEPT

    @staticmethod
    def _result_type(goal_handle):
        if isinstance(goal_handle.request, Home.Goal):
            return Home.Result
        return (MoveStage.Result if isinstance(goal_handle.request, MoveStage.Goal)
                else FollowProfile.Result)

    def _execute(self, goal_handle):
        """
        Serve as the action servers' default execute callback, which the node never triggers.

        Each goal is executed with its job's outcome, see :meth:`_complete`.
        """
        goal_handle.abort()
        return self._result_type(goal_handle)(success=False, message='not run by a job')

    def _complete(self, goal_handle, fin: Finish):
        """Execute callback of a goal whose job has finished: its one terminal call."""
        result_type = self._result_type(goal_handle)
        if fin.outcome == 'succeed':
            goal_handle.succeed()
        elif fin.outcome == 'cancel' and goal_handle.is_cancel_requested:
            goal_handle.canceled()
        else:
            goal_handle.abort()
        return self._result(result_type, fin)

    @staticmethod
    def _result(result_type, fin: Finish):
        f = fin.fields
        if result_type is Home.Result:
            return Home.Result(success=fin.outcome == 'succeed',
                               index_position=f['index_position'], message=fin.message)
        if result_type is MoveStage.Result:
            pos = f['positions']
            return MoveStage.Result(success=fin.outcome == 'succeed', final_x=pos[0],
                                    final_y=pos[1], final_error=f['final_error'],
                                    elapsed=f['elapsed'], message=fin.message)
        return FollowProfile.Result(success=fin.outcome == 'succeed', rms_error=f['rms_error'],
                                    max_error=f['max_error'], duration=f['duration'],
                                    samples=int(f['samples']), message=fin.message)

    def _refuse(self, what: str, reason: str) -> None:
        self._refused += 1
        self._last_refusal = f'{what}: {reason}'
        self._refusal_pub.publish(String(data=self._last_refusal))
        self.get_logger().warning(f'refused {what}: {reason}', throttle_duration_sec=1.0)

    def _on_profile_msg(self, msg: JointTrajectory) -> None:
        self._topic_job(lambda: self._profile_spec(msg, 'profile topic'), '~/profile message')

    def _on_path_msg(self, msg: Path) -> None:
        def make():
            prof = profile_from_path(msg, self.axes, self._p('path_speed'), self.limits(),
                                     self.travel(), self._p('point_period'))
            return self._profile_job(prof, 'path topic', 0.0)
        self._topic_job(make, '~/path message')

    def _topic_job(self, make, what: str) -> None:
        try:
            if self._homing is not None:
                raise PlanningError(HOMING_RUNS)
            job = make()
            problem = self._axis_problem()
            if problem:
                raise PlanningError(problem)
        except PlanningError as exc:
            self._refuse(what, str(exc))
            return
        self._activate(ActiveJob(job), f'preempted by a {job.source} message')

    def _on_stop(self, request, response):
        if self._active is not None:
            self._end_active('stopped by ~/stop')
        if self._homing is not None:
            self._end_homing('stopped by ~/stop')
        self._stop_axes(range(len(self.axes)))
        response.success = True
        response.message = 'stage stopped: the axes stop (controlled) and hold'
        return response

    # ------------------------------------------------------------------ homing

    def _on_home_goal(self, request) -> GoalResponse:
        """Accept ~/home unless a job or a homing runs or an axis offers no ~/home."""
        reason = ''
        if self._active is not None:
            reason = f'a {self._active.job.source} job is running: stop it first'
        elif self._homing is not None:
            reason = HOMING_RUNS
        elif request.direction not in (-1, 0, 1):
            reason = f'direction: must be +1, -1 or 0, got {request.direction}'
        else:
            for name, client in zip(self.axes, self._home_clients):
                if not client.server_is_ready():
                    reason = f'axis {name}: no /{name}/home action server'
                    break
        if reason:
            self._refuse('home goal', reason)
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _on_home_accepted(self, goal_handle) -> None:
        goal = goal_handle.request
        homing = StageHoming(goal_handle,
                             HomingSequence(self.axes, goal.direction, goal.max_velocity))
        self._homing = homing
        self._carry_out_homing(homing, homing.sequence.start())

    def _carry_out_homing(self, homing: StageHoming, actions: list) -> None:
        for action in actions:
            if isinstance(action, HomeAxis):
                self._send_home_goal(homing, action)
            elif isinstance(action, CancelAxisHoming):
                homing.axis_goal.cancel_goal_async()
            elif isinstance(action, Finish):
                self._home_finished(homing, action)

    def _send_home_goal(self, homing: StageHoming, action: HomeAxis) -> None:
        """Send an axis its ~/home goal; its answers arrive as callbacks."""
        goal = Home.Goal(direction=action.direction, max_velocity=action.max_velocity)

        def feedback(msg, homing=homing):
            if homing.goal_handle.is_active:
                homing.goal_handle.publish_feedback(Home.Feedback(
                    position=msg.feedback.position))
        future = self._home_clients[action.axis].send_goal_async(goal, feedback)
        future.add_done_callback(lambda f, homing=homing: self._on_axis_home_response(homing, f))

    def _on_axis_home_response(self, homing: StageHoming, future) -> None:
        if self._homing is not homing:
            return
        handle = future.result()
        accepted = handle is not None and handle.accepted
        if accepted:
            homing.axis_goal = handle
        self._carry_out_homing(homing, homing.sequence.on_goal_response(accepted))
        if accepted:
            handle.get_result_async().add_done_callback(
                lambda f, homing=homing: self._on_axis_home_result(homing, f))

    def _on_axis_home_result(self, homing: StageHoming, future) -> None:
        if self._homing is not homing:
            return
        result = future.result().result
        self._carry_out_homing(homing, homing.sequence.on_result(
            result.success, result.index_position, result.message))

    def _on_home_cancel(self, goal_handle) -> CancelResponse:
        homing = self._homing
        if homing is None or homing.goal_handle is not goal_handle:
            return CancelResponse.REJECT
        self._carry_out_homing(homing, homing.sequence.cancel())
        return CancelResponse.ACCEPT

    def _end_homing(self, reason: str) -> None:
        """End the homing run: the axis being homed is stopped (cancel of its goal)."""
        homing = self._homing
        self._carry_out_homing(homing, homing.sequence.end(reason))

    def _home_finished(self, homing: StageHoming, fin: Finish) -> None:
        """Make the one terminal call of the ~/home goal (through its execute callback)."""
        self._homing = None
        if fin.outcome != 'succeed':
            self._last_abort = f'home: {fin.message}'
            self.get_logger().warning(f'home {fin.outcome}: {fin.message}')
        else:
            self.get_logger().info(f'home: {fin.message}')
        homing.goal_handle.execute(lambda gh, fin=fin: self._complete(gh, fin))

    # ------------------------------------------------------------------ stepping

    def _activate(self, active: ActiveJob, reason: str) -> None:
        """Make ``active`` the active job; the previous one ends with ``reason``."""
        if self._active is not None:
            self._end_active(reason)
        self._active = active
        self._step()

    def _end_active(self, reason: str) -> None:
        """End the active job now (aborted with ``reason``), stopping the axes."""
        active = self._active
        active.job.preempt(reason)
        self._carry_out(active, active.job.step(now_s(self), self._views()))

    def _on_step_timer(self) -> None:
        if self._step_schedule.on_timer(now_s(self)):
            self._step()

    def _step(self) -> None:
        active = self._active
        if active is None:
            return
        now = now_s(self)
        self._step_schedule.stepped(now)
        views = self._views()
        for link, v in zip(self._links, views):
            if v is not None:
                link.used_ages.append(now - v.stamp)
        self._carry_out(active, active.job.step(now, views))

    def _carry_out(self, active: ActiveJob, actions: list) -> None:
        job = active.job
        for action in actions:
            if isinstance(action, SendChunk):
                self._send_chunk(action)
            elif isinstance(action, StopAxes):
                self._stop_axes(action.axes)
            elif isinstance(action, Feedback):
                self._feedback(active, action)
            elif isinstance(action, Finish):
                self._finished(active, action)
        self._worst_plan_deviation = max(self._worst_plan_deviation, job.worst_plan_deviation)

    def _send_chunk(self, chunk: SendChunk) -> None:
        stamp = float(chunk.times[0])
        offsets = [to_duration(t - stamp) for t in chunk.times]
        messages = {}
        for i in range(len(self._traj_pub)):
            msg = JointTrajectory()
            msg.header.stamp = to_time(stamp)
            msg.header.frame_id = 'stage'
            msg.joint_names = [self.axes[i]]
            msg.points = [JointTrajectoryPoint(positions=[float(p)], time_from_start=d)
                          for p, d in zip(chunk.positions[i], offsets)]
            messages[i] = msg
        self._publish_to_axes(messages)
        self._chunks_sent += 1

    def _publish_to_axes(self, messages: dict[int, JointTrajectory]) -> None:
        """Publish ``messages[i]`` on axis i's trajectory topic."""
        for i, msg in messages.items():
            self._traj_pub[i].publish(msg)

    def _stop_axes(self, axes) -> None:
        """
        Stop the axes under control: an empty trajectory, after the chunks already sent.

        Stamped now (after the job step that asked for it): each axis reports the stamp of
        the newest stop it carried out, which tells the job its stop is done.
        """
        stamp = to_time(now_s(self))
        messages = {}
        for i in axes:
            msg = JointTrajectory(joint_names=[self.axes[i]])
            msg.header.stamp = stamp
            messages[i] = msg
        self._publish_to_axes(messages)

    def _feedback(self, active: ActiveJob, fb: Feedback) -> None:
        gh = active.goal_handle
        if gh is None or not gh.is_active:
            return
        if active.job.kind == MOVE:
            msg = MoveStage.Feedback(x=fb.positions[0], y=fb.positions[1],
                                     remaining=fb.remaining)
        else:
            msg = FollowProfile.Feedback(progress=fb.progress, tracking_error=fb.tracking_error,
                                         rms_error=fb.rms_error)
        gh.publish_feedback(msg)

    def _finished(self, active: ActiveJob, fin: Finish) -> None:
        job = active.job
        if self._active is active:
            self._active = None
        self._last_job = job
        self._jobs_done += 1
        self._late_chunks += job.late_chunks
        if fin.outcome != 'succeed':
            self._last_abort = f'{job.source}: {fin.message}'
        if active.goal_handle is not None:
            active.goal_handle.execute(lambda gh, fin=fin: self._complete(gh, fin))
        if fin.outcome == 'succeed':
            self.get_logger().info(f'{job.source}: {fin.message}')
        else:
            self.get_logger().warning(f'{job.source} {fin.outcome}: {fin.message}')

    # ------------------------------------------------------------------ state, diagnostics

    def _publish_state_if_due(self) -> None:
        """Publish ~/state if due: state_rate_hz, idle_rate_hz at rest, a change at once."""
        if self._state_schedule.due(time.monotonic(), self._p('state_rate_hz'),
                                    self._p('idle_rate_hz'), busy=self.busy,
                                    changed=self._state_due):
            self._state_due = False
            self._publish_state()

    def _publish_state(self) -> None:
        if self._closing:
            return
        views = [link.view for link in self._links]
        msg = StageState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = 'stage'
        if len(views) >= 2 and views[0] is not None and views[1] is not None:
            msg.x, msg.y = views[0].position, views[1].position
            msg.setpoint_x, msg.setpoint_y = views[0].setpoint, views[1].setpoint
            msg.error_x, msg.error_y = views[0].error, views[1].error
            msg.tracking_error = math.hypot(msg.error_x, msg.error_y)
        job = self._active.job if self._active is not None else None
        shown = job or self._last_job
        if shown is not None:
            acc = shown.samples if shown.samples is not None else shown.states
            msg.rms_error = acc.rms if acc is not None else 0.0
            if shown.plan is not None:
                msg.progress = shown.plan.progress(now_s(self))
        problem = self._axis_problem(stale=True)
        if any(v is None for v in views):
            msg.mode = StageState.MODE_IDLE
        elif problem:
            msg.mode, msg.fault = StageState.MODE_FAULT, problem
        elif job is not None:
            msg.mode = StageState.MODE_MOVING if job.kind == MOVE else StageState.MODE_PROFILE
        else:
            msg.mode = StageState.MODE_HOLDING
        self._state_pub.publish(msg)

    def _publish_diagnostics(self) -> None:
        if self._closing:
            return
        problem = self._axis_problem(stale=True)
        job = self._active.job if self._active is not None else None
        values = {
            'axes': ','.join(self.axes),
            'active job': job.source if job else 'none',
            'jobs done': str(self._jobs_done),
            'chunks sent': str(self._chunks_sent),
            'late chunks': str(self._late_chunks),
            'refused messages': str(self._refused),
            'last refusal': self._last_refusal,
            'last abort': self._last_abort,
            'worst plan deviation (m)': f'{self._worst_plan_deviation:.3g}',
        }
        now = now_s(self)
        for link in self._links:
            a = link.name
            age = now - link.view.received if link.view is not None else math.inf
            values[f'{a} state age (s)'] = f'{age:.3f}' if math.isfinite(age) else 'never'
            values[f'{a} state age median / p99 (ms)'] = _percentiles(link.state_ages)
            values[f'{a} samples age median / p99 (ms)'] = _percentiles(link.sample_ages)
            values[f'{a} used state age median / p99 (ms)'] = _percentiles(link.used_ages)
            offset = link.clock_offset(now)
            values[f'{a} clock offset (ms)'] = (
                'none: one /clock (use_sim_time)' if self._sim_time else
                f'{offset * 1e3:+.2f}' if math.isfinite(offset) else 'unknown')
            values[f'{a} sample gaps'] = str(link.sample_gaps)
            values[f'{a} limits'] = ('unknown' if link.limits is None else
                                     self._limit_problem(link) or "within the axis' own")
        status = DiagnosticStatus(name=f'{self.get_name()}: stage', hardware_id='piezoworm stage')
        if problem:
            status.level, status.message = DiagnosticStatus.ERROR, problem
        elif self._late_chunks:
            status.level, status.message = DiagnosticStatus.WARN, 'late trajectory chunks'
        else:
            status.level, status.message = DiagnosticStatus.OK, 'ok'
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(arr)

    def shutdown(self) -> None:
        """End the active job (its goal aborted) or the homing run and stop the axes."""
        if self._active is not None:
            self._end_active('stage node shutting down')
        if self._homing is not None:
            self._end_homing('stage node shutting down')

    def destroy_node(self) -> None:
        destroy_waitables(self)
        super().destroy_node()

    @property
    def busy(self) -> bool:
        """Whether a job or a homing run is active."""
        return self._active is not None or self._homing is not None


def main(args=None) -> int:
    """Entry point of the ``stage_node`` console script (SIGINT / SIGTERM: clean exit 0)."""
    stop = []

    def on_signal(signum, frame):
        stop.append(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        # rclpy's own signal handlers stay off: main() handles SIGINT and SIGTERM itself, so
        # that a signal ends the spin loop between callbacks
        with ros_context(args, signal_handler_options=SignalHandlerOptions.NO):
            try:
                node = StageNode()
            except (InvalidParameterValueException, ParameterException, ParameterError) as exc:
                print(f'stage_node: bad parameter: {exc}', file=sys.stderr)
                return 2
            executor = events_executor()
            executor.add_node(node)
            freeze_heap()
            try:
                while not stop and rclpy.ok():
                    executor.spin_once(timeout_sec=0.1)
            finally:
                node.shutdown()
                deadline = time.monotonic() + SHUTDOWN_FLUSH
                while time.monotonic() < deadline and rclpy.ok():
                    executor.spin_once(timeout_sec=0.02)   # the aborted goal's result
                node._closing = True
                executor.remove_node(node)
                node.destroy_node()
                executor.shutdown(timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == '__main__':
    sys.exit(main())
