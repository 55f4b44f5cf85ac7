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
shown in ``/diagnostics`` as the last refusal); so is a move that would last more than the
longest job even from where the axes can be when it starts, and a ``~/home`` whose velocity
exceeds an axis' limit (once the node has read the axis' limits). One job at a time: a new
accepted goal or message preempts the active job (its goal is aborted with the reason, the
axes are stopped, and the new job plans from where they then hold). ``~/stop`` ends the active
job and stops the axes. All callbacks run on one thread (a single-threaded executor): no
locks, no thread per job, nothing waits on a service.

``~/home`` (Home action) references the axes one after the other, in the order of ``axes``,
through their own ``~/home`` actions (the goal's direction and velocity are passed on);
it is refused while a job runs, and jobs are refused while it runs. It succeeds when every
axis homed; otherwise its result names the axis that failed and why. A cancel or
``~/stop`` ends it (the axis being homed stops, not homed). The sequence is
:class:`~piezoworm_ros.core.stage.homing_sequence.HomingSequence`, carried out by
:class:`~piezoworm_ros.nodes.stage_homing.StageHomer`.

When an axis first reports, the node reads its limits from its parameter service; while the
stage's own planning limits exceed an axis' limits, jobs are refused with that reason (and
``/diagnostics`` says so). The node measures each axis' clock offset (state receipt time minus
stamp, the least of the last second); beyond ``max_clock_offset`` jobs are refused with the
figure. On ``use_sim_time`` every node reads one ``/clock``, so there is no offset between
clocks to measure (and a receipt time is only as fresh as the last ``/clock`` this node
took, which a long callback delays): the check is off and diagnostics say so.

The node is its lifecycle, its goals and its jobs; it owns its parts: the links to the axes
(:class:`~piezoworm_ros.nodes.stage_axes.StageAxes`), ``~/state`` and ``/diagnostics``
(:class:`~piezoworm_ros.nodes.stage_outputs.StageOutputs`) and the ``~/home`` runs
(:class:`~piezoworm_ros.nodes.stage_homing.StageHomer`); a request's checks are
:mod:`piezoworm_ros.core.stage.admission`.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
import queue
import signal
import sys
import time
from types import SimpleNamespace

from nav_msgs.msg import Path
from piezoworm_interfaces.action import FollowProfile, Home, MoveStage
from piezoworm_ros.core.axis.interface import CHUNK_QUEUE_DEPTH
from piezoworm_ros.core.errors import ParameterError
from piezoworm_ros.core.parameters import jerk_limit
from piezoworm_ros.core.planning.planner import MoveLimits, PlanningError, TimedProfile
from piezoworm_ros.core.stage.admission import (check_move_duration, check_move_goal,
                                                check_point_count, check_pose_count,
                                                check_profile_start, move_job,
                                                profile_along_path, profile_from_points,
                                                profile_job)
from piezoworm_ros.core.stage.job import (Feedback, Finish, JobSettings, MOVE, PROFILE,
                                          SendChunk, StageJob, STEP_PERIOD, StepSchedule,
                                          StopAxes)
from piezoworm_ros.nodes.parameters import AXES_SPEC, stage_schema
from piezoworm_ros.nodes.stage_axes import StageAxes
from piezoworm_ros.nodes.stage_homing import HOMING_RUNS, StageHomer
from piezoworm_ros.nodes.stage_outputs import StageOutputs, StageRecord
from piezoworm_ros.ros.cdr import (path_points, path_pose_count, read_joint_trajectory,
                                   trajectory_counts)
from piezoworm_ros.ros.context import (ACTION_RESULT_TIMEOUT, destroy_waitables, freeze_heap,
                                       ros_context)
from piezoworm_ros.ros.parameter_schema import declare, node_values, startup_reason
from piezoworm_ros.ros.stamps import checked_seconds, now_s
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.exceptions import InvalidParameterValueException, ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

SHUTDOWN_FLUSH = 0.2       # s spun after the last stop at shutdown, so that it leaves


def profile_from_trajectory(msg: JointTrajectory, axes: list[str], limits,
                            travel) -> TimedProfile:
    """
    Build a validated :class:`TimedProfile` (columns in ``axes`` order) from a trajectory.

    The points unpacked for :func:`~piezoworm_ros.core.stage.admission.profile_from_points`
    (their count checked first): ``time_from_start`` is relative to the profile's start
    (``header.stamp``, see :meth:`StageNode._profile_spec`); accelerations and efforts are
    checked, not used. Raises PlanningError with the reason.
    """
    points = msg.points
    check_point_count(len(points))
    return profile_from_points(
        msg.joint_names, axes,
        [checked_seconds(pt.time_from_start, f'point {k}: time_from_start', PlanningError)
         for k, pt in enumerate(points)],
        [pt.positions for pt in points], [pt.velocities for pt in points], limits, travel,
        accelerations=[pt.accelerations for pt in points],
        efforts=[pt.effort for pt in points])


