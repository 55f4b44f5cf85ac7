"""
The action servers of an axis node: ``~/move_to`` (MoveAxis) and ``~/home`` (Home).

:class:`AxisActions` belongs to an :class:`~piezoworm_ros.nodes.axis_node.AxisNode`. As in
ros2/examples' ``server_single_goal.py``, one goal is active at a time, under a lock: a newer
valid goal of either action aborts the older one ('preempted by a newer goal'), and every
goal gets exactly one terminal call (succeed, abort or canceled). A goal is read and checked
once, at acceptance (:class:`GoalSpec`, :class:`HomeSpec`); a bad one is accepted and aborted
at once with ``refused: <reason>`` in its result, so that the client reads why.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
import threading
import time
from typing import TYPE_CHECKING

from piezoworm_interfaces.action import Home, MoveAxis
from piezoworm_ros.core.axis.homing import HOMING_WHILE_MOVING, HomingSettings, not_homed_reason
from piezoworm_ros.core.axis.interface import MODE_MOVING, MODE_TRACKING
from piezoworm_ros.core.errors import ParameterError, PiezowormError
from piezoworm_ros.core.planning.planner import check_rate
from piezoworm_ros.core.threads import start_thread
from piezoworm_ros.ros.context import ACTION_RESULT_TIMEOUT
import rclpy
from rclpy.action import ActionServer, CancelResponse, GoalResponse

if TYPE_CHECKING:   # the node owns its actions: imported for the annotations only
    from piezoworm_ros.nodes.axis_node import AxisNode

#: how long :meth:`AxisActions.close` waits for the goals' watchers to end, s
CLOSE_WAIT = 0.5
#: how long a canceled move_to waits for the controlled stop before it reports, s
CANCEL_STOP_WAIT = 3.0
#: poll period while a goal waits for a snapshot newer than its command, s
SNAPSHOT_POLL = 0.002


def error_reason(exc: BaseException) -> str:
    """Return the text of an error for a goal's message, never empty."""
    text = str(exc)
    if isinstance(exc, PiezowormError) and text:
        return text
    return f'{type(exc).__name__}: {text}' if text else type(exc).__name__


def _result_of(goal_handle):
    """Return an empty result (not a success) of the goal's action."""
    if isinstance(goal_handle.request, MoveAxis.Goal):
        return MoveAxis.Result(success=False)
    return Home.Result(success=False, index_position=math.nan)


@dataclass
class GoalSpec:
    """A move_to goal as read at acceptance (parameters read once)."""

    target: float = 0.0
    max_velocity: float | None = None
    tolerance: float = 0.0
    settle_time: float = 0.0
    settle_timeout: float = 0.0
    error: str = ''


@dataclass
class HomeSpec:
    """A ~/home goal as read at acceptance (parameters read once)."""

    direction: int = 1
    settings: HomingSettings | None = None
    error: str = ''


