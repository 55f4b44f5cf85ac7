"""``stage_node``: XY planning and streaming for the axis nodes, actions, profile topics.

    ros2 run piezoworm_ros stage_node --ros-args -r __node:=stage [--params-file config/stage.yaml]

One job at a time (a ``~/move_to`` or ``~/follow_profile`` goal, or a ``~/profile`` /
``~/path`` message): the node plans it in the core (:mod:`piezoworm_ros.core.planner`,
:mod:`piezoworm_ros.core.stage_planner`) from the setpoints the axes hold, and streams each
axis' part to ``/<axis>/trajectory`` as ``trajectory_msgs/JointTrajectory`` chunks:

- one time base for all axes: the node's ROS clock; a chunk's points carry absolute times
  ``header.stamp + time_from_start`` on a grid of ``point_period`` shared by all chunks of a
  job, and the motion starts ``start_delay`` after planning;
- every ``chunk_period`` the node sends the points from the last point already sent (so the
  newer chunk replaces the older one from a point they share) up to ``lookahead`` ahead of
  now (a job's first chunk only to ``2 chunk_period`` past the start, so that it arrives
  quickly, and the rest right after it); the axes therefore hold up to
  ``lookahead - chunk_period`` of future points, and a stream that stops (job finished,
  node gone) holds its last point;
- before planning, the node waits for states the axes sent after the job was taken up that
  show them holding (bounded; else the job aborts with what they showed), and plans from
  their setpoints; during the job it checks that each axis' setpoint at its state's stamp
  is the plan's (``plan_tolerance``, 0.1 s), so an axis that refused a chunk or whose loop
  paused (CPU starvation) aborts the job with that reason instead of ending it off target.

A new job preempts the active one (a goal is aborted with the reason): streaming stops, both
axes are stopped through ``/<axis>/stop`` (controlled) and the new job is planned from where
they then hold. A cancel does the same and ends the goal canceled. If an axis reports
``MODE_FAULT`` or publishes no state for ``axis_timeout``, the job is aborted with that
reason, the other axes are stopped and ``~/state`` shows ``MODE_FAULT`` and the reason.

Tracking error (``FollowProfile`` result, ``~/state``): eq. (11) from the axes' own state
streams (``AxisState.error`` = setpoint - measured position, at ``AxisState.header.stamp``)
over the profile's first to last point, pairing each sample of the first axis with the
nearest-in-time sample of the other axis within ``pair_tolerance``
(:class:`~piezoworm_ros.core.stage_planner.TrackingAccumulator`).
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import rclpy
from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Path
from rcl_interfaces.msg import SetParametersResult
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.exceptions import InvalidParameterValueException, ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from piezoworm_interfaces.action import FollowProfile, MoveStage
from piezoworm_interfaces.msg import AxisState, StageState
from piezoworm_ros.core.axis_loop import MODE_NAMES
from piezoworm_ros.core.planner import MoveLimits, PlanningError, TimedProfile, \
    time_parameterise_path
from piezoworm_ros.core.stage_planner import (StagePlan, TrackingAccumulator,
                                              plan_stage_move, plan_stage_profile)
from piezoworm_ros.parameter_schema import ParameterSchema, ParamSpec
from piezoworm_ros.ros_context import ros_context

LOOP_PERIOD = 0.01        # s, period of a job's loop (streaming checks, completion, faults)
FEEDBACK_PERIOD = 0.05    # s, action feedback at 20 Hz
DIAGNOSTICS_PERIOD = 1.0  # s
STOP_CALL_TIMEOUT = 2.0   # s, bound on each /<axis>/stop call
HOLD_WAIT = 1.0           # s, bound on waiting for the axes to hold after a stop
START_HOLD_WAIT = 5.0     # s, bound on waiting for fresh holding states before planning
SHUTDOWN_WAIT = 1.2      # s, bound on ending the active job at shutdown
STOP_STAMP_MARGIN = 0.002  # s, transport delay allowed for in _wait_holding
STOP_AFTER_CHUNK = 0.03   # s, a stop call waits this long after the last chunk sent
LAG_WINDOW = 6000         # state samples (30 s at 200 Hz) over which an axis' time lag is
                          # taken (min): long, so that a backlog of this node's own cannot
                          # pass for lag and let old states pass for fresh ones
LAG_LIMIT = 10.0          # s, how far the axes' state time may lag before a job is abandoned
PLAN_DEVIATION_TIME = 0.1  # s of axis time off the streamed plan before a job is aborted

AXES_SPEC = ParamSpec('axes', ['x', 'y'], 'names of the axis nodes (the first is '
                      'StageState.x, the second y); also the joint names of profiles',
                      read_only=True)
_GLOBAL_SPECS = [
    ParamSpec('path_speed', 1e-4, 'speed along a ~/path, m/s', (1e-9, 0.1)),
    ParamSpec('chunk_period', 0.05, 'period of the streamed trajectory chunks, s', (0.005, 1.0)),
    ParamSpec('lookahead', 0.5, 'how far ahead of now the streamed points reach, s '
              '(>= 2 chunk_period)', (0.02, 10.0)),
    ParamSpec('point_period', 1e-3, 'spacing of the streamed points, s', (1e-4, 0.1)),
    ParamSpec('start_delay', 0.5, 'time from planning a job to its first motion, s',
              (0.01, 2.0)),
    ParamSpec('state_rate_hz', 50.0, 'rate of ~/state, Hz', (1.0, 1000.0)),
    ParamSpec('axis_timeout', 1.0, 'an axis with no state for this long is lost, s',
              (0.01, 60.0)),
    ParamSpec('tolerance', 1e-7, 'default ~/move_to tolerance (distance to the goal), m',
              (1e-9, 1e-3)),
    ParamSpec('settle_time', 0.05, 'a job succeeds once within tolerance of its last point '
              'this long, s', (0.0, 10.0)),
    ParamSpec('settle_timeout', 2.0, 'a job aborts if not settled this long after the '
              'planned arrival, s', (0.01, 60.0)),
    ParamSpec('approach_dwell', 0.2, 'hold at a profile\'s first point after an approach move '
              'before the profile starts, s', (0.0, 10.0)),
    ParamSpec('pair_tolerance', 0.01, 'largest time offset of paired x/y state samples for '
              'eq. 11, s', (1e-5, 1.0)),
    ParamSpec('plan_tolerance', 2e-5, 'a job aborts when an axis\' setpoint stays further than '
              'this from the streamed plan (at the states\' stamps) for 0.1 s, m',
              (1e-10, 1e-3)),
]
#: per-axis parameters, declared as <axis>.<name>
_AXIS_SPECS = [
    ParamSpec('max_velocity', 1e-3, 'velocity limit, m/s', (1e-9, 1.0)),
    ParamSpec('max_acceleration', 1e-2, 'acceleration limit, m/s^2', (1e-9, 100.0)),
    ParamSpec('max_jerk', 1.0, 'jerk limit, m/s^3; 0 = acceleration-limited', (0.0, 1e6)),
    ParamSpec('travel_min', -0.025, 'lower soft travel limit, m', (-1.0, 1.0)),
    ParamSpec('travel_max', 0.025, 'upper soft travel limit, m', (-1.0, 1.0)),
]


def _stage_rules(axes: list[str]):
    """The cross-parameter rules of the stage's parameters."""
    def rules(v) -> str:
        if v['lookahead'] < 2.0 * v['chunk_period']:
            return (f'lookahead ({v["lookahead"]!r} s) must be at least twice chunk_period '
                    f'({v["chunk_period"]!r} s) so that the axes never run dry')
        if v['point_period'] > v['chunk_period']:
            return (f'point_period ({v["point_period"]!r} s) must not exceed chunk_period '
                    f'({v["chunk_period"]!r} s)')
        for axis in axes:
            lo, hi = v[f'{axis}.travel_min'], v[f'{axis}.travel_max']
            if not lo < hi:
                return (f'{axis}.travel_min ({lo!r} m) must be below {axis}.travel_max '
                        f'({hi!r} m)')
        return ''
    return rules


