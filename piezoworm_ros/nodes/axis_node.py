"""
axis_node: one piezoworm actuator under the composite controller, live.

    ros2 run piezoworm_ros axis_node --ros-args -r __node:=x [--params-file config/stage.yaml]

The node name is the axis name (joint name in ``/joint_states``, ``AxisState.axis``). The
10 kHz loop (:class:`~piezoworm_ros.core.axis.loop.AxisLoop`) runs in its own thread; the
ROS side only exchanges commands and snapshots with it. With the simulated backend
(``backend: sim``) the node starts enabled and holding the slide where it is (0 m).

Interface (relative to the node): ``~/state`` (AxisState, ``state_rate_hz``),
``~/samples`` (AxisSamples: every control sample, ``samples_rate_hz``), ``/joint_states``,
``/diagnostics`` (1 Hz), ``~/setpoint`` (Float64), ``~/trajectory`` (JointTrajectory),
``~/move_to`` (MoveAxis action), ``~/home`` (Home action), ``~/enable`` (SetBool), ``~/stop``
and ``~/reset_fault`` (Trigger). See the README for the rules.
"""

from __future__ import annotations

import array
from dataclasses import dataclass, replace
import faulthandler
import math
import os
import signal
import sys
import threading
import time

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from piezoworm_interfaces.action import Home, MoveAxis
from piezoworm_interfaces.msg import AxisSamples, AxisState
from piezoworm_ros.core.axis.homing import HomingSettings
from piezoworm_ros.core.axis.loop import (check_not_ended, HOMING_WHILE_MOVING, LoopLimits,
                                          LoopStats, MODE_DISABLED, MODE_FAULT, MODE_HOLDING,
                                          MODE_MOVING, MODE_NAMES, MODE_TRACKING, MotionRefused,
                                          not_homed_reason, Snapshot)
from piezoworm_ros.core.axis.loop_process import LoopConfig, LoopProcess, RemoteBackend, RemoteLoop
from piezoworm_ros.core.backends.base import AxisBackend, load_backend
from piezoworm_ros.core.errors import ParameterError, PiezowormError
from piezoworm_ros.core.model.params import AxisParameters
from piezoworm_ros.core.stage.job import CHUNK_QUEUE_DEPTH, IDLE_AFTER
from piezoworm_ros.nodes.parameters import axis_config, axis_schema, BACKEND_SPEC, LIVE_GROUPS
from piezoworm_ros.ros.context import (ACTION_RESULT_TIMEOUT, destroy_waitables, freeze_heap,
                                       ros_context)
from piezoworm_ros.ros.parameter_schema import declare, node_values, startup_reason
from piezoworm_ros.ros.stamps import seconds, time_from_ns
from rcl_interfaces.msg import SetParametersResult
import rclpy
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64
from std_srvs.srv import SetBool, Trigger
from trajectory_msgs.msg import JointTrajectory

#: A chunk that starts this much after the previous one's end is not its continuation, s
#: (a sender's chunks share the join point, to the rounding of their stamps).
STREAM_JOIN_SLACK = 1e-6
#: How much of the sample stream the shared ring keeps for ~/samples, s.
SAMPLE_MEMORY = 2.0
#: Most ~/samples messages sent per samples period (two periods' worth each): a backlog
#: drains at up to 20 times the sample rate, well within SAMPLE_MEMORY after a 1 s stall.
SAMPLES_CATCH_UP = 10
#: modes in which the axis rests (nothing moves it)
RESTING_MODES = (MODE_HOLDING, MODE_DISABLED, MODE_FAULT)


def _period(rate_hz: float) -> float:
    """Return the period of a rate, s (0 for a rate of 0: off)."""
    return 1.0 / float(rate_hz) if rate_hz > 0.0 else 0.0


def _doubles(values) -> array.array:
    """Wrap a float64 array as the ``array.array('d')`` a message's float64[] field takes as is."""
    out = array.array('d')
    out.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return out


def _bytes(values) -> array.array:
    """Wrap a uint8 array as the ``array.array('B')`` of a message's uint8[] field."""
    out = array.array('B')
    out.frombytes(np.ascontiguousarray(values, dtype=np.uint8).tobytes())
    return out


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


class _NoLoop:
    """Stands for the loop while the node is not configured: nothing runs, motion refused."""

    samples = None
    limits = None

    def __init__(self, why: str) -> None:
        self.why = why

    def snapshot(self) -> Snapshot:
        return Snapshot(mode=MODE_DISABLED, enabled=False)

    def stats(self) -> LoopStats:
        return LoopStats()

    def __getattr__(self, name: str):
        def refuse(*args, **kwargs):
            raise MotionRefused(self.why)
        return refuse