class AxisActions:
    """
    ``~/move_to`` and ``~/home`` of an axis node (see the module docstring).

    The servers exist from construction; :meth:`supersede` ends the active goal (a command
    that takes over the axis), :meth:`close` ends it for the node's shutdown.

    A goal is watched in a thread of its own and executed when it has ended, with its one
    terminal call: the node's executor (rclpy's events executor, single-threaded) never
    blocks on a goal, and an execute callback that awaited one would be polled by it at
    every turn. Until then the goal is accepted (and canceling once a cancel is asked).
    """

    def __init__(self, node: AxisNode, callback_group) -> None:
        self._node = node
        self._goal_lock = threading.Lock()
        self._active_goal = None
        self._goal_specs: dict[bytes, GoalSpec | HomeSpec] = {}
        self._abort_reason: dict[bytes, str] = {}               # told to end: preempted, ...
        self._wakes: dict[bytes, threading.Event] = {}          # set: look at the goal now
        self._watchers: list[threading.Thread] = []
        self._closing = False
        self._move_server = ActionServer(
            node, MoveAxis, '~/move_to', execute_callback=self._not_watched,
            goal_callback=lambda goal: GoalResponse.ACCEPT,
            handle_accepted_callback=self._on_move_accepted,
            cancel_callback=lambda handle: CancelResponse.ACCEPT, callback_group=callback_group,
            result_timeout=ACTION_RESULT_TIMEOUT)
        self._home_server = ActionServer(
            node, Home, '~/home', execute_callback=self._not_watched,
            goal_callback=lambda goal: GoalResponse.ACCEPT,
            handle_accepted_callback=self._on_home_accepted,
            cancel_callback=lambda handle: CancelResponse.ACCEPT, callback_group=callback_group,
            result_timeout=ACTION_RESULT_TIMEOUT)

    # ------------------------------------------------------------------ the active goal
    def supersede(self, reason: str) -> None:
        """End the active goal (aborted with ``reason``): another command takes the axis."""
        with self._goal_lock:
            if self._active_goal is not None:
                self._tell_to_end(self._active_goal, reason)
            self._active_goal = None

    def close(self) -> None:
        """End the active goal ('node shutting down'); wait up to CLOSE_WAIT for its watcher."""
        self._closing = True
        self.supersede('node shutting down')
        end = time.monotonic() + CLOSE_WAIT
        for watcher in list(self._watchers):
            watcher.join(max(0.0, end - time.monotonic()))

    def _tell_to_end(self, goal_handle, reason: str) -> None:
        """Have the goal's watcher abort it with ``reason`` (under the goal lock)."""
        key = bytes(goal_handle.goal_id.uuid)
        if key in self._abort_reason or key not in self._wakes:
            return                      # told already, or ended
        self._abort_reason[key] = reason
        self._wakes[key].set()

    def _ended(self, key: bytes, goal_handle) -> bool:
        """Whether the goal was told to end (preempted, superseded) or is over."""
        return key in self._abort_reason or not goal_handle.is_active

    def _pause(self, key: bytes, seconds: float) -> None:
        """Wait ``seconds``, less if the goal is told to end meanwhile."""
        wake = self._wakes.get(key)
        if wake is None:
            time.sleep(seconds)
        else:
            wake.wait(seconds)

    def _accept(self, goal_handle, spec: GoalSpec | HomeSpec, watch) -> None:
        """
        Keep the goal's spec; a valid goal becomes the active one; start its watcher.

        ~/move_to and ~/home share it: a newer goal of either preempts the older one.
        ``watch(goal_handle)`` follows the goal until it ends and returns (how, result).
        """
        key = bytes(goal_handle.goal_id.uuid)
        self._goal_specs[key] = spec
        with self._goal_lock:
            self._wakes[key] = threading.Event()
            if not spec.error:
                if self._active_goal is not None:
                    self._tell_to_end(self._active_goal, 'preempted by a newer goal')
                self._active_goal = goal_handle
            self._watchers = [w for w in self._watchers if w.is_alive()]
            self._watchers.append(start_thread(self._watch, f'goal_{self._node.axis}',
                                               (goal_handle, watch)))

    def _watch(self, goal_handle, watch) -> None:
        """Follow the goal to its end, then have the executor execute it (its terminal call)."""
        try:
            how, result = watch(goal_handle)
        except Exception as exc:   # a bug of ours: the goal still gets its one answer
            how, result = 'abort', _result_of(goal_handle)
            result.message = f'failed: {error_reason(exc)}'
        try:
            goal_handle.execute(lambda gh: self._end_goal(gh, how, result))
        except Exception:   # context shut down underneath: nobody to answer
            self._forget(goal_handle)

    def _not_watched(self, goal_handle):
        """Serve as the servers' default execute callback, which the node never triggers."""
        goal_handle.abort()
        result = _result_of(goal_handle)
        result.message = 'not run by a watcher'
        return result

    def _end_goal(self, goal_handle, how: str, result):
        """Make the goal's single terminal call (``succeed``, ``abort`` or ``canceled``)."""
        with self._goal_lock:
            if goal_handle.is_active:
                try:
                    getattr(goal_handle, how)()
                except Exception:   # context shut down underneath
                    pass
        self._forget(goal_handle)
        return result

    def _forget(self, goal_handle) -> None:
        """Drop what was kept of an ended goal."""
        key = bytes(goal_handle.goal_id.uuid)
        with self._goal_lock:
            if self._active_goal is goal_handle:
                self._active_goal = None
            self._wakes.pop(key, None)
            self._abort_reason.pop(key, None)
        self._goal_specs.pop(key, None)

    def _param(self, name: str):
        return self._node.get_parameter(name).value

    def _shutting_down(self) -> bool:
        return self._closing or not rclpy.ok(context=self._node.context)

    @staticmethod
    def _check_axis(snap) -> None:
        """Refuse a goal of an axis in fault or disabled (ParameterError with why)."""
        if snap.fault:
            raise ParameterError(f'axis is in fault ({snap.fault}); call ~/reset_fault')
        if not snap.enabled:
            raise ParameterError('axis is disabled; call ~/enable first')

    # ------------------------------------------------------------------ ~/move_to
    def _move_spec(self, goal) -> GoalSpec:
        """Read the goal and the goal parameters once, at acceptance."""
        node = self._node
        spec = GoalSpec(settle_timeout=float(self._param('settle_timeout')))
        try:
            spec.target = node.limits.check_position('target', goal.target)
            velocity = check_rate('max_velocity', goal.max_velocity,
                                  maximum=node.limits.max_velocity, default='the axis limit')
            for name in ('tolerance', 'settle_time'):
                v = float(getattr(goal, name))
                if not math.isfinite(v):
                    raise ParameterError(f'{name}: must be finite, got {v!r}')
                if v < 0.0:
                    raise ParameterError(f'{name}: must be >= 0 (0 = node default), got {v!r}')
            spec.max_velocity = velocity or None
            spec.tolerance = goal.tolerance or float(self._param('tolerance'))
            spec.settle_time = goal.settle_time or float(self._param('settle_time'))
            snap = node.loop.snapshot()
            self._check_axis(snap)
            if self._param('require_homing') and not snap.homed:
                raise ParameterError(not_homed_reason(node.axis))
        except (PiezowormError, ValueError) as exc:
            spec.error = str(exc)
        return spec

    def _on_move_accepted(self, goal_handle) -> None:
        self._node.wake()
        self._accept(goal_handle, self._move_spec(goal_handle.request), self._execute_move)

    def _finish_move(self, goal_handle, how: str, result, message: str, t0: float):
        """Fill the result in; return (how, result) for the goal's terminal call."""
        snap = self._node.loop.snapshot()
        spec = self._goal_specs.get(bytes(goal_handle.goal_id.uuid))
        target = spec.target if spec else 0.0
        result.final_position = snap.position
        result.final_error = target - snap.position
        result.elapsed = time.monotonic() - t0
        result.message = message
        if how != 'succeed':
            self._node.get_logger().info(f'move_to {target:.9g} m: {message}')
        return how, result

    def _execute_move(self, goal_handle):
        """Follow a move_to goal until it ends; return (how, result)."""
        t0 = time.monotonic()
        node = self._node
        key = bytes(goal_handle.goal_id.uuid)
        spec = self._goal_specs.get(key) or GoalSpec(error='goal was not accepted properly')
        result = MoveAxis.Result(success=False)

        def finish(how, message):
            return self._finish_move(goal_handle, how, result, message, t0)
        if spec.error:
            return finish('abort', f'refused: {spec.error}')
        node.end_stream()
        try:
            ticket = node.loop.move_to(spec.target, spec.max_velocity, spec.tolerance,
                                       spec.settle_time)
        except Exception as exc:   # whatever the loop raised is the goal's reason
            return finish('abort', f'refused: {error_reason(exc)}')
        deadline_loop = ticket.end_time + spec.settle_time + spec.settle_timeout
        period = 1.0 / float(self._param('feedback_rate_hz'))
        while True:
            snap = node.loop.snapshot()
            if self._ended(key, goal_handle):   # preempted, stopped, setpoint, ...
                return finish('abort', self._abort_reason.get(key, 'aborted'))
            if self._shutting_down():
                return finish('abort', 'node shutting down')
            if goal_handle.is_cancel_requested:
                node.loop.stop_motion()
                end = time.monotonic() + CANCEL_STOP_WAIT
                while node.loop.snapshot().mode == MODE_MOVING and time.monotonic() < end:
                    time.sleep(0.005)
                return finish('canceled', f'canceled: controlled stop, holding at '
                              f'{node.loop.snapshot().setpoint:.9g} m')
            if snap.fault:
                return finish('abort', f'fault: {snap.fault}')
            if snap.time < ticket.start_time:   # snapshot older than the move's start
                self._pause(key, SNAPSHOT_POLL)
                continue
            if snap.move_id != ticket.move_id:
                return finish('abort', self._abort_reason.get(key,
                                                              'superseded by another command'))
            if snap.move_settled:
                result.success = True
                return finish('succeed', f'reached {spec.target:.9g} m within '
                              f'{spec.tolerance:.3g} m')
            if snap.time > deadline_loop:
                return finish('abort', f'not settled within {spec.tolerance:.3g} m by '
                              f'{spec.settle_timeout:g} s after arrival '
                              f'(error {spec.target - snap.position:.3g} m)')
            goal_handle.publish_feedback(MoveAxis.Feedback(
                position=snap.position, error=spec.target - snap.position,
                remaining=abs(spec.target - snap.position)))
            self._pause(key, period)

    # ------------------------------------------------------------------ ~/home
    def _home_spec(self, goal) -> HomeSpec:
        """Read the ~/home goal and the homing parameters once, at acceptance."""
        node = self._node
        spec = HomeSpec()
        try:
            if goal.direction not in (-1, 0, 1):
                raise ParameterError(f'direction: must be +1, -1 or 0 (default +1), got '
                                     f'{goal.direction}')
            spec.direction = goal.direction or 1
            velocity = check_rate('max_velocity', goal.max_velocity,
                                  maximum=node.limits.max_velocity, default='homing_velocity')
            velocity = check_rate('max_velocity', velocity or self._param('homing_velocity'),
                                  maximum=node.limits.max_velocity)
            spec.settings = HomingSettings(
                velocity=velocity, acceleration=node.limits.max_acceleration,
                max_travel=float(self._param('homing_range')),
                home_offset=float(self._param('home_offset')))
            snap = node.loop.snapshot()
            self._check_axis(snap)
            if snap.mode in (MODE_MOVING, MODE_TRACKING):
                raise ParameterError(HOMING_WHILE_MOVING)
        except (PiezowormError, ValueError) as exc:
            spec.error = str(exc)
        return spec

    def _on_home_accepted(self, goal_handle) -> None:
        self._node.wake()
        self._accept(goal_handle, self._home_spec(goal_handle.request), self._execute_home)

    def _finish_home(self, goal_handle, how: str, result, message: str):
        result.message = message
        self._node.get_logger().info(f'home: {message}')
        return how, result

    def _execute_home(self, goal_handle):
        """Follow a ~/home goal until it ends; return (how, result)."""
        node = self._node
        key = bytes(goal_handle.goal_id.uuid)
        spec = self._goal_specs.get(key) or HomeSpec(error='goal was not accepted properly')
        result = Home.Result(success=False, index_position=math.nan)

        def finish(how, message):
            return self._finish_home(goal_handle, how, result, message)
        if spec.error:
            return finish('abort', f'refused: {spec.error}')
        try:
            ticket = node.loop.home(spec.direction, spec.settings)
        except Exception as exc:   # whatever the loop raised is the goal's reason
            return finish('abort', f'refused: {error_reason(exc)}')
        period = 1.0 / float(self._param('feedback_rate_hz'))
        while True:
            snap = node.loop.snapshot()
            if self._ended(key, goal_handle):   # preempted, stopped, superseded, deactivated
                return finish('abort', self._abort_reason.get(key, 'aborted'))
            if self._shutting_down():
                return finish('abort', 'node shutting down')
            if goal_handle.is_cancel_requested:
                node.loop.stop_motion()
                return finish('canceled', 'canceled: controlled stop, not homed')
            status = snap.homing
            if status is None or status.homing_id < ticket.homing_id:
                self._pause(key, SNAPSHOT_POLL)   # the snapshot is older than the command
                continue
            if status.homing_id != ticket.homing_id:
                return finish('abort', 'superseded by another homing run')
            if status.done:
                result.index_position = status.index_position
                if status.success:
                    result.success = True
                    return finish('succeed', status.message)
                reason = status.message or 'homing failed (no reason given)'
                return finish('abort', self._abort_reason.get(key, reason))
            goal_handle.publish_feedback(Home.Feedback(position=snap.position))
            self._pause(key, period)