def stage_schema(axes: list[str]) -> ParameterSchema:
    """The stage node's parameters for ``axes`` (``axes`` itself is declared first)."""
    specs = list(_GLOBAL_SPECS)
    for axis in axes:
        specs += [ParamSpec(f'{axis}.{s.name}', s.default, f'axis {axis}: {s.description}',
                            s.range) for s in _AXIS_SPECS]
    return ParameterSchema(specs, _stage_rules(axes))


def _now_s(node: Node) -> float:
    return node.get_clock().now().nanoseconds * 1e-9


def _split_ns(t: float) -> tuple[int, int]:
    """(seconds, nanoseconds) of ``t`` to the nanosecond: ``t * 1e9`` near 1.8e18 would
    round to 256 ns, so the whole seconds are split off first (exactly)."""
    sec = math.floor(t)
    ns = int(round((t - sec) * 1e9))
    return (sec + 1, ns - 1_000_000_000) if ns >= 1_000_000_000 else (sec, ns)


def _to_time(t: float) -> Time:
    sec, ns = _split_ns(t)
    return Time(sec=sec, nanosec=ns)


def _to_duration(t: float) -> Duration:
    sec, ns = _split_ns(t)
    return Duration(sec=sec, nanosec=ns)


def _stamp_s(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def profile_from_trajectory(msg: JointTrajectory, axes: list[str], limits, travel) -> TimedProfile:
    """A validated :class:`TimedProfile` (columns in ``axes`` order) from a trajectory.

    Joints must name exactly the axes (any order); each point needs one position per
    joint; ``time_from_start`` is relative to the profile's start; velocities,
    accelerations and ``header.stamp`` are ignored. Raises PlanningError with the reason.
    """
    names = list(msg.joint_names)
    if len(names) != len(set(names)) or sorted(names) != sorted(axes):
        raise PlanningError(f'joint_names {names} must name the axes {axes} once each '
                            f'(any order)')
    if len(msg.points) < 2:
        raise PlanningError(f'a profile needs at least 2 points, got {len(msg.points)}')
    order = [names.index(a) for a in axes]
    times = np.empty(len(msg.points))
    pos = np.empty((len(msg.points), len(axes)))
    for k, pt in enumerate(msg.points):
        if len(pt.positions) != len(names):
            raise PlanningError(f'point {k} has {len(pt.positions)} positions for '
                                f'{len(names)} joints')
        times[k] = pt.time_from_start.sec + pt.time_from_start.nanosec * 1e-9
        pos[k] = [pt.positions[i] for i in order]
    return TimedProfile(times, pos, limits, travel, axis_names=axes)


def profile_from_path(msg: Path, axes: list[str], speed: float, limits, travel,
                      point_period: float) -> TimedProfile:
    """A :class:`TimedProfile` along a ``nav_msgs/Path`` (pose x, y -> the two axes) at ``speed``.

    Stop-at-corner timing of :func:`time_parameterise_path`; orientation, z and the frame
    are ignored. Raises PlanningError with the reason.
    """
    if len(axes) != 2:
        raise PlanningError(f'a path needs exactly 2 axes, the stage has {len(axes)}')
    if len(msg.poses) < 2:
        raise PlanningError(f'a path needs at least 2 poses, got {len(msg.poses)}')
    pts = np.array([[p.pose.position.x, p.pose.position.y] for p in msg.poses], dtype=float)
    prof = time_parameterise_path(pts, speed, limits, sample_period=point_period)
    if prof.times.size < 2:
        raise PlanningError('a path needs at least 2 distinct poses')
    return TimedProfile(prof.times, prof.positions, limits, travel, axis_names=axes)


@dataclass
class Job:
    """One thing the stage does: a move or a profile, from a goal or a topic."""

    kind: str                      # 'move' or 'profile'
    source: str                    # 'move_to', 'follow_profile', 'profile topic', 'path topic'
    goal_handle: object = None
    target: np.ndarray | None = None
    profile: TimedProfile | None = None
    max_velocity: float = 0.0
    tolerance: float = 0.0
    error: str = ''                # validation failure: the job aborts at once with it
    stop_reason: str = ''          # set to end the job early (preempted, stopped, shutdown)
    plan: StagePlan | None = None
    accumulator: TrackingAccumulator | None = None
    done: threading.Event = field(default_factory=threading.Event)
    seq: int = 0                   # creation order of the active jobs


class StageNode(Node):
    """The stage node (see the module docstring)."""

    def __init__(self, node_name: str = 'stage', **kwargs) -> None:
        super().__init__(node_name, **kwargs)
        self._cb = ReentrantCallbackGroup()
        self._lock = threading.RLock()       # axis states, active job, counters
        self._goal_lock = threading.Lock()   # terminal calls on goal handles
        self._job: Job | None = None
        self._last_job: Job | None = None
        self._shutting_down = False
        self._closing = False                # set just before the node is destroyed
        self._refused = 0
        self._last_refusal = ''
        self._last_abort = ''
        self._chunks_sent = 0
        self._late_chunks = 0
        self._jobs_done = 0
        self._last_chunk_mono = -math.inf
        self._worst_plan_deviation = 0.0     # of the jobs so far, m
        self._seq = 0
        self._running: list[Job] = []        # jobs made active and not yet ended
        self._jobs_by_goal: dict[bytes, Job] = {}

        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.declare_parameter(AXES_SPEC.name, AXES_SPEC.default, AXES_SPEC.descriptor())
        self.axes = list(self.get_parameter('axes').value)
        self._schema = stage_schema(self.axes)
        self._schema.declare(self)

        self._axis_state: dict[str, AxisState | None] = {a: None for a in self.axes}
        self._axis_rx: dict[str, float] = {a: -math.inf for a in self.axes}  # monotonic
        # how far each axis' state stamps are behind this node's clock (recent samples)
        self._axis_lag = {a: deque(maxlen=LAG_WINDOW) for a in self.axes}
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                              history=HistoryPolicy.KEEP_LAST)
        # a deep queue (2 s of states at 200 Hz) keeps the samples for eq. 11 when this
        # node falls behind (depth 50 lost over half of them at a load average of 8);
        # decisions on fresh states use the stamps (see _wait_holding); a deeper one
        # would leave the node working through seconds of old states
        best_effort = QoSProfile(depth=400, reliability=ReliabilityPolicy.BEST_EFFORT,
                                 history=HistoryPolicy.KEEP_LAST)
        self._traj_pub = {a: self.create_publisher(JointTrajectory, f'/{a}/trajectory', reliable)
                          for a in self.axes}
        self._stop_cli = {a: self.create_client(Trigger, f'/{a}/stop', callback_group=self._cb)
                          for a in self.axes}
        for i, a in enumerate(self.axes):
            self.create_subscription(AxisState, f'/{a}/state',
                                     lambda msg, i=i: self._on_axis_state(i, msg),
                                     best_effort, callback_group=self._cb)
        self._state_pub = self.create_publisher(StageState, '~/state', 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(JointTrajectory, '~/profile', self._on_profile_msg, 10,
                                 callback_group=self._cb)
        self.create_subscription(Path, '~/path', self._on_path_msg, 10, callback_group=self._cb)
        self.create_service(Trigger, '~/stop', self._on_stop, callback_group=self._cb)
        self._move_server = ActionServer(
            self, MoveStage, '~/move_to', execute_callback=self._execute_goal,
            goal_callback=lambda req: GoalResponse.ACCEPT,
            handle_accepted_callback=lambda gh: self._accept_goal(gh, 'move_to'),
            cancel_callback=lambda gh: CancelResponse.ACCEPT, callback_group=self._cb)
        self._follow_server = ActionServer(
            self, FollowProfile, '~/follow_profile', execute_callback=self._execute_goal,
            goal_callback=lambda req: GoalResponse.ACCEPT,
            handle_accepted_callback=lambda gh: self._accept_goal(gh, 'follow_profile'),
            cancel_callback=lambda gh: CancelResponse.ACCEPT, callback_group=self._cb)
        self._state_timer = self.create_timer(1.0 / self._p('state_rate_hz'),
                                              self._publish_state, callback_group=self._cb)
        self.create_timer(DIAGNOSTICS_PERIOD, self._publish_diagnostics, callback_group=self._cb)
        self.get_logger().info(f'stage on axes {self.axes}: streaming chunks every '
                               f'{self._p("chunk_period")} s, {self._p("lookahead")} s ahead')

    # ------------------------------------------------------------------ parameters

    def _p(self, name: str) -> float:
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
            reason = schema.check(proposed, schema.values(self))
            if reason:
                return SetParametersResult(successful=False, reason=reason)
        if 'state_rate_hz' in proposed and hasattr(self, '_state_timer'):
            rate = float(proposed['state_rate_hz'])
            self.destroy_timer(self._state_timer)
            self._state_timer = self.create_timer(1.0 / rate, self._publish_state,
                                                  callback_group=self._cb)
        return SetParametersResult(successful=True)

    def limits(self, max_velocity: float = 0.0) -> list[MoveLimits]:
        """The axes' MoveLimits from the parameters, velocity capped by ``max_velocity`` > 0."""
        out = []
        for a in self.axes:
            v = self._p(f'{a}.max_velocity')
            if max_velocity > 0.0:
                v = min(v, max_velocity)
            jerk = self._p(f'{a}.max_jerk')
            out.append(MoveLimits(v, self._p(f'{a}.max_acceleration'),
                                  jerk if jerk > 0.0 else math.inf))
        return out

    def travel(self) -> list[tuple[float, float]]:
        """The axes' soft travel ranges, m."""
        return [(self._p(f'{a}.travel_min'), self._p(f'{a}.travel_max')) for a in self.axes]

    # ------------------------------------------------------------------ axis states

    def _on_axis_state(self, index: int, msg: AxisState) -> None:
        """Keep the newest state of the axis (by stamp) and feed the active job's eq. 11."""
        axis = self.axes[index]
        stamp = _stamp_s(msg.header.stamp)
        lag = _now_s(self) - stamp
        with self._lock:
            # callbacks run on several threads: an older message handled late must not
            # replace a newer one (jobs plan from the latest setpoints)
            held = self._axis_state[axis]
            if held is None or stamp > _stamp_s(held.header.stamp):
                self._axis_state[axis] = msg
            self._axis_rx[axis] = time.monotonic()
            self._axis_lag[axis].append(lag)
            job = self._job
        if job is not None and job.accumulator is not None:
            with self._lock:
                job.accumulator.add(index, _stamp_s(msg.header.stamp), msg.error)

    def axis_problem(self, require_seen: bool = True) -> str:
        """Why the axes cannot be used now ('' if they can): fault, timeout, never seen."""
        now = time.monotonic()
        timeout = self._p('axis_timeout')
        with self._lock:
            for a in self.axes:
                st = self._axis_state[a]
                if st is None:
                    if require_seen:
                        return f'axis {a}: no state received on /{a}/state yet'
                    continue
                age = now - self._axis_rx[a]
                if age > timeout:
                    return (f'axis {a}: no state for {age:.2f} s (axis_timeout '
                            f'{timeout:g} s)')
                if st.mode == AxisState.MODE_FAULT:
                    return f'axis {a} fault: {st.fault or "(no reason given)"}'
        return ''

    def _faulty_axes(self) -> set[str]:
        now = time.monotonic()
        timeout = self._p('axis_timeout')
        with self._lock:
            return {a for a in self.axes
                    if self._axis_state[a] is None or now - self._axis_rx[a] > timeout
                    or self._axis_state[a].mode == AxisState.MODE_FAULT}

    def _states(self) -> list[AxisState]:
        with self._lock:
            return [self._axis_state[a] for a in self.axes]

    # ------------------------------------------------------------------ axis commands

    def stop_axes(self, axes=None) -> str:
        """Call /<axis>/stop on ``axes`` (default all); '' or the failures.

        Waits until the last trajectory chunk is ``STOP_AFTER_CHUNK`` old first: the chunk
        (topic) and the stop (service) travel separately, and a chunk that overtook the
        stop would be taken up by the stopped axis.
        """
        wait = self._last_chunk_mono + STOP_AFTER_CHUNK - time.monotonic()
        if wait > 0.0:
            time.sleep(wait)
        futures = {}
        for a in axes if axes is not None else self.axes:
            cli = self._stop_cli[a]
            if not cli.service_is_ready():
                futures[a] = None
                continue
            futures[a] = cli.call_async(Trigger.Request())
        deadline = time.monotonic() + STOP_CALL_TIMEOUT
        problems = []
        for a, fut in futures.items():
            if fut is None:
                problems.append(f'/{a}/stop not available')
                continue
            while not fut.done() and time.monotonic() < deadline:
                time.sleep(0.005)
            if not fut.done():
                problems.append(f'/{a}/stop timed out')
            elif fut.result() is None or not fut.result().success:
                res = fut.result()
                problems.append(f'/{a}/stop refused: {res.message if res else "no response"}')
        return '; '.join(problems)

    def _wait_holding(self, timeout: float = HOLD_WAIT) -> str:
        """Wait (bounded) until every axis reports, in a state newer than the ones seen at the
        call, that it holds (the controlled stop is over) or cannot move (fault, disabled).

        Returns '' once they do, else what the axes showed when the time was up.
        """
        # only states stamped after the stop count: at the stop's answer the axis' time is at
        # least the stage's clock minus that axis' time lag (a backlog of older states in
        # this node's queue must not pass for "holding")
        now = _now_s(self)
        since = []
        with self._lock:
            for a, s in zip(self.axes, (self._axis_state[a] for a in self.axes)):
                t = _stamp_s(s.header.stamp) if s is not None else -math.inf
                lag = min(self._axis_lag[a]) if self._axis_lag[a] else 0.0
                since.append(max(t, now - lag - STOP_STAMP_MARGIN))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not self._shutting_down:
            states = self._states()
            if all(s is not None and _stamp_s(s.header.stamp) > t0
                   and s.mode in (AxisState.MODE_HOLDING, AxisState.MODE_FAULT,
                                  AxisState.MODE_DISABLED) for s, t0 in zip(states, since)):
                return ''
            time.sleep(0.005)
        now = _now_s(self)
        return '; '.join(
            f'axis {a}: ' + ('no state' if s is None else
                             f'{MODE_NAMES.get(s.mode, s.mode)}, latest state '
                             f'{now - _stamp_s(s.header.stamp):.3f} s old (needed: after '
                             f'{now - t0:.3f} s ago)')
            for a, s, t0 in zip(self.axes, self._states(), since))

    def _send_chunk(self, plan: StagePlan, k_from: int, t_to: float) -> int:
        times, pos, k_last = plan.chunk(k_from, t_to)
        stamp = float(times[0])
        header_stamp = _to_time(stamp)
        for i, a in enumerate(self.axes):
            msg = JointTrajectory()
            msg.header.stamp = header_stamp
            msg.header.frame_id = 'stage'
            msg.joint_names = [a]
            msg.points = [JointTrajectoryPoint(positions=[float(p)],
                                               time_from_start=_to_duration(t - stamp))
                          for t, p in zip(times, pos[i])]
            self._traj_pub[a].publish(msg)
        with self._lock:
            self._chunks_sent += 1
            self._last_chunk_mono = time.monotonic()
        return k_last

    # ------------------------------------------------------------------ jobs

    def _preempt(self, job: Job, reason: str) -> None:
        """Make ``job`` the active job; the previous one ends with ``reason``."""
        with self._lock:
            old = self._job
            self._job = job
            self._seq += 1
            job.seq = self._seq
            self._running.append(job)
        if old is not None:
            old.stop_reason = reason
            self._terminate(old, 'abort')

    def _terminate(self, job: Job, how: str) -> bool:
        """Exactly one terminal call per goal: abort / succeed / canceled if still active."""
        gh = job.goal_handle
        if gh is None:
            return True
        with self._goal_lock:
            if not gh.is_active:
                return False
            getattr(gh, {'abort': 'abort', 'succeed': 'succeed', 'cancel': 'canceled'}[how])()
            return True

    def _validate(self, job: Job) -> None:
        """Fill job.error for a request that must be refused (cheap checks, no motion)."""
        try:
            if job.kind == 'move':
                if not (math.isfinite(job.max_velocity) and job.max_velocity >= 0.0):
                    raise PlanningError(f'max_velocity must be finite and >= 0 (0 = default), '
                                        f'got {job.max_velocity!r} m/s')
                if not (math.isfinite(job.tolerance) and job.tolerance >= 0.0):
                    raise PlanningError(f'tolerance must be finite and >= 0 (0 = default), '
                                        f'got {job.tolerance!r} m')
                for a, v, (lo, hi) in zip(self.axes, map(float, job.target), self.travel()):
                    if not math.isfinite(v):
                        raise PlanningError(f'target {a} must be finite, got {v!r}')
                    if not lo <= v <= hi:
                        raise PlanningError(f'target {a} = {v:.9g} m is outside travel '
                                            f'[{lo:.9g}, {hi:.9g}] m')
        except PlanningError as exc:
            job.error = str(exc)

    def _accept_goal(self, goal_handle, action: str) -> None:
        req = goal_handle.request
        if action == 'move_to':
            job = Job('move', 'move_to', goal_handle, target=np.array([req.x, req.y]),
                      max_velocity=req.max_velocity, tolerance=req.tolerance)
            if len(self.axes) != 2:
                job.error = f'MoveStage needs 2 axes, the stage has {len(self.axes)}'
            self._validate(job)
        else:
            job = Job('profile', 'follow_profile', goal_handle)
            try:
                job.profile = profile_from_trajectory(req.profile, self.axes, self.limits(),
                                                      self.travel())
            except PlanningError as exc:
                job.error = f'refused profile: {exc}'
        self._jobs_by_goal[bytes(goal_handle.goal_id.uuid)] = job
        if not job.error:
            # single goal: a valid new goal preempts (aborts) the active one
            self._preempt(job, f'preempted by a new {action} goal')
        goal_handle.execute()

    def _execute_goal(self, goal_handle):
        job = self._jobs_by_goal.pop(bytes(goal_handle.goal_id.uuid))
        result_type = MoveStage.Result if job.kind == 'move' else FollowProfile.Result
        if job.error:
            self.get_logger().warning(f'{job.source} goal refused: {job.error}')
            self._terminate(job, 'abort')
            return result_type(success=False, message=job.error)
        outcome, fields = self._run_job(job)
        self._terminate(job, outcome)
        return result_type(**fields)

    def _refuse_topic(self, what: str, reason: str) -> None:
        with self._lock:
            self._refused += 1
            self._last_refusal = f'{what}: {reason}'
        self.get_logger().warning(f'refused {what}: {reason}', throttle_duration_sec=1.0)

    def _on_profile_msg(self, msg: JointTrajectory) -> None:
        try:
            prof = profile_from_trajectory(msg, self.axes, self.limits(), self.travel())
        except PlanningError as exc:
            self._refuse_topic('~/profile message', str(exc))
            return
        self._start_topic_job(Job('profile', 'profile topic', profile=prof))

    def _on_path_msg(self, msg: Path) -> None:
        try:
            prof = profile_from_path(msg, self.axes, self._p('path_speed'), self.limits(),
                                     self.travel(), self._p('point_period'))
        except PlanningError as exc:
            self._refuse_topic('~/path message', str(exc))
            return
        self._start_topic_job(Job('profile', 'path topic', profile=prof))

    def _start_topic_job(self, job: Job) -> None:
        self._preempt(job, f'preempted by a {job.source} message')
        threading.Thread(target=self._run_topic_job, args=(job,), daemon=True,
                         name=f'stage {job.source}').start()

    def _run_topic_job(self, job: Job) -> None:
        outcome, fields = self._run_job(job)
        level = self.get_logger().info if outcome == 'succeed' else self.get_logger().warning
        level(f'{job.source}: {fields.get("message", outcome)}')

    def _on_stop(self, request, response):
        with self._lock:
            job = self._job
        if job is not None and not job.done.is_set():
            job.stop_reason = 'stopped by ~/stop'
            self._terminate(job, 'abort')
            job.done.wait(STOP_CALL_TIMEOUT + HOLD_WAIT + 1.0)
        problems = self.stop_axes()
        response.success = not problems
        response.message = problems or 'stage stopped, axes holding'
        return response

    def _run_job(self, job: Job) -> tuple[str, dict]:
        """Run a job to its end; returns (terminal call, result fields)."""
        try:
            return self._run_job_inner(job)
        except Exception as exc:  # never leave a goal without its terminal call
            self.get_logger().error(f'{job.source}: internal error: {exc!r}')
            self.stop_axes()
            return 'abort', {'success': False, 'message': f'internal error: {exc!r}'}
        finally:
            with self._lock:
                if self._job is job:
                    self._job = None
                self._last_job = job
                self._jobs_done += 1
            job.done.set()

    def _wait_previous(self, job: Job) -> None:
        """Wait (bounded) until every job created before ``job`` has ended."""
        deadline = time.monotonic() + STOP_CALL_TIMEOUT + HOLD_WAIT + 1.0
        while time.monotonic() < deadline and not job.stop_reason:
            with self._lock:
                if not any(j.seq < job.seq for j in self._running):
                    return
            time.sleep(0.005)

    def _ended(self, job: Job, how: str, message: str, extra: dict) -> tuple[str, dict]:
        if how != 'succeed':
            with self._lock:
                self._last_abort = f'{job.source}: {message}'
        fields = dict(extra, success=(how == 'succeed'), message=message)
        return how, fields

    def _result_fields(self, job: Job, t_start: float) -> dict:
        states = self._states()
        if job.kind == 'move':
            x = states[0].position if states[0] else math.nan
            y = states[1].position if states[1] else math.nan
            tgt = job.target
            return {'final_x': x, 'final_y': y,
                    'final_error': math.hypot(x - tgt[0], y - tgt[1]),
                    'elapsed': _now_s(self) - t_start}
        acc = job.accumulator
        return {'rms_error': acc.rms if acc else 0.0, 'max_error': acc.max_error if acc else 0.0,
                'duration': job.profile.duration if job.profile else 0.0,
                'samples': acc.count if acc else 0}

    def _run_job_inner(self, job: Job) -> tuple[str, dict]:
        try:
            return self._run_job_body(job)
        finally:
            with self._lock:
                if job in self._running:
                    self._running.remove(job)

    def _run_job_body(self, job: Job) -> tuple[str, dict]:
        t_start = _now_s(self)
        self._wait_previous(job)
        if job.stop_reason:
            return self._ended(job, 'abort', job.stop_reason, {})
        problem = self.axis_problem()
        if problem:
            return self._ended(job, 'abort', problem, {})
        # plan from states the axes sent after now (less their usual lag): after a stop, or
        # an axis loop catching up on a backlog, older ones show a setpoint it has left
        not_holding = self._wait_holding(START_HOLD_WAIT)
        if not_holding:
            return self._ended(job, 'abort', f'the axes do not hold still at the start of the '
                               f'job ({not_holding})', {})
        states = self._states()
        start = [s.setpoint for s in states]
        t0 = _now_s(self) + self._p('start_delay')
        try:
            if job.kind == 'move':
                plan = plan_stage_move(start, job.target, self.limits(job.max_velocity), t0,
                                       self.travel(), self.axes, self._p('point_period'))
            else:
                plan = plan_stage_profile(start, job.profile, self.limits(), t0,
                                          self._p('approach_dwell'), self._p('point_period'))
        except PlanningError as exc:
            return self._ended(job, 'abort', f'planning failed: {exc}', {})
        job.plan = plan
        if job.kind == 'profile':
            with self._lock:
                job.accumulator = TrackingAccumulator(len(self.axes), plan.track_start,
                                                      plan.track_end, self._p('pair_tolerance'))
        tolerance = job.tolerance if job.tolerance > 0.0 else self._p('tolerance')
        settle_time = self._p('settle_time')
        chunk_period = self._p('chunk_period')
        lookahead = self._p('lookahead')
        k_next = plan.first_index()
        k_end = plan.last_index()
        last_chunk = -math.inf
        last_feedback = -math.inf
        settled_since = None
        off_since: dict[str, float] = {}     # axis -> stamp since which it is off the plan
        streaming = True
        while True:
            now = _now_s(self)
            mono = time.monotonic()
            # ---- end early: preempted / stopped / shutdown / cancel / axis fault
            if self._shutting_down and not job.stop_reason:
                job.stop_reason = 'stage node shutting down'
            if job.stop_reason:
                self.stop_axes()
                self._wait_holding()
                return self._ended(job, 'abort', job.stop_reason,
                                   self._result_fields(job, t_start))
            gh = job.goal_handle
            if gh is not None and gh.is_cancel_requested:
                problems = self.stop_axes()
                self._wait_holding()
                msg = 'canceled: axes stopped' + (f' ({problems})' if problems else '')
                return self._ended(job, 'cancel', msg, self._result_fields(job, t_start))
            problem = self.axis_problem()
            if problem:
                others = [a for a in self.axes if a not in self._faulty_axes()]
                self.stop_axes(others)
                self.get_logger().error(f'{job.source} aborted: {problem}')
                return self._ended(job, 'abort', problem, self._result_fields(job, t_start))
            states = self._states()
            off_plan = self._off_plan(plan, states, off_since)
            if off_plan:
                self.stop_axes()
                self._wait_holding()
                self.get_logger().error(f'{job.source} aborted: {off_plan}')
                return self._ended(job, 'abort', off_plan, self._result_fields(job, t_start))
            # ---- stream
            if streaming and mono - last_chunk >= chunk_period:
                if last_chunk > -math.inf and mono - last_chunk > 2.0 * chunk_period:
                    with self._lock:
                        self._late_chunks += 1
                if last_chunk == -math.inf:
                    # first a short chunk: a long one takes tens of ms to build, send and
                    # take in, and the first must reach the axes before the motion starts;
                    # right after it the rest of the lookahead
                    k_next = self._send_chunk(plan, k_next, min(
                        now + lookahead, plan.start_time + 2.0 * chunk_period))
                if k_next < k_end:
                    k_next = self._send_chunk(plan, k_next, now + lookahead)
                last_chunk = mono
                streaming = k_next < k_end
            # ---- feedback (on the states read for the plan check above)
            if gh is not None and mono - last_feedback >= FEEDBACK_PERIOD:
                last_feedback = mono
                self._feedback(job, states, now)
            # ---- completion, judged on the axes' own time (their state stamps): an axis
            # whose loop paused runs the stream later than the stage's clock
            axis_time = min(_stamp_s(s.header.stamp) for s in states)
            if not streaming and axis_time >= plan.end_time:
                if job.kind == 'move':
                    d = math.hypot(states[0].position - job.target[0],
                                   states[1].position - job.target[1])
                    if d <= tolerance:
                        if settled_since is None:
                            settled_since = axis_time
                        if axis_time - settled_since >= settle_time:
                            if gh is not None:
                                self._feedback(job, states, now)   # the final one
                            return self._ended(job, 'succeed',
                                               f'arrived within {tolerance:.3g} m',
                                               self._result_fields(job, t_start))
                    else:
                        settled_since = None
                    if axis_time > plan.end_time + self._p('settle_timeout'):
                        return self._ended(
                            job, 'abort', f'not within tolerance {tolerance:.3g} m '
                            f'{self._p("settle_timeout"):g} s after the planned arrival '
                            f'(distance {d:.3g} m)', self._result_fields(job, t_start))
                elif axis_time > plan.track_end + self._p('pair_tolerance'):
                    with self._lock:
                        job.accumulator.finish()
                    acc = job.accumulator
                    fields = self._result_fields(job, t_start)
                    if acc.count == 0:
                        return self._ended(job, 'abort', 'profile done but no state samples '
                                           'could be paired for eq. 11', fields)
                    if gh is not None:
                        self._feedback(job, states, now)   # the final one: progress 1
                    return self._ended(job, 'succeed', (
                        f'profile done: RMS {acc.rms:.3g} m, max {acc.max_error:.3g} m '
                        f'over {acc.count} samples'), fields)
            if not streaming and now > plan.end_time + self._p('settle_timeout') + LAG_LIMIT:
                self.stop_axes()
                return self._ended(job, 'abort', (
                    f'the axes\' state time ({axis_time:.3f} s) did not reach the end of the '
                    f'job ({plan.end_time:.3f} s) {LAG_LIMIT:g} s after it was due'),
                    self._result_fields(job, t_start))
            time.sleep(LOOP_PERIOD)

    def _off_plan(self, plan: StagePlan, states, off_since: dict[str, float]) -> str:
        """Why an axis does not follow the streamed plan ('' if every axis does).

        An axis runs the streamed points on its own loop time, mapped from the stamps, and
        stamps its state with the same mapping: its setpoint at a state's stamp is the
        plan at that time (measured: within 1e-10 m on moves, 1e-11 m to 1.3e-8 m on a
        20 um circle; once, under heavy load, 4.7 um ahead for 0.13 s at the start of the
        2 mm circle, cause not found yet: hence the default tolerance of 20 um).

        A refused chunk (the axis holds), a stream that ran dry, a paused loop time base
        (the axis runs the stream late) or another command to the axis break that for
        good; a first chunk that reaches the axis a little after its start time breaks it
        only for a moment (the axis then joins the plan where it is). So an axis counts
        as off the plan once it has been further than ``plan_tolerance`` from it for
        ``PLAN_DEVIATION_TIME`` of its own time (``off_since`` keeps since when).
        """
        tolerance = self._p('plan_tolerance')
        for i, (axis, st) in enumerate(zip(self.axes, states)):
            t = _stamp_s(st.header.stamp)
            expected = float(plan.sample(t)[i])
            deviation = st.setpoint - expected
            if abs(deviation) > self._worst_plan_deviation:
                self._worst_plan_deviation = abs(deviation)
            if abs(deviation) <= tolerance:
                off_since.pop(axis, None)
                continue
            since = off_since.setdefault(axis, t)
            if t - since >= PLAN_DEVIATION_TIME:
                return (f'axis {axis} is off the streamed plan: setpoint {st.setpoint:.9g} m '
                        f'at t = {t:.3f} s where the plan is at {expected:.9g} m '
                        f'({deviation:+.3g} m, for {t - since:.3f} s; plan_tolerance '
                        f'{tolerance:g} m); its loop paused (CPU starvation) or it refused '
                        f'a chunk or another command (see /diagnostics)')
        return ''

    def _feedback(self, job: Job, states, now: float) -> None:
        if any(s is None for s in states):
            return
        if job.kind == 'move':
            fb = MoveStage.Feedback(x=states[0].position, y=states[1].position,
                                    remaining=math.hypot(states[0].position - job.target[0],
                                                         states[1].position - job.target[1]))
        else:
            acc = job.accumulator
            current = math.sqrt(sum(s.error ** 2 for s in states))
            axis_time = min(_stamp_s(s.header.stamp) for s in states)
            fb = FollowProfile.Feedback(progress=job.plan.progress(axis_time),
                                        tracking_error=current, rms_error=acc.rms if acc else 0.0)
        try:
            job.goal_handle.publish_feedback(fb)
        except Exception:  # goal ended concurrently
            pass

    # ------------------------------------------------------------------ state, diagnostics

    def _publish_state(self) -> None:
        if self._closing:
            return
        states = self._states()
        msg = StageState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = 'stage'
        if len(states) >= 2 and states[0] is not None and states[1] is not None:
            msg.x, msg.y = states[0].position, states[1].position
            msg.setpoint_x, msg.setpoint_y = states[0].setpoint, states[1].setpoint
            msg.error_x, msg.error_y = states[0].error, states[1].error
            msg.tracking_error = math.hypot(msg.error_x, msg.error_y)
        with self._lock:
            job = self._job
            last = self._last_job
        shown = job or last
        if shown is not None and shown.accumulator is not None:
            msg.rms_error = shown.accumulator.rms
        problem = self.axis_problem(require_seen=False)
        if problem:
            msg.mode, msg.fault = StageState.MODE_FAULT, problem
        elif any(s is None for s in states):
            msg.mode = StageState.MODE_IDLE
            msg.fault = ''
        elif job is not None:
            msg.mode = StageState.MODE_MOVING if job.kind == 'move' else StageState.MODE_PROFILE
        else:
            msg.mode = StageState.MODE_HOLDING
        if job is not None and job.plan is not None:
            msg.progress = job.plan.progress(_now_s(self))
        elif last is not None and last.plan is not None:
            msg.progress = last.plan.progress(_now_s(self))
        self._state_pub.publish(msg)

    def _publish_diagnostics(self) -> None:
        if self._closing:
            return
        problem = self.axis_problem()
        with self._lock:
            job = self._job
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
            now = time.monotonic()
            for a in self.axes:
                age = now - self._axis_rx[a]
                values[f'{a} state age (s)'] = f'{age:.3f}' if math.isfinite(age) else 'never'
                if self._axis_lag[a]:
                    # the least delay from an axis' stamp to here over the window; an
                    # axis out of step with its stream shows in the plan check instead
                    values[f'{a} time lag (s)'] = f'{min(self._axis_lag[a]):.4f}'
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
        """Begin shutting down: the active job ends (its goal aborted), stopping the axes."""
        self._shutting_down = True
        with self._lock:
            job = self._job
        if job is not None:
            job.stop_reason = job.stop_reason or 'stage node shutting down'
            self._terminate(job, 'abort')

    @property
    def busy(self) -> bool:
        """Whether a job is still running."""
        with self._lock:
            return bool(self._running)


def main(args=None) -> int:
    """Entry point of the ``stage_node`` console script (SIGINT / SIGTERM: clean exit 0)."""
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        # rclpy's own signal handlers stay off: main() handles SIGINT and SIGTERM itself, so
        # that a signal ends the spin loop between callbacks (rclpy 7 can otherwise fail
        # inside the executor's wait set once its handler has shut the context down)
        with ros_context(args, signal_handler_options=SignalHandlerOptions.NO):
            try:
                node = StageNode()
            except (InvalidParameterValueException, ParameterException) as exc:
                print(f'stage_node: bad parameter: {exc}', file=sys.stderr)
                return 2
            executor = MultiThreadedExecutor(num_threads=8)
            executor.add_node(node)
            try:
                while not stop.is_set() and rclpy.ok():
                    executor.spin_once(timeout_sec=0.1)
            finally:
                node.shutdown()
                deadline = time.monotonic() + SHUTDOWN_WAIT
                while node.busy and time.monotonic() < deadline and rclpy.ok():
                    executor.spin_once(timeout_sec=0.02)  # serves the /<axis>/stop calls
                node._closing = True
                executor.remove_node(node)
                time.sleep(0.05)  # callbacks already dispatched see _closing and return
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