class AxisNode(LifecycleNode):
    """
    One axis: a managed node with parameters, topics, the move_to action and services.

    The loop runs in a process of its own (:mod:`piezoworm_ros.core.axis.loop_process`).

    Lifecycle: configure = start the loop process, build the backend, connect and
    handshake; activate = arm and hold; deactivate = fail-safe (clamp 0 V); cleanup =
    disconnect and end the loop process. With ``autostart`` it walks itself to active.
    """

    def __init__(self, **kwargs) -> None:
        # the lifecycle services are in the node's default (mutually exclusive) group: one
        # transition at a time
        super().__init__('axis', **kwargs)
        self._transition_error = ''
        self.axis = self.get_name()
        self._cb = ReentrantCallbackGroup()
        # streamed commands one at a time, in arrival order: two chunks taken on two
        # threads could be applied the wrong way round (the older one then replaces the
        # newer one from its first point on)
        self._stream_cb = MutuallyExclusiveCallbackGroup()
        self._closing = False
        self._declare()
        self.axis_params, self.limits = self._startup_config()
        self._process: LoopProcess | None = None
        self.loop = _NoLoop('axis node is unconfigured (lifecycle); configure and activate it')
        self.backend: RemoteBackend | None = None
        self._process_info: dict = {}
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._loop_lost = False

        self._goal_lock = threading.Lock()
        self._active_goal = None
        self._goal_specs: dict[bytes, GoalSpec] = {}
        self._abort_reason: dict[bytes, str] = {}
        self._refused = {'setpoint': 0, 'trajectory': 0}
        self._last_refusal = ''

        self._state_pub = self.create_publisher(AxisState, '~/state', 10)
        # deep enough for 1 s of messages: a subscriber's short stall must not lose samples
        self._samples_pub = self.create_publisher(AxisSamples, '~/samples', 100)
        self._samples_next = 0   # stream index of the next sample to publish
        self._samples_gaps = 0   # samples missing from ~/samples (AxisSamples.gap) so far
        self._joint_pub = self.create_publisher(JointState, '/joint_states', 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.create_subscription(Float64, '~/setpoint', self._on_setpoint, 10,
                                 callback_group=self._stream_cb)
        self.create_subscription(JointTrajectory, '~/trajectory', self._on_trajectory,
                                 CHUNK_QUEUE_DEPTH, callback_group=self._stream_cb)
        self._stream_end: float | None = None   # loop time of the streamed trajectory's end
        self._stream_gaps = 0   # chunks that started after the one before them ended
        # The stamp of the newest stop carried out (AxisState.stop_stamp), and a newer one
        # with the stream index of the first sample the loop ran under it: the states of
        # the samples before it, still to be published, must not report it.
        self._stop_stamp = Time()
        self._pending_stop: tuple[Time, int] | None = None
        self.create_service(SetBool, '~/enable', self._on_enable, callback_group=self._cb)
        self.create_service(Trigger, '~/stop', self._on_stop, callback_group=self._cb)
        self.create_service(Trigger, '~/reset_fault', self._on_reset_fault,
                            callback_group=self._cb)
        self._action = ActionServer(
            self, MoveAxis, '~/move_to', execute_callback=self._execute,
            goal_callback=lambda goal: GoalResponse.ACCEPT,
            handle_accepted_callback=self._on_accepted,
            cancel_callback=lambda handle: CancelResponse.ACCEPT, callback_group=self._cb,
            result_timeout=ACTION_RESULT_TIMEOUT)
        self._home_action = ActionServer(
            self, Home, '~/home', execute_callback=self._execute_home,
            goal_callback=lambda goal: GoalResponse.ACCEPT,
            handle_accepted_callback=self._on_home_accepted,
            cancel_callback=lambda handle: CancelResponse.ACCEPT, callback_group=self._cb,
            result_timeout=ACTION_RESULT_TIMEOUT)

        # ~/state and /joint_states come from a thread of their own, paced with
        # time.monotonic: rclpy timers in a busy MultiThreadedExecutor fall short of 200 Hz.
        self._state_period = 1.0 / float(self.get_parameter('state_rate_hz').value)
        self._samples_period = 1.0 / float(self.get_parameter('samples_rate_hz').value)
        self._idle_period = _period(self.get_parameter('idle_rate_hz').value)
        self._state_stop = threading.Event()
        self._active_until = time.monotonic() + IDLE_AFTER
        self._published_rest: tuple = ()      # (mode, fault, homed) of the last ~/state
        self._state_thread = threading.Thread(target=self._state_loop,
                                              name=f'axis_state_{self.axis}', daemon=True)
        self._state_thread.start()
        self.create_timer(1.0, self._publish_diagnostics, callback_group=self._cb)
        if self._param('autostart'):
            for step in (self.trigger_configure, self.trigger_activate):
                if step() != TransitionCallbackReturn.SUCCESS:
                    self.close()
                    raise PiezowormError(f'autostart: {self._transition_error}')
            self.get_logger().info(
                f'axis {self.axis}: backend {self._backend_name}, '
                f'{self.axis_params.sample_rate:g} Hz, loop process {self._process.pid}, '
                f'enabled and holding at {self.loop.snapshot().position:.9g} m')
        else:
            self.get_logger().info(f'axis {self.axis}: unconfigured (autostart false)')

    # ------------------------------------------------------------------ lifecycle
    def _loop_config(self) -> LoopConfig:
        cpu = int(self._param('loop_cpu'))
        return LoopConfig(
            name=self.axis, backend=self._backend_name,
            backend_values=self._backend_values(node_values(self, self._schema)),
            axis_parameters=self.axis_params, limits=self.limits,
            batch_period=float(self._param('batch_period')),
            sample_memory=SAMPLE_MEMORY,
            realtime_priority=int(self._param('realtime_priority')),
            cpu_affinity=() if cpu < 0 else (cpu,),
            require_homing=bool(self._param('require_homing')))

    def _fail(self, what: str, exc: BaseException) -> TransitionCallbackReturn:
        self._transition_error = f'{what}: {exc}'
        self.get_logger().error(self._transition_error)
        return TransitionCallbackReturn.FAILURE

    def on_configure(self, state) -> TransitionCallbackReturn:
        """Start the loop process; it builds the backend, connects and handshakes."""
        capacity = int(round(SAMPLE_MEMORY * self.axis_params.sample_rate))
        process = LoopProcess(self.axis, capacity)
        try:
            self._process_info = process.request('configure', self._loop_config(),
                                                 timeout=120.0)   # first run compiles
        except (PiezowormError, ValueError) as exc:
            process.close()
            return self._fail('configure', exc)
        self._process = process
        self.backend = RemoteBackend(process)
        loop = RemoteLoop(process, self.limits)
        loop.accepting = False
        self.loop = loop
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        """Arm the backend and hold where the axis is."""
        # loop time 0 = the ROS time when the loop's clock starts (CLOCK_MONOTONIC is shared);
        # on sim time the device publishes the clock, and its first sample's tick is time 0
        if self.get_parameter('use_sim_time').value:
            offset = None
        else:
            offset = self.get_clock().now().nanoseconds * 1e-9 - time.monotonic()
        try:
            self._process.request('activate', offset)
        except PiezowormError as exc:
            return self._fail('activate', exc)
        self.loop.accepting = True
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        """Fail-safe: end the goal, stop the loop, clamp 0 V, backend inactive."""
        self.loop.accepting = False
        self._supersede_goal('axis deactivated (lifecycle)')
        try:
            self._process.request('deactivate')
        except PiezowormError as exc:
            return self._fail('deactivate', exc)
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        """Disconnect the backend and end the loop process."""
        self._end_process('cleanup')
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._supersede_goal('node shutting down')
        self._end_process('exit')
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        self._end_process('exit')
        return TransitionCallbackReturn.SUCCESS

    def _end_process(self, kind: str) -> None:
        process, self._process = self._process, None
        if process is None:
            return
        self.loop = _NoLoop(f'axis node is unconfigured (lifecycle, after {kind})')
        state = process.close(kind)
        if self.backend is not None:
            self.backend.ended(state)

    # ------------------------------------------------------------------ parameters
    def _declare(self) -> None:
        """Declare the backend parameter, then the schema its backend completes."""
        declare(self, [BACKEND_SPEC])
        self._backend_name = str(self._param('backend'))
        try:
            self._backend_cls: type[AxisBackend] = load_backend(self._backend_name)
        except PiezowormError as exc:
            raise ParameterError(f'backend: {exc}') from None
        self._schema = axis_schema(self._backend_name, self._backend_cls)
        declare(self, self._schema)

    def _startup_config(self) -> tuple[AxisParameters, LoopLimits]:
        """Check the values read at startup together; raises ParameterError with why."""
        reason = startup_reason(self, self._schema)
        if reason:
            raise ParameterError(reason)
        return axis_config(self._schema.merged(node_values(self, self._schema), {}))

    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {p.name: p.value for p in params}
        current = node_values(self, self._schema)
        reason = self._schema.check(changes, current)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        new_params, new_limits = axis_config(self._schema.merged(changes, current))
        # everything validated: apply all at once
        try:
            if self._process is not None:   # else taken at configure
                if any(n.startswith(LIVE_GROUPS) for n in changes):
                    self.loop.set_controller_parameters(new_params)
                if new_limits != self.limits:
                    self.loop.set_limits(new_limits)
                for name, value in changes.items():
                    key = self._backend_key(name)
                    if key is not None and value != current.get(name):
                        self.backend.apply_setting(key, value)
        except PiezowormError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.axis_params, self.limits = new_params, new_limits
        if 'state_rate_hz' in changes:
            self._state_period = 1.0 / float(changes['state_rate_hz'])
        if 'samples_rate_hz' in changes:
            self._samples_period = 1.0 / float(changes['samples_rate_hz'])
        if 'idle_rate_hz' in changes:
            self._idle_period = _period(changes['idle_rate_hz'])
            self._wake()
        return SetParametersResult(successful=True)

    def _backend_key(self, name: str) -> str | None:
        """Return the backend setting a parameter name is (``<backend>.<key>``), or None."""
        prefix = self._backend_name + '.'
        if name.startswith(prefix) and name[len(prefix):] in self._backend_cls.parameters:
            return name[len(prefix):]
        return None

    def _backend_values(self, values: dict) -> dict:
        """Return the backend's settings among the parameter values, keyed without prefix."""
        return {key: values[f'{self._backend_name}.{key}']
                for key in self._backend_cls.parameters}

    def _param(self, name):
        return self.get_parameter(name).value

    # ------------------------------------------------------------------ state output
    def _state_loop(self) -> None:
        """
        ~/state at state_rate_hz and ~/samples at samples_rate_hz, on one thread.

        At rest for IDLE_AFTER both slow to idle_rate_hz (if set). The thread still wakes at
        the full rates: a command (:meth:`_wake`) brings them back within a period, and a
        change of mode, fault or homing is published at once.
        """
        now = time.monotonic()
        next_state, next_samples = now + self._state_period, now + self._samples_period
        last_state = last_samples = now
        while not self._state_stop.is_set():
            delay = min(next_state, next_samples) - time.monotonic()
            if delay > 0.0:
                self._state_stop.wait(delay)
            now = time.monotonic()
            idle = self._idle_period if now >= self._active_until else 0.0
            try:
                # the state first: after a stall (a stopped process, a starved machine) the
                # newest state is what a supervisor waits for; the samples catch up after
                if now >= next_state:
                    if not idle or now - last_state >= idle or self._rest_changed():
                        if self._publish_state() not in RESTING_MODES:
                            self._active_until = now + IDLE_AFTER
                        last_state = now
                    # fell behind: do not burst
                    next_state = max(next_state + self._state_period, now)
                if now >= next_samples:
                    if not idle or now - last_samples >= idle:
                        self._publish_samples(max(self._samples_period, idle))
                        last_samples = now
                    next_samples = max(next_samples + self._samples_period, now)
            except Exception:   # context shut down underneath: stop quietly
                if not rclpy.ok(context=self.context):
                    return

    def _wake(self) -> None:
        """Note a command: the full output rates from now on (for IDLE_AFTER at least)."""
        self._active_until = time.monotonic() + IDLE_AFTER

    def _rest_changed(self) -> bool:
        """Whether what a resting axis reports (mode, fault, homed) changed since published."""
        s = self._reported_snapshot()
        return (s.mode, s.fault, s.homed) != self._published_rest

    def _reported_snapshot(self) -> Snapshot:
        """Return the loop's snapshot as ~/state reports it (inactive: disabled)."""
        s = self.loop.snapshot()
        if not self.loop.accepting and not s.fault:   # inactive: nothing drives the axis
            s = replace(s, mode=MODE_DISABLED)
        return s

    def _publish_state(self) -> int | None:
        """Publish ~/state and /joint_states; return the mode published (None: nothing)."""
        if self._closing or self._process is None:
            return None
        if not self._process.alive and not self._loop_lost:
            self._loop_lost = True
            self.get_logger().error(f'axis {self.axis}: the loop process is gone (exit status '
                                    f'{self._process.proc.poll()}); axis in fault')
        s = self._reported_snapshot()
        ring = self.loop.samples
        if ring is None or ring.end_index == 0:
            # no control sample yet (configured, not yet active): the state is of now, not
            # of a sample on a time base that does not exist yet (it read as 1970)
            stamp = self.get_clock().now().to_msg()
        else:
            stamp = time_from_ns(self.loop.time_ns(s.index))
        pending = self._pending_stop
        if pending is not None and s.index >= pending[1]:
            self._stop_stamp, self._pending_stop = pending[0], None
        msg = AxisState(axis=self.axis, position=s.position, setpoint=s.setpoint,
                        error=s.error, velocity=s.velocity,
                        extender_signal=s.extender_signal, clamp_signal=s.clamp_signal,
                        engaged_clamp=s.engaged_clamp, switch_count=s.switch_count,
                        mode=s.mode, fault=s.fault, homed=s.homed,
                        stop_stamp=self._stop_stamp)
        msg.header.stamp = stamp
        msg.header.frame_id = self.axis
        self._state_pub.publish(msg)
        js = JointState(name=[self.axis], position=[s.position], velocity=[s.velocity])
        js.header.stamp = stamp
        self._joint_pub.publish(js)
        self._published_rest = (s.mode, s.fault, s.homed)
        return s.mode

    def _axis_homed(self) -> bool:
        """
        Compute AxisState.homed: whether the axis' zero means something.

        It does when the zero is referenced by ~/home, or when homing is not required and
        the backend's zero means something (the simulated slide's does; a device's
        incremental encoder's does only after homing).
        """
        return self.loop.snapshot().homed

    def _publish_samples(self, period: float) -> None:
        """
        Publish the samples since the last message, in messages of at most two periods' worth.

        A backlog (after a stall) goes out at most ``SAMPLES_CATCH_UP`` messages per period,
        so that the states in between stay on time; the ring holds ``SAMPLE_MEMORY`` s.
        """
        if self._closing:
            return
        ring = self.loop.samples
        if ring is None:
            return
        per_message = max(1, round(2.0 * period / ring.sample_period))
        for _ in range(SAMPLES_CATCH_UP):
            block = ring.read_since(self._samples_next, limit=per_message)
            n = len(block)
            if n == 0:
                return
            last = block.first_index + n - 1
            msg = AxisSamples(
                axis=self.axis, sample_period=ring.sample_period,
                first_index=block.first_index, gap=block.gap, mode=int(block.mode[-1]),
                homed=self._axis_homed(), switch_count=int(block.switch_count[-1]),
                position=_doubles(block.position), setpoint=_doubles(block.setpoint),
                error=_doubles(block.error), extender_signal=_doubles(block.extender_signal),
                clamp_signal=_doubles(block.clamp_signal),
                engaged_clamp=_bytes(block.engaged_clamp))
            msg.first_sample_time = time_from_ns(ring.time_ns(block.first_index))
            msg.header.stamp = time_from_ns(ring.time_ns(last))
            msg.header.frame_id = self.axis
            self._samples_pub.publish(msg)
            self._samples_next = last + 1
            self._samples_gaps += block.gap
            if n < per_message:
                return

    def _publish_diagnostics(self) -> None:
        if self._closing:
            return
        s, st = self.loop.snapshot(), self.loop.stats()
        status = DiagnosticStatus(name=f'{self.get_fully_qualified_name()}: axis loop',
                                  hardware_id=self.axis)
        if s.fault:
            status.level, status.message = DiagnosticStatus.ERROR, f'fault: {s.fault}'
        elif st.achieved_rate and st.achieved_rate < 0.95 * st.nominal_rate:
            status.level, status.message = DiagnosticStatus.WARN, 'loop rate below nominal'
        else:
            status.level, status.message = DiagnosticStatus.OK, MODE_NAMES[s.mode]
        values = {
            'achieved_rate_hz': f'{st.achieved_rate:.1f}',
            'nominal_rate_hz': f'{st.nominal_rate:.1f}',
            'late_batches': str(st.late_batches),
            'worst_lateness_ms': f'{st.worst_lateness * 1e3:.3f}',
            'skipped_samples': str(st.skipped_samples),
            'samples_stream_gaps': str(self._samples_gaps),
            'late_batches_last_s': str(st.window_late_batches),
            'worst_lateness_last_s_ms': f'{st.window_worst_lateness * 1e3:.3f}',
            'samples': str(st.samples),
            'mode': MODE_NAMES[s.mode],
            'fault': s.fault,
            'backend': s.backend_status,
            'lifecycle': self._state_machine.current_state[1],
            'backend_lifecycle': (self.backend.lifecycle_state if self.backend is not None
                                  else 'unconfigured'),
            'loop_process': (str(self._process.pid) if self._process is not None and
                             self._process.alive else 'none'),
            # what the OS granted the loop process: reported either way
            **{f'loop_{key}': str(value) for key, value in
               (self.loop.info if isinstance(self.loop, RemoteLoop) else {}).items()
               if key in ('scheduling', 'cpu_affinity', 'gc', 'memory')},
            'switch_count': str(s.switch_count),
            'refused_setpoints': str(self._refused['setpoint']),
            'refused_trajectories': str(self._refused['trajectory']),
            'trajectory_gaps': str(self._stream_gaps),
            'last_refusal': self._last_refusal,
        }
        if self.backend is not None and self._process is not None and self._process.alive:
            try:   # the backend's own figures (a device's link counters, round trip)
                values.update(self.backend.diagnostics())
            except PiezowormError as exc:
                values['backend_diagnostics'] = f'unavailable: {exc}'
        values['homed'] = str(s.homed)   # the axis' (the backend's own may say otherwise)
        values['require_homing'] = str(bool(self._param('require_homing')))
        if s.homing is None:
            values['homing'] = 'not run since start'
        else:
            values['homing'] = s.homing.phase + (f': {s.homing.message}' if s.homing.message
                                                 else '')
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(arr)

    # ------------------------------------------------------------------ topics
    def _refuse(self, kind: str, reason: str) -> None:
        self._refused[kind] += 1
        self._last_refusal = f'{kind}: {reason}'
        self.get_logger().warning(f'refused {kind}: {reason}', throttle_duration_sec=1.0)

    def _supersede_goal(self, reason: str) -> None:
        with self._goal_lock:
            gh = self._active_goal
            if gh is not None and gh.is_active:
                self._abort_reason[bytes(gh.goal_id.uuid)] = reason
                gh.abort()
            self._active_goal = None

    def _on_setpoint(self, msg: Float64) -> None:
        self._wake()
        try:
            self.limits.check_position('setpoint', msg.data)
            snap = self.loop.snapshot()
            if snap.fault or not snap.enabled or (self._param('require_homing')
                                                  and not snap.homed):
                # refused (MotionRefused with the reason) before it ends the active goal
                self.loop.set_setpoint(msg.data)
            self._supersede_goal('superseded by a ~/setpoint message')
            self._stream_end = None
            self.loop.set_setpoint(msg.data)
        except PiezowormError as exc:
            self._refuse('setpoint', str(exc))

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        self._wake()
        try:
            if not msg.points and list(msg.joint_names) in ([], [self.axis]):
                # as joint_trajectory_controller: an empty trajectory stops (controlled)
                # and drops what was streamed; it is ordered with the chunks before it
                self._supersede_goal('stopped by an empty ~/trajectory')
                self._stream_end = None
                first_index = self.loop.stop_motion()
                stamp = msg.header.stamp
                if stamp.sec == 0 and stamp.nanosec == 0:
                    stamp = self.get_clock().now().to_msg()
                self._pending_stop = (stamp, first_index)
                return
            if list(msg.joint_names) != [self.axis]:
                raise ParameterError(f'joint_names must be [{self.axis!r}], got '
                                     f'{list(msg.joint_names)!r}')
            now_sec, now_nanosec = divmod(self.get_clock().now().nanoseconds, 10**9)
            now = self.loop.to_loop_time(now_sec, now_nanosec)
            sec, nanosec = msg.header.stamp.sec, msg.header.stamp.nanosec
            if sec == 0 and nanosec == 0:                           # 0 = start now
                sec, nanosec = now_sec, now_nanosec
            t0 = self.loop.to_loop_time(sec, nanosec)
            times, positions = [], []
            for k, pt in enumerate(msg.points):
                if len(pt.positions) != 1:
                    raise ParameterError(f'point {k} has {len(pt.positions)} positions, '
                                         f'expected 1 (joint {self.axis!r})')
                times.append(t0 + seconds(pt.time_from_start))
                positions.append(pt.positions[0])
            # refused here, as the loop would: a node that stalled works through its
            # queue of stale chunks without a round trip to the loop process each. A stale
            # chunk is said to be stale even when it also starts before the node did.
            check_not_ended(times[-1], now)
            if times[0] < 0.0:
                raise ParameterError(f'trajectory starts {-times[0]:.3g} s before the node '
                                     'started')
            streaming = self.loop.snapshot().mode == MODE_TRACKING
            self.loop.send_trajectory(times, positions)   # validates (PlanningError)
            self._supersede_goal('superseded by a ~/trajectory message')
            self._note_stream_join(streaming, now, times[0], times[-1])
        except PiezowormError as exc:
            self._refuse('trajectory', str(exc))

    def _note_stream_join(self, streaming: bool, now: float, first: float,
                          last: float) -> None:
        """
        Count (and say) a chunk that starts after the one still in progress ends.

        A chunk of the stream between them was lost or is late, and the reference is
        interpolated across the hole.
        """
        end, self._stream_end = self._stream_end, last
        if not streaming or end is None or first <= end + STREAM_JOIN_SLACK:
            return
        if now < end:   # the one before was still playing
            self._stream_gaps += 1
            self.get_logger().warning(
                f'trajectory starts {first - end:.3g} s after the one in progress ends: a '
                f'chunk of the stream was lost or is late; the reference is interpolated '
                f'across the gap ({self._stream_gaps} such gaps so far)')

    # ------------------------------------------------------------------ services
    def _on_enable(self, request, response):
        self._wake()
        snap = self.loop.snapshot()
        if request.data and snap.fault:
            response.success = False
            response.message = f'in fault ({snap.fault}); call ~/reset_fault first'
            return response
        if not request.data:
            self._supersede_goal('axis disabled by ~/enable')
        try:
            self.loop.set_enabled(request.data)
        except PiezowormError as exc:
            response.success, response.message = False, str(exc)
            return response
        snap = self.loop.snapshot()
        response.success = True
        response.message = (f'enabled, holding at {snap.position:.9g} m' if request.data else
                            'disabled: controller frozen, clamp signal 0 V (NC clamp holds)')
        return response

    def _on_stop(self, request, response):
        self._wake()
        self._supersede_goal('stopped by ~/stop')
        self._stream_end = None
        try:
            self.loop.stop_motion()
        except PiezowormError as exc:
            response.success, response.message = False, str(exc)
            return response
        response.success = True
        response.message = 'controlled stop, then hold'
        return response

    def _on_reset_fault(self, request, response):
        self._wake()
        try:
            response.message = self.loop.reset_fault()
            response.success = True
        except PiezowormError as exc:
            response.success, response.message = False, str(exc)
        return response

    # ------------------------------------------------------------------ action
    def _goal_spec(self, goal) -> GoalSpec:
        """Read the goal and the goal parameters once, at acceptance."""
        spec = GoalSpec(settle_timeout=float(self._param('settle_timeout')))
        try:
            spec.target = self.limits.check_position('target', goal.target)
            for name in ('max_velocity', 'tolerance', 'settle_time'):
                v = float(getattr(goal, name))
                if not math.isfinite(v):
                    raise ParameterError(f'{name}: must be finite, got {v!r}')
                if v < 0.0:
                    raise ParameterError(f'{name}: must be >= 0 (0 = node default), got {v!r}')
            if goal.max_velocity > self.limits.max_velocity:
                raise ParameterError(f'max_velocity: {goal.max_velocity:g} m/s exceeds the '
                                     f'axis limit {self.limits.max_velocity:g} m/s')
            spec.max_velocity = goal.max_velocity or None
            spec.tolerance = goal.tolerance or float(self._param('tolerance'))
            spec.settle_time = goal.settle_time or float(self._param('settle_time'))
            snap = self.loop.snapshot()
            if snap.fault:
                raise ParameterError(f'axis is in fault ({snap.fault}); call ~/reset_fault')
            if not snap.enabled:
                raise ParameterError('axis is disabled; call ~/enable first')
            if self._param('require_homing') and not snap.homed:
                raise ParameterError(not_homed_reason(self.axis))
        except (PiezowormError, ValueError) as exc:
            spec.error = str(exc)
        return spec

    def _on_accepted(self, goal_handle) -> None:
        self._wake()
        self._accept(goal_handle, self._goal_spec(goal_handle.request))

    def _accept(self, goal_handle, spec) -> None:
        """
        Keep the goal's spec; a valid goal becomes the active one.

        ~/move_to and ~/home share it: a newer goal of either preempts the older one.
        """
        key = bytes(goal_handle.goal_id.uuid)
        self._goal_specs[key] = spec
        if not spec.error:
            with self._goal_lock:
                old = self._active_goal
                if old is not None and old.is_active:
                    self._abort_reason[bytes(old.goal_id.uuid)] = 'preempted by a newer goal'
                    old.abort()
                self._active_goal = goal_handle
        goal_handle.execute()

    def _finish(self, goal_handle, how: str, result, message: str, t0: float):
        """Make the single terminal call of a goal (under the goal lock)."""
        snap = self.loop.snapshot()
        spec = self._goal_specs.get(bytes(goal_handle.goal_id.uuid))
        target = spec.target if spec else 0.0
        result.final_position = snap.position
        result.final_error = target - snap.position
        result.elapsed = time.monotonic() - t0
        result.message = message
        self._end_goal(goal_handle, how)
        if how != 'succeed':
            self.get_logger().info(f'move_to {target:.9g} m: {message}')
        return result

    def _end_goal(self, goal_handle, how: str) -> None:
        """Make the goal's single terminal call (``succeed``, ``abort`` or ``canceled``)."""
        with self._goal_lock:
            if goal_handle.is_active:
                try:
                    getattr(goal_handle, how)()
                except Exception:   # context shut down underneath
                    pass
            if self._active_goal is goal_handle:
                self._active_goal = None
        self._goal_specs.pop(bytes(goal_handle.goal_id.uuid), None)

    def _execute(self, goal_handle):
        t0 = time.monotonic()
        key = bytes(goal_handle.goal_id.uuid)
        spec = self._goal_specs.get(key) or GoalSpec(error='goal was not accepted properly')
        result = MoveAxis.Result(success=False)
        if spec.error:
            return self._finish(goal_handle, 'abort', result, f'refused: {spec.error}', t0)
        self._stream_end = None
        try:
            ticket = self.loop.move_to(spec.target, spec.max_velocity, spec.tolerance,
                                       spec.settle_time)
        except PiezowormError as exc:
            return self._finish(goal_handle, 'abort', result, f'refused: {exc}', t0)
        deadline_loop = ticket.end_time + spec.settle_time + spec.settle_timeout
        period = 1.0 / float(self._param('feedback_rate_hz'))
        while True:
            snap = self.loop.snapshot()
            if not goal_handle.is_active:   # aborted by preemption, stop, setpoint, ...
                result.message = self._abort_reason.pop(key, 'aborted')
                return self._finish(goal_handle, 'abort', result, result.message, t0)
            if self._closing or not rclpy.ok(context=self.context):
                return self._finish(goal_handle, 'abort', result, 'node shutting down', t0)
            if goal_handle.is_cancel_requested:
                self.loop.stop_motion()
                end = time.monotonic() + 3.0
                while self.loop.snapshot().mode == MODE_MOVING and time.monotonic() < end:
                    time.sleep(0.005)
                snap = self.loop.snapshot()
                return self._finish(goal_handle, 'canceled', result,
                                    f'canceled: controlled stop, holding at '
                                    f'{snap.setpoint:.9g} m', t0)
            if snap.fault:
                return self._finish(goal_handle, 'abort', result, f'fault: {snap.fault}', t0)
            if snap.time < ticket.start_time:   # snapshot older than the move's start
                time.sleep(0.002)
                continue
            if snap.move_id != ticket.move_id:
                reason = self._abort_reason.pop(key, 'superseded by another command')
                return self._finish(goal_handle, 'abort', result, reason, t0)
            if snap.move_settled:
                result.success = True
                return self._finish(goal_handle, 'succeed', result,
                                    f'reached {spec.target:.9g} m within '
                                    f'{spec.tolerance:.3g} m', t0)
            if snap.time > deadline_loop:
                return self._finish(goal_handle, 'abort', result,
                                    f'not settled within {spec.tolerance:.3g} m by '
                                    f'{spec.settle_timeout:g} s after arrival '
                                    f'(error {spec.target - snap.position:.3g} m)', t0)
            goal_handle.publish_feedback(MoveAxis.Feedback(
                position=snap.position, error=spec.target - snap.position,
                remaining=abs(spec.target - snap.position)))
            time.sleep(period)

    # ------------------------------------------------------------------ homing action
    def _home_spec(self, goal) -> HomeSpec:
        """Read the ~/home goal and the homing parameters once, at acceptance."""
        spec = HomeSpec()
        try:
            if goal.direction not in (-1, 0, 1):
                raise ParameterError(f'direction: must be +1, -1 or 0 (default +1), got '
                                     f'{goal.direction}')
            spec.direction = goal.direction or 1
            velocity = float(goal.max_velocity)
            if not math.isfinite(velocity) or velocity < 0.0:
                raise ParameterError(f'max_velocity: must be finite and >= 0 (0 = '
                                     f'homing_velocity), got {velocity!r}')
            velocity = velocity or float(self._param('homing_velocity'))
            if velocity > self.limits.max_velocity:
                raise ParameterError(f'max_velocity: {velocity:g} m/s exceeds the axis limit '
                                     f'{self.limits.max_velocity:g} m/s')
            spec.settings = HomingSettings(
                velocity=velocity, acceleration=self.limits.max_acceleration,
                max_travel=float(self._param('homing_range')),
                home_offset=float(self._param('home_offset')))
            snap = self.loop.snapshot()
            if snap.fault:
                raise ParameterError(f'axis is in fault ({snap.fault}); call ~/reset_fault')
            if not snap.enabled:
                raise ParameterError('axis is disabled; call ~/enable first')
            if snap.mode in (MODE_MOVING, MODE_TRACKING):
                raise ParameterError(HOMING_WHILE_MOVING)
        except (PiezowormError, ValueError) as exc:
            spec.error = str(exc)
        return spec

    def _on_home_accepted(self, goal_handle) -> None:
        self._wake()
        self._accept(goal_handle, self._home_spec(goal_handle.request))

    def _finish_home(self, goal_handle, how: str, result, message: str):
        result.message = message
        self._end_goal(goal_handle, how)
        self.get_logger().info(f'home: {message}')
        return result

    def _execute_home(self, goal_handle):
        key = bytes(goal_handle.goal_id.uuid)
        spec = self._goal_specs.get(key) or HomeSpec(error='goal was not accepted properly')
        result = Home.Result(success=False, index_position=math.nan)
        if spec.error:
            return self._finish_home(goal_handle, 'abort', result, f'refused: {spec.error}')
        try:
            ticket = self.loop.home(spec.direction, spec.settings)
        except PiezowormError as exc:
            return self._finish_home(goal_handle, 'abort', result, f'refused: {exc}')
        period = 1.0 / float(self._param('feedback_rate_hz'))
        while True:
            snap = self.loop.snapshot()
            if not goal_handle.is_active:   # preempted, stopped, superseded, deactivated
                return self._finish_home(goal_handle, 'abort', result,
                                         self._abort_reason.pop(key, 'aborted'))
            if self._closing or not rclpy.ok(context=self.context):
                return self._finish_home(goal_handle, 'abort', result, 'node shutting down')
            if goal_handle.is_cancel_requested:
                self.loop.stop_motion()
                return self._finish_home(goal_handle, 'canceled', result,
                                         'canceled: controlled stop, not homed')
            status = snap.homing
            if status is None or status.homing_id < ticket.homing_id:
                time.sleep(0.002)           # the snapshot is older than the command
                continue
            if status.homing_id != ticket.homing_id:
                return self._finish_home(goal_handle, 'abort', result,
                                         'superseded by another homing run')
            if status.done:
                result.index_position = status.index_position
                if status.success:
                    result.success = True
                    return self._finish_home(goal_handle, 'succeed', result, status.message)
                reason = self._abort_reason.pop(key, status.message)
                return self._finish_home(goal_handle, 'abort', result, reason)
            goal_handle.publish_feedback(Home.Feedback(position=snap.position))
            time.sleep(period)

    # ------------------------------------------------------------------ shutdown
    def close(self) -> None:
        """Stop taking commands, end the goals, stop the loop and deactivate the backend."""
        if self._closing:
            return
        self._closing = True
        self._state_stop.set()
        self._state_thread.join(1.0)
        end = time.monotonic() + 0.5
        while self._active_goal is not None and time.monotonic() < end:
            time.sleep(0.01)
        self._end_process('exit')   # the loop stops in the fail-safe, the backend inactive

    def destroy_node(self) -> None:
        self.close()
        destroy_waitables(self)
        super().destroy_node()


def main(args=None) -> int:
    """
    Console script ``axis_node``; returns the exit status.

    Run as the console script (``args`` None), the process ends with ``os._exit`` once
    the node is down (loop stopped, backend deactivated, context shut down): on this
    machine the interpreter's final garbage collection of the ROS/numba objects was seen
    taking several seconds, which broke the "shutdown in under 2 s" promise.
    """
    code = _run(args)
    if args is None:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def _run(args=None) -> int:
    sys.setswitchinterval(0.001)   # the loop thread must get the GIL back within ~1 ms
    faulthandler.register(signal.SIGUSR1, all_threads=True)   # debugging aid: dump stacks
    node = None
    try:
        with ros_context(args=args):
            executor = MultiThreadedExecutor(num_threads=6)
            try:
                node = AxisNode()
            except Exception as exc:   # bad parameters: say why and exit
                if not rclpy.ok():
                    return 0           # SIGINT/SIGTERM during startup
                print(f'axis_node: {exc}', file=sys.stderr)
                return 1
            try:
                executor.add_node(node)
                freeze_heap()
                executor.spin()
            finally:
                node.close()
                executor.shutdown(timeout_sec=0.5)
                node.destroy_node()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.close()   # idempotent: the loop is stopped and the backend deactivated
    return 0


if __name__ == '__main__':
    sys.exit(main())