def profile_from_path(msg: Path, axes: list[str], speed: float, limits, travel,
                      point_period: float) -> TimedProfile:
    """
    Build a :class:`TimedProfile` along a ``nav_msgs/Path`` (pose x, y -> the axes) at ``speed``.

    The poses' x, y unpacked for :func:`~piezoworm_ros.core.stage.admission.profile_along_path`
    (checked before any point is built); orientation, z and the frame are ignored. Raises
    PlanningError with the reason.
    """
    check_pose_count(len(msg.poses))
    points = [(p.pose.position.x, p.pose.position.y) for p in msg.poses]
    return profile_along_path(points, axes, speed, limits, travel, point_period)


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
        self._pending_specs: dict[int, StageJob] = {}      # by id(goal request)
        # a topic's message is decoded and planned on this worker, its job handed back
        # through _planned, so that a large one never holds up the executor's callbacks
        self._planner = ThreadPoolExecutor(max_workers=1, thread_name_prefix='stage-plan')
        self._planned: queue.SimpleQueue = queue.SimpleQueue()
        self.record = StageRecord()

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
        # chunks and stops: reliable, in order, as deep as the axis' queue
        reliable = QoSProfile(depth=CHUNK_QUEUE_DEPTH, reliability=ReliabilityPolicy.RELIABLE,
                              history=HistoryPolicy.KEEP_LAST)
        self._stage_axes = StageAxes(self, self.axes, reliable, on_state=self._on_axis_state,
                                     keep_samples=self._profile_running)
        self._homer = StageHomer(self, self.axes, self.record,
                                 active_job=self._active_job, refuse=self._refuse,
                                 complete=self._complete,
                                 axis_limits=lambda i: self._stage_axes.links[i].limits)
        self._create_stage_endpoints(reliable)
        self.get_logger().info(f'stage on axes {self.axes}: streaming chunks every '
                               f'{self._p("chunk_period")} s, {self._p("lookahead")} s ahead')

    def _create_stage_endpoints(self, reliable: QoSProfile) -> None:
        """Create the stage's own topics, services, action servers and timers."""
        # a rejected goal carries no reason on the wire: each refusal is published here
        # as it happens, so that a client can tell its user why
        self._refusal_pub = self.create_publisher(String, '~/refusals', reliable)
        # taken raw: the size is checked on the bytes before anything is decoded
        self.create_subscription(JointTrajectory, '~/profile', self._on_profile_msg, 10,
                                 raw=True)
        self.create_subscription(Path, '~/path', self._on_path_msg, 10, raw=True)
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
                         goal_callback=self._homer.on_goal,
                         handle_accepted_callback=self._homer.on_accepted,
                         cancel_callback=self._homer.on_cancel,
                         result_timeout=ACTION_RESULT_TIMEOUT),
        ]
        # a job steps on fresh axis states, or on the step timer when none come. The timer
        # exists only while a job is active or a topic's job is planned (it takes the plan
        # in): a resting stage does not wake for it. It is made anew each time, not reset
        # after a cancel, which rclpy's events executor can miss (a job that never moved)
        self._step_schedule = StepSchedule()
        self._step_timer = None
        self._plans_pending = 0
        self._outputs = StageOutputs(self, self._stage_axes, self.record,
                                     active_job=self._active_job, busy=lambda: self.busy)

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

    def _on_axis_state(self, index: int, msg: SimpleNamespace) -> None:
        taken = self._stage_axes.take_state(index, msg)
        if taken is not None:
            now, changed = taken
            if changed:
                self._outputs.state_changed()
            if self._active is not None and self._step_schedule.on_state(
                    now, self._stage_axes.receipts()):
                self._step()
        self._outputs.publish_state_if_due()
        # the worker's jobs are taken on the states too: the step timer lags behind a backlog
        self._take_planned()

    # ------------------------------------------------------------------ requests -> jobs

    def _move_spec(self, req) -> StageJob:
        """Make the job of a MoveStage request; PlanningError with the reason if bad."""
        target = [float(req.x), float(req.y)]
        v, tol = float(req.max_velocity), float(req.tolerance)
        check_move_goal(self.axes, target, v, tol, self.travel())
        settings = self.settings()
        # a lower bound: the job plans where the axes hold after its stop, within hold_wait
        # of it (else it aborts); axis_timeout is the margin for the stop's own delay
        start = self._stage_axes.move_start(self._active is None,
                                            settings.hold_wait + settings.axis_timeout)
        if start is not None:   # else an axis has not reported: the job is refused for it
            check_move_duration(start[0], target, self.limits(v), v, start[1])
        return move_job(target, v, tol, self.axes, self.limits(v), self.travel(),
                        self._p('point_period'), settings)

    def _profile_job(self, prof: TimedProfile, source: str, start_stamp: float) -> StageJob:
        """Make a profile job; ``start_stamp`` > 0 schedules its time 0 at that ROS time."""
        return profile_job(prof, source, start_stamp, self.axes, self.limits(),
                           self._p('approach_dwell'), self._p('point_period'), self.settings())

    def _profile_spec(self, msg: JointTrajectory, source: str) -> StageJob:
        """
        Make a profile job from a trajectory, by joint_trajectory_controller's conventions.

        ``header.stamp`` 0 starts as soon as possible, a later stamp schedules time 0 of the
        profile at that ROS time, a profile wholly in the past is refused.
        """
        prof = profile_from_trajectory(msg, self.axes, self.limits(), self.travel())
        stamp = checked_seconds(msg.header.stamp, 'header.stamp', PlanningError)
        check_profile_start(stamp, prof.end_time, now_s(self), self._p('max_start_delay'))
        return self._profile_job(prof, source, stamp)

    def _on_goal(self, request, action: str) -> GoalResponse:
        """Accept a goal only if a job can be made of it; else reject with the reason."""
        try:
            if self._homer.running:
                raise PlanningError(HOMING_RUNS)
            job = (self._move_spec(request) if action == 'move_to'
                   else self._profile_spec(request.profile, 'follow_profile'))
            problem = self._stage_axes.problem()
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
        self.record.refused += 1
        self.record.last_refusal = f'{what}: {reason}'
        self._refusal_pub.publish(String(data=self.record.last_refusal))
        if hasattr(self, '_outputs'):   # /diagnostics shows it now, not at the next period
            self._outputs.publish_diagnostics()
        self.get_logger().warning(f'refused {what}: {reason}', throttle_duration_sec=1.0)

    def _on_profile_msg(self, data: bytes) -> None:
        def count():
            joints, points = trajectory_counts(data, max_joints=len(self.axes))
            if joints != len(self.axes):
                raise PlanningError(f'joint_names has {joints} names for the axes {self.axes}')
            check_point_count(points)

        def make():
            return self._profile_spec(read_joint_trajectory(data), 'profile topic')
        self._topic_job(count, make, '~/profile message')

    def _on_path_msg(self, data: bytes) -> None:
        def make():
            prof = profile_along_path(path_points(data), self.axes, self._p('path_speed'),
                                      self.limits(), self.travel(), self._p('point_period'))
            return self._profile_job(prof, 'path topic', 0.0)
        self._topic_job(lambda: check_pose_count(path_pose_count(data)), make, '~/path message')

    def _topic_job(self, count, make, what: str) -> None:
        """Check a topic message's size (``count``) now, plan it (``make``) on the worker."""
        # start_delay counts from here: the decoding, the planning and the hand-over do not
        # delay the motion (StageJob.created)
        received = now_s(self)
        try:
            count()
        except (PlanningError, ValueError) as exc:
            self._refuse(what, str(exc))
            return

        def plan():
            try:
                job = make()
                job.created = received
                self._planned.put((what, job))
            except Exception as exc:   # every reason reaches the refusal, never the log only
                self._planned.put((what, exc))
        try:
            self._planner.submit(plan)
        except RuntimeError:   # closed: the node is ending, the message goes with it
            return
        self._plans_pending += 1
        self._update_step_timer()

    def _take_planned(self) -> None:
        """Activate (or refuse) the topic jobs the worker has planned, in their order."""
        while True:
            try:
                what, job = self._planned.get_nowait()
            except queue.Empty:
                break
            self._plans_pending -= 1
            self._topic_planned(what, job)
        self._update_step_timer()

    def _topic_planned(self, what: str, job) -> None:
        try:
            if isinstance(job, Exception):
                raise PlanningError(str(job) if isinstance(job, PlanningError)
                                    else f'{type(job).__name__}: {job}')
            if self._homer.running:
                raise PlanningError(HOMING_RUNS)
            problem = self._stage_axes.problem()
            if problem:
                raise PlanningError(problem)
        except PlanningError as exc:
            self._refuse(what, str(exc))
            return
        self._activate(ActiveJob(job), f'preempted by a {job.source} message')

    def _on_stop(self, request, response):
        if self._active is not None:
            self._end_active('stopped by ~/stop')
        if self._homer.running:
            self._homer.end('stopped by ~/stop')
        self._stage_axes.stop(range(len(self.axes)))
        response.success = True
        response.message = 'stage stopped: the axes stop (controlled) and hold'
        return response

    # ------------------------------------------------------------------ stepping

    def _activate(self, active: ActiveJob, reason: str) -> None:
        """Make ``active`` the active job; the previous one ends with ``reason``."""
        if self._active is not None:
            self._end_active(reason)
        self._active = active
        self._update_step_timer()
        self._step()

    def _end_active(self, reason: str) -> None:
        """End the active job now (aborted with ``reason``), stopping the axes."""
        active = self._active
        active.job.preempt(reason)
        self._carry_out(active, active.job.step(now_s(self), self._stage_axes.views()))

    def _update_step_timer(self) -> None:
        """Run the step timer while a job is active or a topic's job is being planned."""
        needed = self._active is not None or self._plans_pending > 0
        if needed and self._step_timer is None:
            self._step_timer = self.create_timer(STEP_PERIOD, self._on_step_timer)
        elif not needed and self._step_timer is not None:
            self.destroy_timer(self._step_timer)
            self._step_timer = None

    def _on_step_timer(self) -> None:
        self._take_planned()
        if self._step_schedule.on_timer(now_s(self)):
            self._step()

    def _step(self) -> None:
        active = self._active
        if active is None:
            return
        now = now_s(self)
        self._step_schedule.stepped(now)
        views = self._stage_axes.views()
        self._stage_axes.count_used(now, views)
        self._carry_out(active, active.job.step(now, views))

    def _carry_out(self, active: ActiveJob, actions: list) -> None:
        job = active.job
        for action in actions:
            if isinstance(action, SendChunk):
                self._stage_axes.send_chunk(action)
            elif isinstance(action, StopAxes):
                self._stage_axes.stop(action.axes)
            elif isinstance(action, Feedback):
                self._feedback(active, action)
            elif isinstance(action, Finish):
                self._finished(active, action)
        self.record.worst_plan_deviation = max(self.record.worst_plan_deviation,
                                               job.worst_plan_deviation)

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
            self._update_step_timer()
        self.record.last_job = job
        self.record.jobs_done += 1
        self.record.late_chunks += job.late_chunks
        if fin.outcome != 'succeed':
            self.record.last_abort = f'{job.source}: {fin.message}'
        if active.goal_handle is not None:
            active.goal_handle.execute(lambda gh, fin=fin: self._complete(gh, fin))
        if fin.outcome == 'succeed':
            self.get_logger().info(f'{job.source}: {fin.message}')
        else:
            self.get_logger().warning(f'{job.source} {fin.outcome}: {fin.message}')

    def shutdown(self) -> None:
        """End the active job (its goal aborted) or the homing run and stop the axes."""
        if self._active is not None:
            self._end_active('stage node shutting down')
        if self._homer.running:
            self._homer.end('stage node shutting down')

    def close(self) -> None:
        """Publish no more ~/state nor /diagnostics, plan nothing more: the node ends."""
        self._planner.shutdown(wait=False, cancel_futures=True)
        self._outputs.close()

    def destroy_node(self) -> None:
        self._planner.shutdown(wait=False, cancel_futures=True)
        destroy_waitables(self)
        super().destroy_node()

    def _active_job(self) -> StageJob | None:
        return self._active.job if self._active is not None else None

    def _profile_running(self) -> bool:
        """Whether a profile job is active (its axes' samples are tracked)."""
        return self._active is not None and self._active.job.kind == PROFILE

    @property
    def busy(self) -> bool:
        """Whether a job or a homing run is active."""
        return self._active is not None or self._homer.running


def main(args=None) -> int:
    """Entry point of the ``stage_node`` console script (SIGINT / SIGTERM: clean exit 0)."""
    stop = []

    def on_signal(signum, frame):
        stop.append(signum)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        # rclpy's own signal handlers stay off: main() handles SIGINT and SIGTERM itself, so
        # that a signal ends the spin loop between callbacks
        with ros_context(args, signal_handler_options=SignalHandlerOptions.NO) as ros:
            try:
                node = ros.own(StageNode())
            except (InvalidParameterValueException, ParameterException, ParameterError) as exc:
                print(f'stage_node: bad parameter: {exc}', file=sys.stderr)
                return 2
            # the owner removes the node, destroys it, then the executor and the context
            executor = ros.executor(node)
            freeze_heap()
            try:
                while not stop and rclpy.ok():
                    executor.spin_once(timeout_sec=0.1)
            finally:
                node.shutdown()
                deadline = time.monotonic() + SHUTDOWN_FLUSH
                while time.monotonic() < deadline and rclpy.ok():
                    executor.spin_once(timeout_sec=0.02)   # the aborted goal's result
                node.close()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


if __name__ == '__main__':
    sys.exit(main())
