"""
Drive the stage from a Python script: a synchronous facade over the stage node.

    from piezoworm_ros.lab.client import StageClient
    with StageClient() as stage:
        stage.wait_ready(30.0)
        stage.move_to(1e-3, 0.5e-3)
        res = stage.follow((t, x, y))          # arrays, or a trajectory_msgs/JointTrajectory
        print(res.rms_error)

The client has its own rclpy context, node and executor thread (nothing for the caller to
spin; rclpy need not be initialised); ``close()`` (or the ``with`` block) takes them down, and
interpreter exit does it for a script that does not. Each blocking method returns a
:class:`Result` or raises :class:`StageClientError` (goal aborted, refused, canceled, no answer
in time); its ``*_async`` form returns a :class:`Job` handle at once (``done()``,
``wait_accepted()``, ``feedback()``, ``feedback_history()``, ``cancel()``, ``result(timeout)``).
A blocking call that times out
cancels its goal before raising, so the stage is never left running a job nobody waits for.
Actions go through the project's race-free :class:`piezoworm_ros.ros.action_client.ActionClient`.

Homing: ``home()`` sends a ``piezoworm_interfaces/action/Home`` goal to ``/stage/home`` (or, if
the stage offers a ``std_srvs/Trigger`` service of that name instead, calls it); without
either it raises :class:`StageClientError` saying the stage has no homing.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
import os
import threading
import time
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from piezoworm_interfaces.action import FollowProfile, Home, MoveStage
from piezoworm_interfaces.msg import AxisState, StageState
from piezoworm_ros.core.errors import PiezowormError
from piezoworm_ros.core.parameters import jerk_limit
from piezoworm_ros.core.planning.planner import MoveLimits, PlanningError, time_parameterise_path
from piezoworm_ros.core.threads import start_thread
from piezoworm_ros.ros.action_client import ActionClient
from piezoworm_ros.ros.context import RosOwner
from piezoworm_ros.ros.network import configure_dds
from piezoworm_ros.ros.stamps import seconds, to_duration
from rcl_interfaces.msg import ParameterType
from rcl_interfaces.srv import GetParameters
from rclpy.action import get_action_names_and_types
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

__all__ = ['Job', 'Result', 'StageClient', 'StageClientError', 'StageSnapshot',
           'trajectory_from_arrays']

DEFAULT_TIMEOUT = 60.0  # s: goal answers, results beyond a job's planned duration
DISCOVERY_TIMEOUT = 5.0  # s: how long a server that exists takes to be seen
REFUSAL_WAIT = 1.0  # s: how long a rejected goal waits for its reason on ~/refusals
POLL = 0.005  # s
FEEDBACK_KEPT = 10000  # feedback messages a Job keeps: over 16 min at the stage's 10 Hz


class StageClientError(PiezowormError, RuntimeError):
    """
    A stage request failed: aborted or refused goal, cancel, timeout, no server.

    ``result`` is the :class:`Result` of the failed job when there is one, else None.
    """

    def __init__(self, message: str, result: Result | None = None) -> None:
        super().__init__(message)
        self.result = result


@dataclass(frozen=True)
class Result:
    """
    The outcome of one request to the stage.

    Attributes
    ----------
    success : bool
        The job did what was asked.
    message : str
        The stage's own words (why it failed, or a summary).
    status : str
        ``succeeded``, ``aborted``, ``canceled``, ``rejected`` (actions: a rejected goal's
        reason comes from the stage's ``~/refusals``) or ``done`` (services).
    figures : mapping
        The numeric fields of the action result in SI units (``rms_error``, ``max_error``,
        ``duration``, ``samples`` of a profile; ``final_x``, ``final_y``, ``final_error``,
        ``elapsed`` of a move; ...), also readable as attributes (``result.rms_error``).

    """

    success: bool
    message: str
    status: str = 'done'
    figures: Mapping[str, float] = field(default_factory=dict)

    def __getattr__(self, name: str) -> float:
        figures = object.__getattribute__(self, 'figures')
        if name in figures:
            return figures[name]
        raise AttributeError(f'{type(self).__name__} has no figure {name!r} '
                             f'(figures: {", ".join(figures) or "none"})')


@dataclass(frozen=True)
class StageSnapshot:
    """The latest state messages: ``stage`` (StageState) and ``axes`` (name -> AxisState)."""

    stage: Any
    axes: Mapping[str, Any]

    @property
    def mode_name(self) -> str:
        """Stage mode as a word (``IDLE``, ``HOLDING``, ``MOVING``, ``PROFILE``, ...)."""
        return mode_name(type(self.stage), self.stage.mode)


def mode_name(msg_type: type, mode: int) -> str:
    """Return the ``MODE_*`` constant name of ``mode`` in ``msg_type`` without the prefix."""
    for name in dir(msg_type):
        if name.startswith('MODE_') and getattr(msg_type, name) == mode:
            return name[len('MODE_'):]
    return str(mode)


_STATUS_NAMES = {4: 'succeeded', 5: 'canceled', 6: 'aborted'}  # action_msgs/GoalStatus


def _result_from_action(status: int, msg: Any) -> Result:
    figures = {}
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            figures[name] = value
    return Result(success=bool(getattr(msg, 'success', status == 4)) and status == 4,
                  message=str(getattr(msg, 'message', '')),
                  status=_STATUS_NAMES.get(status, f'status {status}'), figures=figures)


def trajectory_from_arrays(t: Sequence[float], x: Sequence[float], y: Sequence[float],
                           joint_names: Sequence[str] = ('x', 'y')):
    """
    Build a ``trajectory_msgs/JointTrajectory`` of two joints from times (s) and positions (m).

    Raises
    ------
    StageClientError
        If the arrays are not one-dimensional of one length, or hold a non-finite value.

    """
    try:
        arrays = [np.asarray(a, dtype=float) for a in (t, x, y)]
    except (TypeError, ValueError):
        raise StageClientError('a profile needs numeric arrays t, x, y') from None
    if any(a.ndim != 1 for a in arrays) or len({a.size for a in arrays}) != 1:
        raise StageClientError('a profile needs one-dimensional t, x, y of one length, got '
                               f'shapes {[a.shape for a in arrays]}')
    for name, a in zip('txy', arrays):
        if not np.all(np.isfinite(a)):
            k = int(np.flatnonzero(~np.isfinite(a))[0])
            raise StageClientError(f'profile {name}[{k}] is not finite ({a[k]!r})')
    msg = JointTrajectory(joint_names=list(joint_names))
    msg.points = [JointTrajectoryPoint(positions=[float(a), float(b)],
                                       time_from_start=to_duration(float(ti)))
                  for ti, a, b in zip(*arrays)]
    return msg


def _trajectory_duration(msg) -> float:
    return seconds(msg.points[-1].time_from_start) if msg.points else 0.0


class Job:
    """
    A running request to the stage (a goal, or a service call).

    Made by the ``*_async`` methods of :class:`StageClient`; thread-safe.

    Parameters
    ----------
    what : str
        The request in words, for error messages (``move_to (0.001, 0)``, ...).
    default_timeout : float
        s, the bound :meth:`result` waits by default (a job's planned duration plus the
        client's timeout).
    answer_timeout : float
        s, the bound :meth:`wait_accepted` waits by default (the client's timeout).

    """

    def __init__(self, what: str, default_timeout: float,
                 answer_timeout: float = DEFAULT_TIMEOUT) -> None:
        self.what = what
        self.default_timeout = default_timeout
        self.answer_timeout = answer_timeout
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._answered = threading.Event()  # accepted, or ended without being accepted
        self._accepted = False
        self._result: Result | None = None
        self._error: StageClientError | None = None
        self._feedback = None
        self._feedback_history: deque[Any] = deque(maxlen=FEEDBACK_KEPT)
        self._goal_handle = None
        self._cancel_requested = False

    # -- called from the executor thread
    def _set_feedback(self, msg) -> None:
        with self._lock:
            self._feedback = msg.feedback
            self._feedback_history.append(msg.feedback)

    def _set_accepted(self, handle=None) -> None:
        """Mark the goal accepted (its ``handle``), or a service request sent (None)."""
        with self._lock:
            self._goal_handle = handle
            self._accepted = True
            cancel = self._cancel_requested
        self._answered.set()
        if cancel and handle is not None:
            handle.cancel_goal_async()

    def _finish(self, result: Result | None = None,
                error: StageClientError | None = None) -> None:
        with self._lock:
            if self._done.is_set():
                return
            self._result = result if result is not None else getattr(error, 'result', None)
            self._error = error
        self._done.set()
        self._answered.set()

    # -- the user's side
    def done(self) -> bool:
        """Tell whether the job has ended (succeeded, failed, canceled) or could not start."""
        return self._done.is_set()

    def wait_accepted(self, timeout: float | None = None) -> Job:
        """
        Wait until the stage has accepted the goal; return the job.

        It returns once the goal runs, or has already ended (:meth:`result` tells how). A
        service request (``stop``, a ``Trigger`` home) counts as accepted once sent. A
        timeout leaves the job as it is.

        Parameters
        ----------
        timeout : float, optional
            s to wait for the stage's answer (default: the client's timeout).

        Returns
        -------
        Job
            This job (``job = client.move_to_async(...).wait_accepted()``).

        Raises
        ------
        StageClientError
            If the stage rejected the goal (the message gives the stage's reason, the
            error's ``result.status`` is ``rejected``), it could not be sent (no server), or
            no answer came within ``timeout`` s (then the error's ``result`` is None).

        """
        timeout = self.answer_timeout if timeout is None else timeout
        if not self._answered.wait(timeout):
            raise StageClientError(f'{self.what}: no answer to the goal within {timeout:g} s')
        with self._lock:
            if self._accepted:
                return self
            raise self._error

    def feedback(self):
        """Return the latest action feedback message (None before the first or for a service)."""
        with self._lock:
            return self._feedback

    def feedback_history(self) -> list[Any]:
        """
        Return the action feedback messages received so far, oldest first.

        Returns
        -------
        list
            The feedback messages (``MoveStage.Feedback``, ``FollowProfile.Feedback``, ...)
            in the order received, at most the newest ``FEEDBACK_KEPT`` (10000); empty
            before the first and for a service.

        """
        with self._lock:
            return list(self._feedback_history)

    def cancel(self, timeout: float = DEFAULT_TIMEOUT) -> Result:
        """
        Ask the stage to cancel the goal, wait until it has ended and return its result.

        The stage stops both axes (controlled) and ends the goal canceled (``status``
        ``canceled``); a job that had already ended keeps its result. Raises
        :class:`StageClientError` if the job has no result (it never started) or has not
        ended within ``timeout`` s.
        """
        with self._lock:
            self._cancel_requested = True
            handle = self._goal_handle
        if handle is not None and not self.done():
            handle.cancel_goal_async()
        if not self._done.wait(timeout):
            raise StageClientError(f'{self.what}: not ended within {timeout:g} s of cancel')
        with self._lock:
            if self._result is not None:
                return self._result
            raise self._error

    def result(self, timeout: float | None = None) -> Result:
        """
        Wait for the end of the job; its :class:`Result` if it succeeded.

        Raises :class:`StageClientError` if it failed (its ``result`` attribute holds the
        stage's answer) or has not ended within ``timeout`` s (default: the job's own
        bound, its planned duration plus the client's timeout). A timeout leaves the job
        running; :meth:`cancel` stops it.
        """
        timeout = self.default_timeout if timeout is None else timeout
        if not self._done.wait(timeout):
            raise StageClientError(f'{self.what}: no result within {timeout:g} s')
        with self._lock:
            if self._error is not None:
                raise self._error
            return self._result


class StageClient:
    """
    A synchronous client of the stage node (and its axes), see the module docstring.

    Parameters
    ----------
    stage : str
        Name (namespace) of the stage node: its actions are ``/<stage>/move_to``,
        ``/<stage>/follow_profile``, ...
    axes : sequence of str
        The axis nodes, in the stage's order (the first is StageState.x).
    timeout : float
        s, default bound on waiting for a server, a goal's acceptance and (beyond a job's
        planned duration) its result.
    node_name : str
        Name of the client's own node (a unique suffix is added).
    axis_states : bool
        Subscribe to the axes' ``~/state`` (for :meth:`state`). A script that only sends
        jobs and reads the stage's state can do without: it then takes in none of the
        axes' 100 Hz states, and ``state().axes`` is empty.

    """

    def __init__(self, stage: str = 'stage', axes: Sequence[str] = ('x', 'y'),
                 timeout: float = DEFAULT_TIMEOUT, node_name: str = 'piezoworm_client',
                 axis_states: bool = True) -> None:
        configure_dds()   # DDS on loopback unless the user's profile says otherwise
        self.stage_name = stage.strip('/')
        self.axes = tuple(axes)
        self._watched_axes = self.axes if axis_states else ()
        self.timeout = float(timeout)
        self._lock = threading.Lock()
        self._stage_state = None
        self._axis_state: dict[str, Any] = {}
        self._state_listeners: list[Callable[[Any], None]] = []
        self._closed = False
        # no rclpy signal handlers: Ctrl-C stays the caller's KeyboardInterrupt and the
        # context stays up, so that the caller can still cancel its job. The owner takes
        # the node down in order, at interpreter exit too if close() is never called.
        self._ros = RosOwner(signal_handler_options=SignalHandlerOptions.NO)
        try:
            self.node = self._ros.create_node(f'{node_name}_{os.getpid()}_{id(self) % 100000}',
                                              start_parameter_services=False)
            qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
            self.node.create_subscription(StageState, self._name('state'), self._on_stage,
                                          qos)
            # taken raw and kept as bytes: hundreds a second, of which a script reads a few
            for a in self._watched_axes:
                self.node.create_subscription(AxisState, f'/{a}/state',
                                              lambda m, a=a: self._on_axis(a, m), qos,
                                              raw=True)
            self._refusals: list[tuple[float, str]] = []   # (monotonic receipt, text)
            self._refusal_arrived = threading.Condition(self._lock)
            self.node.create_subscription(
                String, self._name('refusals'), self._on_refusal,
                QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE))
            self._move = ActionClient(self.node, MoveStage, self._name('move_to'))
            self._follow = ActionClient(self.node, FollowProfile, self._name('follow_profile'))
            self._home_action = None
            # service clients kept for the client's life: a fresh one would have to be
            # discovered again on every call, and stop() should not wait for that
            self._services: dict[str, Any] = {}
            self._services_lock = threading.Lock()
            self._ros.spin(self.node, name='piezoworm_client')
        except Exception:
            self._ros.close()
            raise

    def _name(self, leaf: str) -> str:
        return f'/{self.stage_name}/{leaf}'

    def _on_refusal(self, msg) -> None:
        with self._lock:
            self._refusals = self._refusals[-19:] + [(time.monotonic(), msg.data)]
            self._refusal_arrived.notify_all()

    def _refusal_reason(self, action: str, since: float, wait: float) -> str:
        """
        Return the stage's reason for rejecting an ``action`` goal sent at ``since``.

        The reason travels on ``~/refusals``, beside the goal response: wait up to ``wait``
        s for it; '' if none came.
        """
        prefix = f'{action} goal: '
        deadline = time.monotonic() + wait
        with self._lock:
            while True:
                for stamp, text in reversed(self._refusals):
                    if stamp >= since and text.startswith(prefix):
                        return text[len(prefix):]
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return ''
                self._refusal_arrived.wait(left)

    # ------------------------------------------------------------------ life cycle

    def close(self) -> None:
        """
        Destroy the node and its context (idempotent); pending jobs are left to the stage.

        Interpreter exit calls it if the script did not.
        """
        if self._closed:
            return
        self._closed = True
        self._ros.close()

    def __enter__(self) -> StageClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ state

    def _on_stage(self, msg) -> None:
        with self._lock:
            self._stage_state = msg

    def _on_axis(self, axis: str, msg) -> None:
        with self._lock:
            self._axis_state[axis] = msg

    def _until(self, predicate: Callable[[], Any], timeout: float) -> Any:
        deadline = time.monotonic() + timeout
        while True:
            value = predicate()
            if value or time.monotonic() >= deadline:
                return value
            time.sleep(POLL)

    def state(self, timeout: float = DISCOVERY_TIMEOUT) -> StageSnapshot:
        """
        Return the latest stage and axis states (waiting up to ``timeout`` s for the first).

        The axis states only if the client was made with ``axis_states`` (else none).
        """
        axes = self._watched_axes

        def latest():
            with self._lock:
                if self._stage_state is None or len(self._axis_state) < len(axes):
                    return None
                return StageSnapshot(self._stage_state, {
                    a: deserialize_message(self._axis_state[a], AxisState) for a in axes})
        snapshot = self._until(latest, timeout)
        if snapshot is None:
            with self._lock:
                missing = ([self._name('state')] if self._stage_state is None else []) + [
                    f'/{a}/state' for a in axes if a not in self._axis_state]
            raise StageClientError(f'no state from {", ".join(missing)} within {timeout:g} s '
                                   '(are the nodes running, on this ROS_DOMAIN_ID?)')
        return snapshot

    def wait_ready(self, timeout: float | None = None) -> StageSnapshot:
        """
        Wait until the stage's actions and ``~/stop`` are up and it holds its axes.

        Returns the state. Raises :class:`StageClientError` after ``timeout`` s (default:
        the client's), naming what is missing, or the stage's fault.
        """
        timeout = self.timeout if timeout is None else float(timeout)
        deadline = time.monotonic() + timeout
        for client in (self._move, self._follow):
            if not client.wait_for_server(timeout_sec=max(0.0, deadline - time.monotonic())):
                raise StageClientError(f'{client._action_name}: no action server within '
                                       f'{timeout:g} s (is the stage node running?)')
        stop = self._service(Trigger, self._name('stop'))
        if not stop.wait_for_service(timeout_sec=max(0.0, deadline - time.monotonic())):
            raise StageClientError(f'{self._name("stop")}: no service within {timeout:g} s '
                                   '(is the stage node running?)')
        snapshot = self.state(max(0.0, deadline - time.monotonic()))

        def ready():
            snap = self.state(0.0)
            return snap if snap.stage.mode not in (StageState.MODE_IDLE,
                                                   StageState.MODE_FAULT) else None
        snap = self._until(ready, max(0.0, deadline - time.monotonic()))
        if snap is None:
            snapshot = self.state(0.0)
            why = (f'fault: {snapshot.stage.fault}' if snapshot.stage.mode ==
                   StageState.MODE_FAULT else f'mode {snapshot.mode_name}')
            raise StageClientError(f'stage not ready within {timeout:g} s ({why})')
        return snap

    # ------------------------------------------------------------------ actions

    def _send(self, client, goal, what: str, planned: float = 0.0) -> Job:
        """Send ``goal`` through ``client``; the job ends when its result arrives."""
        job = Job(what, planned + self.timeout, self.timeout)
        if not client.wait_for_server(timeout_sec=min(self.timeout, DISCOVERY_TIMEOUT)):
            job._finish(error=StageClientError(
                f'{what}: no action server {client._action_name} (is the stage node running?)'))
            return job
        sent = time.monotonic()
        future = client.send_goal_async(goal, feedback_callback=job._set_feedback)

        def on_result(fut) -> None:
            try:
                response = fut.result()
                result = _result_from_action(response.status, response.result)
            except Exception as exc:  # the context went away
                job._finish(error=StageClientError(f'{what}: {exc}'))
                return
            if result.success:
                job._finish(result)
            else:
                job._finish(error=StageClientError(
                    f'{what} {result.status}: {result.message or "no reason given"}', result))

        def rejected() -> None:
            action = client._action_name.rsplit('/', 1)[-1]
            reason = self._refusal_reason(action, sent, REFUSAL_WAIT)
            job._finish(error=StageClientError(
                f'{what} refused by {client._action_name}'
                + (f': {reason}' if reason else ' (no reason received)'),
                Result(False, reason or 'goal rejected', 'rejected')))

        def on_goal(fut) -> None:
            try:
                handle = fut.result()
            except Exception as exc:
                job._finish(error=StageClientError(f'{what}: {exc}'))
                return
            if not handle.accepted:
                # not in this (the spin) thread: the reason arrives on another topic
                start_thread(rejected)
                return
            job._set_accepted(handle)
            handle.get_result_async().add_done_callback(on_result)

        future.add_done_callback(on_goal)
        return job

    def _wait(self, job: Job, timeout: float | None) -> Result:
        """Wait for the job's result (the blocking form); on timeout cancel it, then raise."""
        try:
            return job.result(timeout)
        except StageClientError:
            if not job.done():
                try:
                    job.cancel(min(self.timeout, 10.0))
                except StageClientError:
                    pass
                raise StageClientError(f'{job.what}: no result within '
                                       f'{job.default_timeout if timeout is None else timeout:g}'
                                       ' s (goal canceled)') from None
            raise

    def move_to_async(self, x: float, y: float, max_velocity: float = 0.0,
                      tolerance: float = 0.0) -> Job:
        """Start a coordinated XY move to (x, y) m; see :meth:`move_to`."""
        try:
            goal = MoveStage.Goal(x=float(x), y=float(y), max_velocity=float(max_velocity),
                                  tolerance=float(tolerance))
        except (TypeError, ValueError, AssertionError) as exc:
            raise StageClientError(f'move_to: bad argument: {exc}') from None
        return self._send(self._move, goal, f'move_to ({x:g}, {y:g})')

    def move_to(self, x: float, y: float, max_velocity: float = 0.0, tolerance: float = 0.0,
                timeout: float | None = None) -> Result:
        """
        Move to (x, y) m, both axes starting and arriving together.

        ``max_velocity`` m/s (0: the stage's axis limits), ``tolerance`` m (0: the stage's
        default). Returns the result (``final_x``, ``final_y``, ``final_error``,
        ``elapsed``); raises :class:`StageClientError` if the move failed or did not end
        within ``timeout`` s (default: the client's; then the goal is canceled).
        """
        return self._wait(self.move_to_async(x, y, max_velocity, tolerance), timeout)

    def _profile_goal(self, profile):
        if isinstance(profile, JointTrajectory):
            msg = profile
        elif isinstance(profile, np.ndarray) and profile.ndim == 2 and profile.shape[1] == 3:
            msg = trajectory_from_arrays(profile[:, 0], profile[:, 1], profile[:, 2],
                                         self.axes)
        else:
            try:
                t, x, y = profile
            except (TypeError, ValueError):
                raise StageClientError('follow: a profile is a JointTrajectory, a tuple of '
                                       'arrays (t, x, y) or an (N, 3) array') from None
            msg = trajectory_from_arrays(t, x, y, self.axes)
        return FollowProfile.Goal(profile=msg)

    def follow_async(self, profile) -> Job:
        """Start following a timed XY profile; see :meth:`follow`."""
        goal = self._profile_goal(profile)
        duration = _trajectory_duration(goal.profile)
        return self._send(self._follow, goal, f'follow ({len(goal.profile.points)} points, '
                          f'{duration:g} s)', planned=duration)

    def follow(self, profile, timeout: float | None = None) -> Result:
        """
        Follow a timed XY profile.

        ``profile`` is a ``JointTrajectory`` (joints = the axes), a tuple of arrays
        ``(t, x, y)`` (s from the start, m absolute) or an (N, 3) array of rows t, x, y.
        The stage approaches the first point first if it is not there. Returns the result
        (``rms_error``, ``max_error`` of eq. 11, ``duration``, ``samples``); raises
        :class:`StageClientError` if the stage refused or aborted it or it did not end
        within ``timeout`` s (default: its duration plus the client's timeout).
        """
        return self._wait(self.follow_async(profile), timeout)

    def path_profile(self, points, speed: float):
        """
        Time a polyline as the stage times its ``~/path``; a JointTrajectory.

        ``points`` is an (N, 2) array (m), ``speed`` m/s: stop-at-corner timing within the
        stage's axis limits (read from the stage's parameters).
        """
        params = self._stage_parameters(
            [f'{a}.{p}' for a in self.axes for p in ('max_velocity', 'max_acceleration',
                                                     'max_jerk')] + ['point_period'])
        limits = []
        for a in self.axes:
            limits.append(MoveLimits(params[f'{a}.max_velocity'],
                                     params[f'{a}.max_acceleration'],
                                     jerk_limit(params[f'{a}.max_jerk'])))
        try:
            prof = time_parameterise_path(points, speed, limits,
                                          sample_period=params['point_period'])
        except PlanningError as exc:
            raise StageClientError(f'follow_path: {exc}') from None
        if prof.times.size < 2:
            raise StageClientError('follow_path: a path needs at least 2 distinct points')
        return trajectory_from_arrays(prof.times, prof.positions[:, 0], prof.positions[:, 1],
                                      self.axes)

    def follow_path_async(self, points, speed: float) -> Job:
        """Start travelling a polyline; see :meth:`follow_path`."""
        return self.follow_async(self.path_profile(points, speed))

    def follow_path(self, points, speed: float, timeout: float | None = None) -> Result:
        """
        Travel the polyline ``points`` ((N, 2) array of x, y in m) at ``speed`` m/s.

        It stops at each corner and is sent as a profile, so the result has its RMS error.
        """
        return self._wait(self.follow_path_async(points, speed), timeout)

    def home_async(self, direction: int = 0, max_velocity: float = 0.0) -> Job:
        """Start homing; see :meth:`home`."""
        name = self._name('home')

        def offered():
            actions = dict(get_action_names_and_types(self.node))
            services = dict(self.node.get_service_names_and_types())
            if 'piezoworm_interfaces/action/Home' in actions.get(name, []):
                return 'action'
            if 'std_srvs/srv/Trigger' in services.get(name, []):
                return 'service'
            return None
        kind = self._until(offered, min(self.timeout, DISCOVERY_TIMEOUT))
        if kind is None:
            raise StageClientError(f'home: the stage offers no {name} (Home action or Trigger '
                                   'service): this stage has no homing')
        if kind == 'service':
            return self._call_trigger(Trigger, name, 'home')
        if self._home_action is None:
            self._home_action = ActionClient(self.node, Home, name)
        return self._send(self._home_action, Home.Goal(direction=int(direction),
                                                       max_velocity=float(max_velocity)),
                          'home')

    def home(self, direction: int = 0, max_velocity: float = 0.0,
             timeout: float | None = None) -> Result:
        """
        Home the stage's axes through ``/<stage>/home`` (see the module docstring).

        Raises :class:`StageClientError` if the stage has no homing or homing failed.
        """
        return self._wait(self.home_async(direction, max_velocity), timeout)

    # ------------------------------------------------------------------ services

    def _service(self, srv_type, name: str):
        """Return the client's service client of ``name`` (made at the first use)."""
        with self._services_lock:
            cli = self._services.get(name)
            if cli is None:
                cli = self._services[name] = self.node.create_client(srv_type, name)
            return cli

    def _call_trigger(self, srv_type, name: str, what: str) -> Job:
        job = Job(what, self.timeout, self.timeout)
        cli = self._service(srv_type, name)
        if not cli.wait_for_service(timeout_sec=min(self.timeout, DISCOVERY_TIMEOUT)):
            job._finish(error=StageClientError(f'{what}: no service {name} '
                                               '(is the stage node running?)'))
            return job

        def done(fut) -> None:
            try:
                response = fut.result()
            except Exception as exc:
                job._finish(error=StageClientError(f'{what}: {exc}'))
                return
            result = Result(bool(response.success), str(response.message))
            if result.success:
                job._finish(result)
            else:
                job._finish(error=StageClientError(f'{what} failed: {result.message}', result))
        # accepted before the call: its answer may come (in the spin thread) at once
        job._set_accepted()
        cli.call_async(srv_type.Request()).add_done_callback(done)
        return job

    def stop(self, timeout: float | None = None) -> Result:
        """Abort the stage's job and hold (``/<stage>/stop``); the service's answer."""
        return self._call_trigger(Trigger, self._name('stop'), 'stop').result(timeout)

    def _stage_parameters(self, names: Sequence[str]) -> dict[str, Any]:
        cli = self.node.create_client(GetParameters, self._name('get_parameters'))
        try:
            if not cli.wait_for_service(timeout_sec=min(self.timeout, DISCOVERY_TIMEOUT)):
                raise StageClientError(f'no service {self._name("get_parameters")}')
            future = cli.call_async(GetParameters.Request(names=list(names)))
            if not self._until(future.done, self.timeout):
                raise StageClientError('the stage did not answer get_parameters')
            out = {}
            for name, value in zip(names, future.result().values):
                if value.type == ParameterType.PARAMETER_DOUBLE:
                    out[name] = value.double_value
                elif value.type == ParameterType.PARAMETER_INTEGER:
                    out[name] = float(value.integer_value)
                else:
                    raise StageClientError(f'the stage has no numeric parameter {name!r}')
            return out
        finally:
            self.node.destroy_client(cli)
